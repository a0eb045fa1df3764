"""HTE: truth recovery of coefficients and lead, horizon prediction, real and simulated EMG."""

import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from kneeaan.emg import EnvelopeFilter, control_rate_envelope
from kneeaan.errors import ConfigError, DataError
from kneeaan.hte import (
    HorizonPredictor,
    HorizonSettings,
    HteModel,
    fit_hte,
    horizon_rmse,
    predict_horizon,
)

FS = 500.0
DT = 1 / FS
REAL = Path(__file__).parent / "data" / "elderly-emg" / "knee_extension_S02_S14_S18_S19.npz"


def _synthetic(lead_s, n=8000, noise=0.2, seed=0, b0=0.4, a1=180.0, a2=-120.0):
    """Envelopes and a torque with known coefficients and lead: τ(t + lead) = b0 + a·env(t)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    env = np.column_stack([
        0.05 + 0.04 * np.sin(2 * np.pi * 0.25 * t) + 0.01 * np.sin(2 * np.pi * 1.3 * t + 1),
        0.04 + 0.03 * np.cos(2 * np.pi * 0.31 * t + 0.5) + 0.01 * np.sin(2 * np.pi * 0.9 * t),
    ]) + 0.002 * rng.standard_normal((n, 2))
    model_out = b0 + env @ np.array([a1, a2])
    lag = int(round(lead_s * FS))
    tau = np.roll(model_out, lag)  # tau[i + lag] = model_out[i]
    tau += noise * rng.standard_normal(n)
    return env, tau


@pytest.mark.parametrize("lead_s", [0.05, 0.0, -0.07])
def test_fit_recovers_coefficients_and_lead(lead_s):
    env, tau = _synthetic(lead_s)
    m = fit_hte(env, tau, FS, max_lead_s=0.2, cv_folds=5)
    assert m.lead_s == pytest.approx(lead_s, abs=0.5 / FS)
    assert m.b0 == pytest.approx(0.4, abs=0.1)
    assert m.a1 == pytest.approx(180.0, rel=0.01)
    assert m.a2 == pytest.approx(-120.0, rel=0.01)
    assert m.rmse_nm == pytest.approx(0.2, rel=0.05)  # the noise we added
    assert m.cv_rmse_nm == pytest.approx(m.rmse_nm, rel=0.05)
    assert m.fs_hz == FS


def test_fit_statistics_are_the_papers_definitions():
    env, tau = _synthetic(-0.03, noise=1.0, seed=3)
    m = fit_hte(env, tau, FS, max_lead_s=0.1)
    lag = int(round(m.lead_s * FS))
    idx = np.arange(50, env.shape[0] - 50)  # envelope samples valid for every lag searched
    y = tau[idx + lag]
    pred = m.predict(env[idx])
    rmse = math.sqrt(np.mean((pred - y) ** 2))
    assert m.rmse_nm == pytest.approx(rmse, rel=1e-9)
    assert m.tau_range_nm == pytest.approx(y.max() - y.min())
    assert m.nrmse == pytest.approx(rmse / (y.max() - y.min()), rel=1e-9)
    assert m.accuracy == pytest.approx(1 - m.nrmse)
    assert m.r2 == pytest.approx(1 - np.mean((pred - y) ** 2) / np.var(y), rel=1e-9)
    assert m.n_samples == idx.size


def test_lead_search_range_is_respected():
    env, tau = _synthetic(-0.07)
    m = fit_hte(env, tau, FS, max_lead_s=0.1, min_lead_s=0.0)  # true lead excluded
    assert m.lead_s == 0.0 and m.rmse_nm > 1.0


def test_pairs_never_cross_trial_boundaries():
    """Three trials concatenated; the first samples of each trial's torque are garbage
    that only a pair reaching back into the previous trial would use."""
    lag = 20
    envs, taus = [], []
    for seed in range(3):
        env, tau = _synthetic(lag / FS, n=2000, noise=0.0, seed=seed)
        tau[:lag] = 1000.0  # torque before this trial's first envelope sample: unknown
        envs.append(env)
        taus.append(tau)
    env, tau = np.vstack(envs), np.concatenate(taus)
    ids = np.repeat([0, 1, 2], 2000)
    m = fit_hte(env, tau, FS, max_lead_s=0.06, trial_ids=ids)
    assert m.lead_s == pytest.approx(lag / FS)
    assert m.rmse_nm < 1e-9
    assert (m.a1, m.a2) == pytest.approx((180.0, -120.0), rel=1e-9)
    mixed = fit_hte(env, tau, FS, max_lead_s=0.06)
    assert mixed.rmse_nm > 10.0  # without trial ids the garbage enters the fit


def test_model_is_frozen_and_serialisable():
    env, tau = _synthetic(0.0)
    m = fit_hte(env, tau, FS, cv_folds=3)
    again = HteModel.model_validate_json(m.model_dump_json())
    assert again == m
    with pytest.raises(ValidationError):
        m.a1 = 3.0
    with pytest.raises(ValidationError):
        HteModel.model_validate({**m.model_dump(), "a3": 1.0})
    np.testing.assert_allclose(m.predict(env[:5]), m.b0 + env[:5] @ [m.a1, m.a2])
    assert float(m.predict([0.1, 0.2])) == pytest.approx(m.b0 + 0.1 * m.a1 + 0.2 * m.a2)


def test_fit_rejects_bad_input():
    env, tau = _synthetic(0.0, n=500)
    with pytest.raises(DataError, match="shape"):
        fit_hte(env[:, :1], tau, FS)
    with pytest.raises(DataError, match="tau_ref"):
        fit_hte(env, tau[:-1], FS)
    bad = tau.copy()
    bad[3] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        fit_hte(env, bad, FS)
    with pytest.raises(DataError, match="more samples"):
        fit_hte(env[:100], tau[:100], FS, max_lead_s=0.2)
    with pytest.raises(DataError, match="cv_folds"):
        fit_hte(env, tau, FS, cv_folds=1)


# ---------------------------------------------------------------- horizon prediction


def _model(lead_s, b0=0.0, a1=100.0, a2=-50.0):
    return HteModel(b0=b0, a1=a1, a2=a2, lead_s=lead_s, fs_hz=FS)


def _estimates(n):
    """Envelopes whose estimate is a known, curved sequence."""
    k = np.arange(n)
    env = np.column_stack([0.05 + 0.03 * np.sin(k / 37.0), 0.02 + 0.01 * np.cos(k / 23.0)])
    return env, 100.0 * env[:, 0] - 50.0 * env[:, 1]


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_hold_repeats_the_newest_estimate(compiled, mpc_cache_dir):
    env, est = _estimates(50)
    pred = HorizonPredictor(_model(-0.06), 20, DT, HorizonSettings(strategy="hold"),
                            compiled=compiled, cache_dir=mpc_cache_dir)
    for i in range(50):
        out = pred.update(env[i])
        np.testing.assert_allclose(out, est[i], atol=1e-12)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_lead_uses_the_estimates_made_for_each_step(compiled, mpc_cache_dir):
    lead_ticks = 7
    env, est = _estimates(80)
    pred = HorizonPredictor(_model(lead_ticks * DT), 20, DT, HorizonSettings(strategy="lead"),
                            compiled=compiled, cache_dir=mpc_cache_dir)
    for i in range(80):
        out = pred.update(env[i])
        for j in range(20):
            made_at = i + j - lead_ticks  # tick whose envelope predicts t + j
            if j <= lead_ticks:
                assert out[j] == pytest.approx(est[max(made_at, 0)], abs=1e-12)
            else:
                assert out[j] == pytest.approx(est[i], abs=1e-12)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_compensation_is_exact_for_a_ramp(compiled, mpc_cache_dir):
    """Estimate lagging a linear torque by 70 ms: compensate recovers the present torque,
    extrapolate the whole future; hold is late by the lag."""
    slope = 40.0  # N·m/s
    lag_s = 0.07
    n, horizon = 200, 20
    t = np.arange(n) * DT
    tau_true = lambda s: 2.0 + slope * s  # noqa: E731
    # envelope such that b0 + a·env(t) = τ(t − lag): estimate lags the torque
    env = np.column_stack([(tau_true(t - lag_s)) / 100.0, np.zeros(n)])
    model = _model(-lag_s, a2=0.0)
    results = {}
    for strategy in ("hold", "compensate", "extrapolate"):
        pred = HorizonPredictor(model, horizon, DT, HorizonSettings(strategy=strategy),
                                compiled=compiled, cache_dir=mpc_cache_dir)
        for i in range(n):
            out = pred.update(env[i])
        results[strategy] = out.copy()
    future = tau_true(t[-1] + DT * np.arange(horizon))
    np.testing.assert_allclose(results["extrapolate"], future, atol=1e-9)
    np.testing.assert_allclose(results["compensate"], tau_true(t[-1]), atol=1e-9)
    np.testing.assert_allclose(results["hold"], tau_true(t[-1] - lag_s), atol=1e-9)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_clip_and_reset(compiled, mpc_cache_dir):
    pred = HorizonPredictor(_model(0.0), 5, DT, HorizonSettings(clip_nm=3.0),
                            compiled=compiled, cache_dir=mpc_cache_dir)
    assert (pred.update([1.0, 0.0]) == 3.0).all()
    pred.reset()
    assert (pred.tau_h_hat == 0).all()
    out = pred.update([0.01, 0.0])
    np.testing.assert_allclose(out, 1.0)  # primed again: no slope from the old history


def test_predictor_validation():
    for bad in ([], [0, 5], [-1], [0.5]):
        with pytest.raises(DataError, match="sample_ticks"):
            HorizonPredictor(_model(0.0), 5, DT, sample_ticks=bad)
    with pytest.raises(ValidationError):
        HorizonSettings(strategy="magic")
    with pytest.raises(ValidationError):
        HorizonSettings(slope_window_s=0)
    with pytest.raises(DataError):
        HorizonPredictor(_model(0.0), 0, DT)
    with pytest.raises((DataError, ConfigError)):
        HorizonPredictor(_model(0.0), 5, -1.0)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_update_reuses_its_buffer_and_does_not_allocate(compiled, mpc_cache_dir):
    env, _ = _estimates(3000)
    pred = HorizonPredictor(_model(-0.06), 100, DT, HorizonSettings(strategy="extrapolate"),
                            compiled=compiled, cache_dir=mpc_cache_dir)
    first = pred.update(env[0])
    for i in range(1, 100):
        assert pred.update(env[i]) is first
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for i in range(100, 3000):
        pred.update(env[i])
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "lineno") if s.size_diff > 0)
    assert grown < 4096


def test_predict_horizon_and_its_error():
    env, est = _estimates(300)
    model = _model(0.0)
    rows = predict_horizon(model, env, 10, DT, HorizonSettings(strategy="hold"))
    np.testing.assert_allclose(rows, np.repeat(est[:, None], 10, axis=1), atol=1e-12)
    err = horizon_rmse(rows, est)
    assert err[0] == pytest.approx(0.0, abs=1e-12)
    expected_5 = math.sqrt(np.mean((est[:-5] - est[5:]) ** 2))
    assert err[5] == pytest.approx(expected_5, rel=1e-12)


# ---------------------------------------------------------------- real recordings


def test_linear_emg_force_fit_on_real_recordings():
    """Isometric knee extension of elderly subjects (CC0 data set, tests/data): a linear
    VL + BF envelope → force fit with a lead search explains most of the force."""
    data = np.load(REAL)
    r2 = {}
    for subject in ("S02", "S14", "S18", "S19"):
        raw = data[f"{subject}_emg_vl_bf"].astype(float) * 1e-3  # µV → mV
        force = data[f"{subject}_force_vl"].astype(float)
        t, env = control_rate_envelope(raw, 2000.0, FS)
        f_ctrl = force[np.minimum(np.rint(t * 2000.0).astype(int), force.size - 1)]
        m = fit_hte(env, f_ctrl, FS, max_lead_s=0.3)
        r2[subject] = m.r2
        assert m.a1 > 0, subject  # the agonist's envelope raises the extension force
        assert m.r2 > 0.7, (subject, m.r2)
    assert np.mean(list(r2.values())) > 0.8


# ---------------------------------------------------------------- simulated subject


def _simulate(name, seed, seconds=4.0):
    """A PD controller tracking the paper's sinusoid through R, EA, ER, FA, FR."""
    from kneeaan.hardware.sim import SimBackend, SimulatorSettings, load_virtual_subject
    from kneeaan.trajectory import SinusoidReference

    settings = SimulatorSettings()
    subject = load_virtual_subject(name)
    backend = SimBackend(settings, subject, "R", seed=seed)
    backend.open()
    dt = settings.dt_s
    ref = SinusoidReference()
    filt = EnvelopeFilter(settings.timing.emg_rate_hz, 2)
    gravity = backend.plant_params.gravity_torque
    ticks = int(seconds / dt)
    env = np.empty((5 * ticks, 2))
    tau = np.empty(5 * ticks)
    trial = np.repeat(np.arange(5), ticks)
    for c, condition in enumerate(("R", "EA", "ER", "FA", "FR")):
        backend.set_condition(condition)
        for k in range(ticks):
            t = k * dt
            fb = backend.actuator.read()
            env[c * ticks + k] = filt.update(backend.emg.read().samples_mv)
            tau[c * ticks + k] = backend.ground_truth()["tau_h"]
            theta_ref, theta_dot_ref = ref.theta(t), ref.theta_dot(t)
            backend.show_reference(theta_ref, theta_dot_ref)
            u = (60 * (theta_ref - fb.theta) + 6 * (theta_dot_ref - fb.theta_dot)
                 + gravity * math.sin(fb.theta))
            backend.actuator.command_torque(float(np.clip(u, -25, 25)))
            backend.advance(dt)
    backend.close()
    return env, tau, trial, subject


