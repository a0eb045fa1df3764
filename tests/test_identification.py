"""Knee identification by truth recovery (paper, "Parametric Identification").

The trials are simulated here with ``kneeaan.model.rk4_step``: the paper's sinusoid at the
five identification frequencies, tracked by a proportional controller τe = K(θr − θ) at
500 Hz with 2 kHz plant sub-steps, a quantising encoder, the 25 N·m torque limit and
noise on the measured torque. The command is held over each tick, so it acts half a tick
after its timestamp (``torque_offset_s = dt/2``).
"""

import math

import numpy as np
import pytest

from kneeaan.errors import DataError
from kneeaan.identification import identify_knee, subtract_exoskeleton
from kneeaan.model import KneeParams, rk4_step, torque_for_motion
from kneeaan.trajectory import SinusoidReference

EXO = KneeParams(0.0377, 0.0207, 1.7536)
LIMBS = {
    "S1": KneeParams(0.4315, 0.1676, 14.256),
    "S2": KneeParams(0.1927, 0.1534, 7.5008),
    "S3": KneeParams(0.3060, 0.1575, 10.595),
}
FREQS_HZ = (0.1, 0.2, 0.25, 0.5, 1.0)
LABELS = [f"{f:g} Hz" for f in FREQS_HZ]
RATE_HZ = 500.0
DT_S = 1.0 / RATE_HZ
ENCODER_STEP_RAD = 2 * math.pi / 2**14
TORQUE_LIMIT_NM = 25.0


