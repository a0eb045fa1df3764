"""``on_emg_fault``: an EMG fault turns the HTE off and the session goes on (``passive``, the
default) or also safe-stops it (``stop``), in the supervisor and in a whole session."""

import numpy as np
import pytest

from kneeaan.control.flags import Flag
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
    assert sup.emg_ok and not sup.pop_events()
    t_fault = 100 * DT
    taus = [_tick(sup, t_fault + i * DT, EmgChunk(np.zeros(0), np.zeros((0, 2)), True))
            for i in range(100)]
    events = sup.pop_events()
    assert not sup.emg_ok and sup.flags & Flag.EMG_FAULT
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