@pytest.mark.slow
def test_hte_on_simulated_emg():
    env, tau, trial, subject = _simulate("paper-S1", seed=1, seconds=8.0)
    m = fit_hte(env, tau, FS, cv_folds=5, trial_ids=trial)
    truth = subject.hte
    # the simulated torque is a nonlinear function of activation: a linear fit is close only
    assert m.a1 == pytest.approx(truth.a1, rel=0.15)
    assert m.a2 < 0 and m.a2 == pytest.approx(truth.a2, rel=0.35)
    # the causal 2 Hz envelope lags the torque (DESIGN §1.3): a negative lead
    assert -0.09 < m.lead_s < -0.05
    assert m.rmse_nm < 4.5 and m.cv_rmse_nm < 5.0  # a few N·m (the paper: 2.4–3.1 N·m)
    # held out (another seed): lag compensation beats holding over the MPC horizon
    env2, tau2, _, _ = _simulate("paper-S1", seed=2)
    err = {s: horizon_rmse(predict_horizon(m, env2, 100, DT, HorizonSettings(strategy=s)),
                           tau2)[::5]
           for s in ("hold", "compensate", "extrapolate")}
    assert err["compensate"].mean() < 0.98 * err["hold"].mean()
    assert err["compensate"][0] < err["hold"][0]
    assert err["extrapolate"][-1] > err["compensate"][-1]  # straight lines overshoot far out