def simulate_p_control(params, gain, *, duration_s=20.0, noise_nm=0.05, seed=0):
    """One trial per frequency, all integrated together (a batch axis over frequencies).

    Returns t (n,), theta measured (n, 5), tau_e measured (n, 5), theta_ref (n, 5).
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * RATE_HZ))
    t = np.arange(n) * DT_S
    theta_ref = np.stack([SinusoidReference(frequency_hz=f).theta(t) for f in FREQS_HZ], 1)
    x = np.stack([theta_ref[0], np.zeros(len(FREQS_HZ))])
    theta_meas = np.empty_like(theta_ref)
    tau_meas = np.empty_like(theta_ref)
    for k in range(n):
        theta_meas[k] = np.round(x[0] / ENCODER_STEP_RAD) * ENCODER_STEP_RAD
        tau = np.clip(gain * (theta_ref[k] - theta_meas[k]), -TORQUE_LIMIT_NM, TORQUE_LIMIT_NM)
        tau_meas[k] = tau + noise_nm * rng.standard_normal(len(FREQS_HZ))
        x = rk4_step(x, tau, 0.0, params, DT_S, 4)
    return t, theta_meas, tau_meas, theta_ref


def _identify(run, **kwargs):
    t, theta, tau, _ = run
    kwargs.setdefault("torque_offset_s", DT_S / 2)
    return identify_knee([t] * len(FREQS_HZ), list(theta.T), list(tau.T), labels=LABELS,
                         **kwargs)


def _rel_err(est: KneeParams, true: KneeParams) -> dict[str, float]:
    return {k: abs(getattr(est, k) / getattr(true, k) - 1) for k in true.as_dict()}


@pytest.fixture(scope="module")
def exo_run():
    return simulate_p_control(EXO, 20.0, noise_nm=0.05, seed=1)


@pytest.fixture(scope="module")
def exo_fit(exo_run):
    return _identify(exo_run)


@pytest.fixture(scope="module", params=sorted(LIMBS))
def subject_run(request):
    name = request.param
    seed = 10 + sorted(LIMBS).index(name)
    return name, simulate_p_control(EXO + LIMBS[name], 100.0, noise_nm=0.3, seed=seed)


def test_exoskeleton_parameters_within_2_percent(exo_fit):
    errors = _rel_err(exo_fit.params, EXO)
    assert max(errors.values()) < 0.02, errors


def test_exoskeleton_fit_statistics(exo_run, exo_fit):
    t, theta, tau, theta_ref = exo_run
    assert np.sqrt(np.mean((theta - theta_ref) ** 2)) < 0.15  # the P loop tracks
    assert [tr.label for tr in exo_fit.trials] == LABELS
    assert set(exo_fit.rmse_by_label) == set(LABELS)
    trimmed = int(round(2 * (0.5 + DT_S / 2) * RATE_HZ))
    assert exo_fit.n_samples == pytest.approx(len(FREQS_HZ) * (t.size - trimmed), abs=10)
    assert exo_fit.residuals_nm.shape == (exo_fit.n_samples,)
    np.testing.assert_allclose(exo_fit.residuals_nm, exo_fit.tau_e_nm - exo_fit.tau_e_hat_nm)
    assert exo_fit.rmse_nm == pytest.approx(np.sqrt(np.mean(exo_fit.residuals_nm**2)))
    # filtered measurement noise of 0.05 N·m leaves a residual far below it
    assert exo_fit.rmse_nm < 0.05
    assert 1.0 <= exo_fit.condition_number < 100
    summary = exo_fit.summary()
    assert summary["params"] == exo_fit.params.as_dict()
    assert summary["rmse_by_label_nm"] == exo_fit.rmse_by_label
    assert [tr["label"] for tr in summary["trials"]] == LABELS


def test_limb_by_superposition(exo_fit, subject_run):
    name, run = subject_run
    combined = _identify(run)
    assert max(_rel_err(combined.params, EXO + LIMBS[name]).values()) < 0.05
    limb = subtract_exoskeleton(combined.params, exo_fit.params)
    errors = _rel_err(limb, LIMBS[name])
    assert errors["inertia"] < 0.05, (name, errors)
    assert errors["gravity_torque"] < 0.05, (name, errors)
    assert errors["damping"] < 0.20, (name, errors)


def test_hold_alignment_matters_for_damping(exo_run):
    # Without the half-tick shift of the held command, the torque appears 1 ms early:
    # a damping bias of several percent (δ·τg·cos θ − δ·J·ω² per unit velocity).
    shifted = _identify(exo_run, torque_offset_s=0.0)
    assert _rel_err(shifted.params, EXO)["damping"] > 0.05
    assert _rel_err(_identify(exo_run).params, EXO)["damping"] < 0.02


def test_trial_index_form_equals_list_form(exo_run, exo_fit):
    t, theta, tau, _ = exo_run
    n = t.size
    t_all = np.concatenate([t + 100.0 * i for i in range(len(FREQS_HZ))])
    trial = np.repeat(np.array(LABELS), n)
    fit = identify_knee(t_all, theta.T.ravel(), tau.T.ravel(), trial=trial, labels=LABELS,
                        torque_offset_s=DT_S / 2)
    for name, value in fit.params.as_dict().items():
        assert value == pytest.approx(getattr(exo_fit.params, name), rel=1e-9)
    assert fit.rmse_by_label == pytest.approx(exo_fit.rmse_by_label, rel=1e-9)


def test_noise_free_analytic_motion_is_recovered_exactly():
    params = EXO + LIMBS["S2"]
    ts, thetas, taus = [], [], []
    for f in FREQS_HZ:
        ref = SinusoidReference(frequency_hz=f)
        t = np.arange(0.0, 12.0, DT_S)
        th, thd, thdd = ref.theta(t), ref.theta_dot(t), ref.theta_ddot(t)
        ts.append(t)
        thetas.append(th)
        taus.append(torque_for_motion(th, thd, thdd, 0.0, params))
    fit = identify_knee(ts, thetas, taus)
    assert max(_rel_err(fit.params, params).values()) < 1e-3
    assert fit.rmse_nm < 1e-3


def test_repeated_labels_are_pooled(exo_run):
    t, theta, tau, _ = exo_run
    fit = identify_knee([t, t], [theta[:, 4], theta[:, 3]], [tau[:, 4], tau[:, 3]],
                        labels=["fast", "fast"], torque_offset_s=DT_S / 2)
    assert list(fit.rmse_by_label) == ["fast"]
    assert fit.rmse_by_label["fast"] == pytest.approx(fit.rmse_nm)


def test_too_short_trial_is_refused_with_its_label(exo_run):
    t, theta, tau, _ = exo_run
    short = slice(0, int(1.5 * RATE_HZ))
    with pytest.raises(DataError, match=r"'1 Hz'.*at least 1 s"):
        identify_knee([t, t[short]], [theta[:, 0], theta[short, 4]],
                      [tau[:, 0], tau[short, 4]], labels=["0.1 Hz", "1 Hz"])


def test_joint_at_rest_is_a_degenerate_regression():
    t = np.arange(0.0, 10.0, DT_S)
    theta = np.full_like(t, 0.4)
    tau = EXO.gravity_torque * np.sin(theta)
    with pytest.raises(DataError, match="degenerate regression"):
        identify_knee(t, theta, tau)


def test_collinear_regressors_are_a_degenerate_regression():
    # One frequency about θ = 0: θ̈ = −ω²·θ ≈ −ω²·sin θ, the inertia and gravity columns
    # nearly coincide (condition number ≈ 500) and J, τg cannot be told apart.
    t = np.arange(0.0, 20.0, DT_S)
    ref = SinusoidReference(offset_rad=0.0, amplitude_rad=0.3, frequency_hz=0.25)
    theta = ref.theta(t)
    tau = torque_for_motion(theta, ref.theta_dot(t), ref.theta_ddot(t), 0.0, EXO)
    with pytest.raises(DataError, match="degenerate regression, condition number 5"):
        identify_knee(t, theta, tau)


def test_malformed_input_is_refused():
    t = np.arange(0.0, 5.0, DT_S)
    theta = 0.7 + 0.5 * np.cos(t)
    with pytest.raises(DataError, match="lengths|shapes"):
        identify_knee([t], [theta], [theta[:-1]])
    with pytest.raises(DataError, match="non-finite"):
        identify_knee(t, np.where(t > 2, np.nan, theta), theta)
    gap = np.r_[t[:1000], t[1200:]]
    with pytest.raises(DataError, match="not uniformly sampled"):
        identify_knee(gap, np.cos(gap), np.cos(gap))
    with pytest.raises(DataError, match="increase"):
        identify_knee(t[::-1], theta, theta)
    with pytest.raises(DataError, match="2 labels for 1 trials"):
        identify_knee(t, theta, theta, labels=["a", "b"])


def test_non_physical_fit_is_reported():
    # Torque of the wrong sign (a sign error in the log): negative inertia and gravity.
    t = np.arange(0.0, 10.0, DT_S)
    ref = SinusoidReference(frequency_hz=0.5)
    th = ref.theta(t)
    tau = -torque_for_motion(th, ref.theta_dot(t), ref.theta_ddot(t), 0.0, EXO)
    with pytest.raises(DataError, match="not physical.*inertia"):
        identify_knee(t, th, tau)


def test_superposition_refuses_non_physical_limb():
    combined = KneeParams(0.2, 0.01, 9.0)
    with pytest.raises(DataError, match=r"damping = 0\.01 - 0\.0207 = -0\.0107"):
        subtract_exoskeleton(combined, EXO)
    with pytest.raises(DataError, match="inertia"):
        subtract_exoskeleton(EXO, EXO)
    limb = subtract_exoskeleton(EXO + LIMBS["S1"], EXO)
    assert limb.inertia == pytest.approx(LIMBS["S1"].inertia)
    assert limb.damping == pytest.approx(LIMBS["S1"].damping)
    assert limb.gravity_torque == pytest.approx(LIMBS["S1"].gravity_torque)
