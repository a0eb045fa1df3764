"""The HTE reference torque τhr = τe,R − τe,C, aligned by the phase of the cycle."""

import numpy as np
import pytest

from kneeaan.errors import DataError
from kneeaan.identification import (
    HteTrial,
    build_hte_dataset,
    phase_average,
    reference_human_torque,
)
from kneeaan.model import KneeParams, rk4_step, torque_for_motion
from kneeaan.trajectory import SinusoidReference

RATE_HZ = 500.0
DT_S = 1.0 / RATE_HZ
REF = SinusoidReference(frequency_hz=0.25)
COMBINED_S1 = KneeParams(0.0377, 0.0207, 1.7536) + KneeParams(0.4315, 0.1676, 14.256)


def _human_torque(phase, condition):
    """A known human torque: ±8 N·m half-sine in the extension or the flexion phase."""
    ext = np.where(phase < 0.5, np.sin(2 * np.pi * phase), 0.0)
    flex = np.where(phase >= 0.5, np.sin(2 * np.pi * phase), 0.0)  # ≤ 0
    return {"R": 0 * phase, "EA": 8 * ext, "ER": -8 * ext, "FA": 8 * flex,
            "FR": -8 * flex}[condition]


def _synthetic_envelope(tau_h):
    return np.column_stack([0.01 + np.maximum(tau_h, 0) / 200, 0.01 + np.maximum(-tau_h, 0) / 100])


def simulate_stiff_tracking(conditions, *, cycles=6, start_phases=None, noise_nm=0.1,
                            seed=0):
    """S1 tracking the 0.25 Hz reference under a stiff PD law plus model feed-forward
    (a stand-in for the MPC with m = 1, high tracking weight and no human torque in its
    model), with a known human torque per condition; every condition integrated at once.
    Each trial starts at its own phase of the reference (``start_phases``, cycles).

    Returns the phase (n, c), measured tau_e (n, c) and true tau_h (n, c).
    """
    rng = np.random.default_rng(seed)
    c = len(conditions)
    start = np.zeros(c) if start_phases is None else np.asarray(start_phases, float)
    n = int(round(cycles * REF.period_s * RATE_HZ))
    t_ref = np.arange(n)[:, None] * DT_S + start[None, :] * REF.period_s
    theta_r, theta_dr = REF.theta(t_ref), REF.theta_dot(t_ref)
    feed_forward = torque_for_motion(theta_r, theta_dr, REF.theta_ddot(t_ref), 0.0,
                                     COMBINED_S1)
    phase = REF.phase(t_ref)
    x = np.stack([theta_r[0], theta_dr[0]])
    tau_meas, tau_h_true = np.empty((n, c)), np.empty((n, c))
    for k in range(n):
        tau_h = np.array([_human_torque(phase[k, i], cond) for i, cond in
                          enumerate(conditions)])
        tau = feed_forward[k] + 600.0 * (theta_r[k] - x[0]) + 30.0 * (theta_dr[k] - x[1])
        tau_meas[k] = tau + noise_nm * rng.standard_normal(c)
        tau_h_true[k] = tau_h
        x = rk4_step(x, tau, tau_h, COMBINED_S1, DT_S, 4)
    return phase, tau_meas, tau_h_true


@pytest.fixture(scope="module")
def closed_loop():
    conditions = ("R", "EA", "ER", "FA", "FR")
    phase, tau_e, tau_h = simulate_stiff_tracking(conditions,
                                                  start_phases=(0.0, 0.3, 0.55, 0.8, 0.1))
    trials = [HteTrial(cond, phase[:, i], tau_e[:, i], _synthetic_envelope(tau_h[:, i]),
                       label=f"hte-{cond}") for i, cond in enumerate(conditions)]
    return conditions, trials, tau_h


def test_phase_aligned_reference_recovers_known_human_torque(closed_loop):
    conditions, trials, tau_h = closed_loop
    profile = phase_average(trials[0].phase, trials[0].tau_e)
    for i, cond in enumerate(conditions[1:], start=1):
        tau_hr = reference_human_torque(trials[i].phase, trials[i].tau_e, profile)
        err = np.sqrt(np.mean((tau_hr - tau_h[:, i]) ** 2))
        assert err < 0.1 * np.sqrt(np.mean(tau_h[:, i] ** 2)), (cond, err)
        # the sign of the person's contribution is what the HTE must learn
        active = np.abs(tau_h[:, i]) > 4
        assert np.all(np.sign(tau_hr[active]) == np.sign(tau_h[active, i])), cond