@pytest.mark.parametrize("lead_s", [-0.066, 0.0, 0.03])
def test_compiled_predictor_equals_numpy(lead_s, mpc_cache_dir):
    """Every strategy, with and without a clip and across a reset: the generated kernel
    gives the numpy path's horizon (to summation order)."""
    env, _ = _estimates(600)
    for strategy in ("hold", "lead", "extrapolate", "compensate"):
        for clip in (None, 2.0):
            settings = HorizonSettings(strategy=strategy, clip_nm=clip)
            ref = HorizonPredictor(_model(lead_s), 96, DT, settings)
            fast = HorizonPredictor(_model(lead_s), 96, DT, settings, compiled=True,
                                    cache_dir=mpc_cache_dir)
            # the loop's form: only the ticks at the MPC's interval starts
            ticks = np.arange(0, 96, 5)
            sampled = [HorizonPredictor(_model(lead_s), 96, DT, settings, sample_ticks=ticks,
                                        compiled=c, cache_dir=mpc_cache_dir)
                       for c in (False, True)]
            assert fast.backend == "compiled" and ref.backend == "numpy"
            for i in range(600):
                if i == 300:
                    for p in (ref, fast, *sampled):
                        p.reset()
                full = ref.update(env[i])
                np.testing.assert_allclose(fast.update(env[i]), full, rtol=0, atol=1e-10)
                for p in sampled:
                    np.testing.assert_allclose(p.update(env[i]), full[ticks], rtol=0,
                                               atol=1e-10)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_predictor_fills_a_callers_buffer(compiled, mpc_cache_dir):
    """``out``: the horizon lands in the caller's array (the loop passes the MPC's
    parameter vector), the same values as the predictor's own; a bad buffer is refused."""
    env, _ = _estimates(200)
    ticks = np.arange(0, 96, 5)
    settings = HorizonSettings(strategy="compensate")
    own = HorizonPredictor(_model(-0.06), 96, DT, settings, sample_ticks=ticks)
    host = np.full(30, 7.0)
    buffer = host[5:25]
    theirs = HorizonPredictor(_model(-0.06), 96, DT, settings, sample_ticks=ticks,
                              out=buffer, compiled=compiled, cache_dir=mpc_cache_dir)
    assert theirs.tau_h_hat is buffer and (buffer == 0).all()
    for i in range(200):
        assert theirs.update(env[i]) is buffer
        np.testing.assert_allclose(buffer, own.update(env[i]), rtol=0, atol=1e-10)
    assert (host[:5] == 7.0).all() and (host[25:] == 7.0).all()
    theirs.reset()
    assert (buffer == 0).all()
    for bad in (np.zeros(19), np.zeros(20, dtype=np.float32), np.zeros(40)[::2]):
        with pytest.raises(DataError, match="out must be"):
            HorizonPredictor(_model(0.0), 96, DT, settings, sample_ticks=ticks, out=bad)
