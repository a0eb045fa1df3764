"""``on_emg_fault``: an EMG fault turns the HTE off and the session goes on (``passive``, the
default) or also safe-stops it (``stop``), in the supervisor and in a whole session."""

import numpy as np
import pytest

from kneeaan.control.safety import SafetySettings, SafetySupervisor
from kneeaan.hardware.base import EmgChunk, JointFeedback

DT = 0.002
FS = 2048.0


def _tick(sup, t, chunk):
    sup.begin_tick()
    sup.check_feedback(JointFeedback(t, 0.7, 0.0, 0.0, None))
    sup.check_emg(t, chunk)
    return sup.shape_torque(t, 5.0, 0.0)


@pytest.mark.parametrize("answer", ["passive", "stop"])
def test_stale_emg_turns_the_hte_off_and_stops_only_when_configured(answer):
    sup = SafetySupervisor(SafetySettings(on_emg_fault=answer, safe_stop_ramp_s=0.1))
    rng = np.random.default_rng(1)
    for i in range(100):  # 0.2 s of clean EMG
        t = i * DT
        assert _tick(sup, t, EmgChunk(t + np.arange(4) / FS, 0.05 * rng.standard_normal((4, 2)),
                                      False)) == 5.0
    assert sup.emg_ok and not sup.emg_flagged and not sup.pop_events()
    t_fault = 100 * DT
    taus = [_tick(sup, t_fault + i * DT, EmgChunk(np.zeros(0), np.zeros((0, 2)), True))
            for i in range(100)]
    events = sup.pop_events()
    assert not sup.emg_ok and sup.emg_flagged  # the law's records carry Flag.EMG_FAULT
    assert events[0][:2] == (t_fault, "emg-fault") and "stale" in events[0][2]
    if answer == "passive":
        assert [k for _, k, _ in events] == ["emg-fault"]
        assert not sup.stopping and taus == [5.0] * 100  # the law's torque goes on
    else:
        assert [k for _, k, _ in events] == ["emg-fault", "safe-stop", "stopped"]
        assert events[1][0] == t_fault and sup.stopped
        assert taus[0] == 5.0 and taus[-1] == 0.0  # ramped from the law's torque to zero
        assert np.all(np.diff(taus) <= 0)


def test_on_emg_fault_is_validated():
    with pytest.raises(ValueError, match="on_emg_fault"):
        SafetySettings(on_emg_fault="ignore")


@pytest.fixture(scope="module")
def pd_config(tmp_path_factory):
    from cli_run import run_cli

    from kneeaan.control.law import law_config_from_profiles
    from kneeaan.storage import ProfileStore

    home = tmp_path_factory.mktemp("home")
    assert run_cli(home, "subject", "new", "S1", "--from-virtual", "paper-S1") == 0
    store = ProfileStore(home)
    return lambda answer: law_config_from_profiles(
        store.load_subject("S1"), store.load_device(), mode="pd",
        overrides={"safety": {"on_emg_fault": answer}})


@pytest.mark.parametrize("answer", ["passive", "stop"])
def test_simulated_dropout_in_a_two_trial_session(pd_config, tmp_path, answer):
    """The same answer on the simulator's EMG path, across a trial boundary, with the
    log's events in time order and each boundary at its tick."""
    from kneeaan.control.plan import Segment, SessionPlan
    from kneeaan.control.realtime import BackendSpec, LoopSettings, SimFault
    from kneeaan.hardware.sim import load_virtual_subject
    from kneeaan.storage import read_session_log
    from kneeaan.trajectory import SinusoidReference
    from kneeaan.workflows.inprocess import run_session_in_process

    plan = SessionPlan(segments=(
        Segment(label="slow", duration_s=1.0),
        Segment(label="fast", duration_s=1.0, reference=SinusoidReference(frequency_hz=0.5))))
    backend = BackendSpec(virtual_subject=load_virtual_subject("paper-S1").model_dump(
        mode="json"), faults=(SimFault(kind="emg-dropout", at_s=1.5),))
    attrs = {"subject_id": "S1", "mode": "pd", "condition": "R", "backend": "sim"}
    result = run_session_in_process(plan, law_config=pd_config(answer),
                                    log_path=tmp_path / "s.h5", attrs=attrs,
                                    backend=backend, loop=LoopSettings(paced=False))
    log = read_session_log(result.log_path)
    times = [t for t, _, _ in log.events]
    assert times == sorted(times)
    boundaries = [(t, k, m.split()[0]) for t, k, m in log.events if k.startswith("trial")]
    t_fault = next(t for t, k, _ in log.events if k == "emg-fault")
    assert 1.5 <= t_fault <= 1.6  # the simulator's stale timeout
    tau_h = log.control["tau_h_hat"]
    after = log.control["t"] > t_fault
    assert np.all(tau_h[after] == 0.0) and np.ptp(tau_h[~after]) > 0.5
    if answer == "passive":
        assert result.completed
        assert boundaries == [(0.0, "trial-start", "label=slow"), (1.0, "trial-end", "label=slow"),
                              (1.0, "trial-start", "label=fast"), (2.0, "trial-end", "label=fast")]
    else:
        assert not result.completed
        assert boundaries[:3] == [(0.0, "trial-start", "label=slow"),
                                  (1.0, "trial-end", "label=slow"),
                                  (1.0, "trial-start", "label=fast")]
        assert len(boundaries) == 4 and boundaries[3][1:] == ("trial-end", "label=fast")
        t_end, message = next((t, m) for t, k, m in log.events if k == "trial-end" and t > 1.0)
        assert "interrupted=1" in message
        assert t_end == pytest.approx(t_fault + 0.2, abs=0.003)  # the safe-stop ramp
        assert log.control["tau_e"][-1] == 0.0


def test_a_fault_stop_crossing_the_end_of_the_plan_is_not_a_completed_session(pd_config,
                                                                              tmp_path):
    """The EMG fault's safe stop starts 50 ms before the plan's end and ramps past it: the
    session ended on the fault, not at the end of its plan."""
    from kneeaan.control.plan import SessionPlan
    from kneeaan.control.realtime import BackendSpec, LoopSettings, SimFault
    from kneeaan.hardware.sim import load_virtual_subject
    from kneeaan.storage import read_session_log
    from kneeaan.workflows.inprocess import run_session_in_process

    backend = BackendSpec(virtual_subject=load_virtual_subject("paper-S1").model_dump(
        mode="json"), faults=(SimFault(kind="emg-dropout", at_s=0.9),))
    attrs = {"subject_id": "S1", "mode": "pd", "condition": "R", "backend": "sim"}
    result = run_session_in_process(SessionPlan.single("R", 1.0), law_config=pd_config("stop"),
                                    log_path=tmp_path / "s.h5", attrs=attrs, backend=backend,
                                    loop=LoopSettings(paced=False))
    log = read_session_log(result.log_path)
    t_fault = next(t for t, k, _ in log.events if k == "emg-fault")
    assert 0.9 < t_fault < 1.0 and log.control["t"][-1] > 1.05
    assert not result.completed
    assert result.end_reason == "safe stop by the safety supervisor"
    assert "stop-requested" not in [k for _, k, _ in log.events]
    trial_end = [(t, m) for t, k, m in log.events if k == "trial-end"]
    assert len(trial_end) == 1 and "interrupted=1" in trial_end[0][1]
