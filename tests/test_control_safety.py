"""The safety supervisor on its own: every row of DESIGN §6 it answers, tick by tick."""

import math

import numpy as np
import pytest

from kneeaan.control.flags import Flag
from kneeaan.control.safety import SafetySettings, SafetySupervisor
from kneeaan.hardware.base import EmgChunk, JointFeedback

DT = 0.002
FS = 2048.0


def feedback(t, theta=0.7, theta_dot=0.0, fault=None):
    return JointFeedback(t_s=t, theta=theta, theta_dot=theta_dot, tau_e_measured=0.0,
                         device_fault=fault)


class EmgFeed:
    """Chunks of band-limited noise at 2048 Hz, ~4 samples per 2 ms tick."""

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        self.n = 0

    def chunk(self, t, kind="clean"):
        k = int(math.floor((t + DT) * FS)) - self.n
        t_s = (self.n + np.arange(k)) / FS
        self.n += k
        x = 0.05 * self.rng.standard_normal((k, 2))
        if kind == "nan":
            x[0, 1] = np.nan
        elif kind == "flat":
            x[:] = 0.0
        elif kind == "saturated":
            x = np.clip(40.0 * x, -1.0, 1.0)
        elif kind == "none":
            return EmgChunk(np.zeros(0), np.zeros((0, 2)))
        return EmgChunk(t_s, x)


def run_stop(sup, t0, tau0, n_ticks, theta_dot=0.0):
    """Tick the torque shaping of a stopping supervisor; return times and torques."""
    ts, taus = [], []
    for i in range(n_ticks):
        t = t0 + i * DT
        sup.begin_tick()
        taus.append(sup.shape_torque(t, tau0, theta_dot))
        ts.append(t)
    return np.array(ts), np.array(taus)


def test_torque_beyond_limit_is_clamped_with_one_event_per_episode():
    sup = SafetySupervisor(SafetySettings(tau_limit_nm=20.0))
    out = []
    for i, tau in enumerate([5.0, 30.0, 40.0, -50.0, 3.0, 25.0]):
        sup.begin_tick()
        out.append(sup.shape_torque(i * DT, tau, 0.0))
        assert bool(sup.flags & Flag.TORQUE_CLAMPED) == (abs(tau) > 20.0)
    assert out == [5.0, 20.0, 20.0, -20.0, 3.0, 20.0]
    kinds = [k for _, k, _ in sup.pop_events()]
    assert kinds == ["torque-clamp", "torque-clamp"]  # two episodes
    assert not sup.stopping


def test_nonfinite_torque_triggers_a_safe_stop_ramping_to_zero_in_time():
    settings = SafetySettings(safe_stop_ramp_s=0.1)
    sup = SafetySupervisor(settings)
    sup.begin_tick()
    assert sup.shape_torque(0.0, 12.0, 0.0) == 12.0
    sup.begin_tick()
    tau = sup.shape_torque(DT, math.nan, 0.0)
    assert math.isfinite(tau) and sup.flags & Flag.NONFINITE_TORQUE and sup.stopping
    ts, taus = run_stop(sup, 2 * DT, 12.0, 80)
    assert np.all(np.abs(np.diff(taus)) <= 12.0 * DT / 0.1 + 1e-9)  # a ramp, no jump
    done = ts >= DT + 0.1
    assert np.all(taus[done] == 0.0) and sup.stopped
    kinds = [k for _, k, _ in sup.pop_events()]
    assert kinds == ["nonfinite-torque", "safe-stop", "stopped"]


def test_damping_safe_torque_opposes_velocity_after_the_ramp():
    sup = SafetySupervisor(SafetySettings(safe_torque="damping", safe_damping=2.0,
                                          safe_stop_ramp_s=0.05))
    sup.begin_tick()
    sup.shape_torque(0.0, 8.0, 1.5)
    sup.trigger_stop(0.0, "stop-requested", "test")
    _, taus = run_stop(sup, DT, 8.0, 40, theta_dot=1.5)
    assert taus[-1] == pytest.approx(-3.0) and sup.stopped


@pytest.mark.parametrize(
    ("fb", "flag", "kind"),
    [
        (feedback(0.1, theta=1.4 + 0.16), Flag.STATE_LIMIT, "state-limit"),
        (feedback(0.1, theta=-0.16), Flag.STATE_LIMIT, "state-limit"),
        (feedback(0.1, theta_dot=-5.1), Flag.STATE_LIMIT, "state-limit"),
        (feedback(0.1, theta=math.nan), Flag.ENCODER_FAULT, "encoder-fault"),
        (feedback(0.1, theta_dot=math.inf), Flag.ENCODER_FAULT, "encoder-fault"),
        (feedback(0.1, fault="m-stop"), Flag.DEVICE_FAULT, "device-fault"),
    ],
)
def test_feedback_faults_stop_safely(fb, flag, kind):
    sup = SafetySupervisor(SafetySettings(safe_torque="damping"))
    sup.begin_tick()
    sup.check_feedback(feedback(0.098))
    assert not sup.stopping and sup.flags == 0
    sup.begin_tick()
    sup.check_feedback(fb)
    assert sup.flags & flag and sup.stopping
    kinds = [k for _, k, _ in sup.pop_events()]
    assert kinds == [kind, "safe-stop"]
    if kind == "encoder-fault":  # the velocity is not trustworthy: ramp to zero torque
        assert sup.safe_torque(3.0) == 0.0