def test_subtraction_by_time_instead_of_phase_fails(closed_loop):
    # The trials start at different phases: subtracting sample by sample is wrong, which
    # is what the phase alignment is for.
    _, trials, tau_h = closed_loop
    naive = trials[0].tau_e - trials[1].tau_e
    assert np.sqrt(np.mean((naive - tau_h[:, 1]) ** 2)) > 5.0


def test_dataset_concatenates_conditions_for_the_hte_fit(closed_loop):
    conditions, trials, tau_h = closed_loop
    data = build_hte_dataset(trials)
    n = trials[0].tau_e.size
    assert data.n_samples == len(conditions) * n
    assert data.envelope.shape == (data.n_samples, 2)
    np.testing.assert_array_equal(data.envelope, np.concatenate([tr.envelope for tr in trials]))
    assert list(data.condition[::n]) == list(conditions)
    assert data.trial_labels == tuple(f"hte-{c}" for c in conditions)
    np.testing.assert_array_equal(data.segment_starts, np.arange(len(conditions)) * n)
    # relaxed samples: τhr is only their deviation from their own cycle mean (noise)
    assert np.sqrt(np.mean(data.tau_ref[:n] ** 2)) < 0.3
    # every sample against the truth
    assert np.sqrt(np.mean((data.tau_ref - tau_h.T.ravel()) ** 2)) < 0.5
    assert data.tau_ref_range_nm == pytest.approx(16.0, rel=0.1)
    without_r = build_hte_dataset(trials, include_relaxed=False)
    assert without_r.n_samples == 4 * n
    assert "R" not in set(without_r.condition)


def test_reference_torque_value_by_value():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 24.0, DT_S)

    def baseline(phase):
        return 3.0 + 10.0 * np.sin(2 * np.pi * phase) + 2.0 * np.cos(4 * np.pi * phase)

    def human(phase):
        return 5.0 * np.sin(2 * np.pi * phase) ** 3

    phase_r = REF.phase(t)
    phase_c = REF.phase(t + 1.7)
    profile = phase_average(phase_r, baseline(phase_r) + 0.1 * rng.standard_normal(t.size))
    tau_c = baseline(phase_c) - human(phase_c)
    tau_hr = reference_human_torque(phase_c, tau_c, profile)
    np.testing.assert_allclose(tau_hr, human(phase_c), atol=0.06)
    assert profile.count.sum() == t.size
    # the profile is periodic: phase 1.25 is phase 0.25
    assert profile(1.25) == pytest.approx(profile(0.25))


def test_relaxed_trials_must_cover_the_cycle():
    phase = np.linspace(0.0, 0.45, 900)
    with pytest.raises(DataError, match=r"phase bins hold no sample \(first gap at phase 0\.45"):
        phase_average(phase, np.zeros_like(phase))


def test_dataset_needs_a_baseline_and_an_effort_trial():
    phase = REF.phase(np.arange(0.0, 8.0, DT_S))
    zeros = np.zeros_like(phase)
    env = np.zeros((phase.size, 2))
    relaxed = HteTrial("R", phase, zeros, env)
    effort = HteTrial("EA", phase, zeros, env)
    with pytest.raises(DataError, match="no trial in the relaxed condition 'R'.*'EA'"):
        build_hte_dataset([effort])
    with pytest.raises(DataError, match="no trial in an effort condition"):
        build_hte_dataset([relaxed])
    with pytest.raises(DataError, match=r"envelope \(10, 2\)"):
        build_hte_dataset([relaxed, HteTrial("EA", phase, zeros, env[:10])])
    bad = zeros.copy()
    bad[5] = np.nan
    with pytest.raises(DataError, match="tau_e has non-finite"):
        build_hte_dataset([relaxed, HteTrial("EA", phase, bad, env)])