def test_state_within_limits_plus_margin_is_no_fault():
    sup = SafetySupervisor(SafetySettings())
    for fb in (feedback(0.0, theta=-0.14), feedback(0.0, theta=1.54),
               feedback(0.0, theta_dot=4.9)):
        sup.begin_tick()
        assert sup.check_feedback(fb)
        assert not sup.stopping


def _run_emg(sup, feed, kinds_by_tick):
    ok = []
    for i, kind in enumerate(kinds_by_tick):
        t = i * DT
        sup.begin_tick()
        sup.check_emg(t, feed.chunk(t, kind))
        ok.append(sup.emg_ok)
    return np.array(ok)


@pytest.mark.parametrize("kind", ["nan", "flat", "saturated", "none"])
def test_emg_faults_switch_the_hte_off_and_back_on_with_hysteresis(kind):
    settings = SafetySettings(emg_recover_s=0.2)
    sup = SafetySupervisor(settings)
    feed = EmgFeed()
    clean1, bad, clean2 = 200, 200 if kind != "nan" else 1, 400  # ticks of 2 ms
    ok = _run_emg(sup, feed, ["clean"] * clean1 + [kind] * bad + ["clean"] * clean2)
    assert ok[:clean1].all()
    off = np.flatnonzero(~ok)
    assert off.size, "the fault was not detected"
    onset_s = (off[0] - clean1) * DT
    # non-finite at once; stale after 50 ms; flat/saturated within the check window
    assert onset_s <= {"nan": 0.0, "none": 0.052, "flat": 0.3, "saturated": 0.3}[kind]
    assert ok[-1], "the HTE never came back"
    back = off[-1] + 1
    assert back * DT >= (clean1 + bad) * DT + settings.emg_recover_s - 1e-9
    kinds = [k for _, k, _ in sup.pop_events()]
    assert kinds == ["emg-fault", "emg-recovered"]


def test_solver_fallback_lasts_at_most_k_ticks_then_stops():
    sup = SafetySupervisor(SafetySettings(max_fallback_ticks=5))
    for i in range(5):
        sup.begin_tick()
        assert not sup.check_solver(i * DT, False, False, "test")
        assert sup.flags & Flag.MPC_FALLBACK and not sup.stopping
    sup.begin_tick()
    sup.check_solver(5 * DT, False, False, "test")
    assert sup.stopping
    kinds = [k for _, k, _ in sup.pop_events()]
    assert kinds == ["mpc-failure", "mpc-fallback-exhausted", "safe-stop"]


def test_a_short_solver_outage_recovers_without_stopping():
    sup = SafetySupervisor(SafetySettings(max_fallback_ticks=5))
    outcomes = [True, False, False, True, True]
    for i, ok in enumerate(outcomes):
        sup.begin_tick()
        assert sup.check_solver(i * DT, ok, not ok, "overrun") == ok
    assert not sup.stopping
    kinds = [k for _, k, _ in sup.pop_events()]
    assert kinds == ["mpc-overrun", "mpc-recovered"]


def test_soft_start_ramps_from_the_measured_torque():
    sup = SafetySupervisor(SafetySettings(), soft_start_s=0.5)
    sup.reset(1.0, -4.0)
    taus, flags = [], []
    for i in range(400):
        sup.begin_tick()
        taus.append(sup.shape_torque(1.0 + i * DT, 10.0, 0.0))
        flags.append(bool(sup.flags & Flag.SOFT_START))
    taus = np.array(taus)
    assert taus[0] == -4.0
    assert np.max(np.abs(np.diff(taus))) <= 14.0 * DT / 0.5 + 1e-9
    assert np.all(taus[250:] == 10.0) and not any(flags[251:]) and all(flags[:250])


def test_emergency_stop_shortens_a_running_ramp():
    sup = SafetySupervisor(SafetySettings(safe_stop_ramp_s=1.0, estop_ramp_s=0.02))
    sup.begin_tick()
    sup.shape_torque(0.0, 20.0, 0.0)
    sup.trigger_stop(0.0, "stop-requested", "end of plan")
    run_stop(sup, DT, 0.0, 10)
    sup.trigger_stop(10 * DT, "estop", "e-stop", emergency=True)
    ts, taus = run_stop(sup, 11 * DT, 0.0, 15)
    assert sup.stopped and taus[ts >= 10 * DT + 0.02].max() == 0.0
