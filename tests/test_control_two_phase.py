"""The law's two phases: ``control`` (readings → torque, the tick's latency) and
``complete_tick`` (EMG window checks and the record, after the command)."""

import numpy as np
from control_truth import SIM, SUBJECT, truth_config

from kneeaan.control.flags import Flag
from kneeaan.control.law import ControlLaw
from kneeaan.control.record import RECORD_DTYPE
from kneeaan.hardware.sim import SimBackend

TICKS = 1500  # 3 s at 500 Hz


def _drive(law: ControlLaw, step, condition: str = "EA", faults=()) -> np.ndarray:
    backend = SimBackend(SIM, SUBJECT, condition, seed=4)
    for kind, at_s, dur in faults:
        backend.schedule_fault(kind, at_s, dur)
    backend.open()
    records = np.zeros(TICKS, RECORD_DTYPE)
    record = np.zeros((), RECORD_DTYPE)  # one 0-d record reused, as the real-time loop does
    for i in range(TICKS):
        feedback = backend.actuator.read()
        tau_e = step(law, feedback, backend.emg.read(), record, backend)
        records[i] = record
        backend.advance(1.0 / law.cfg.rate_hz)
        del tau_e
    backend.close()
    return records


def _tick(law, feedback, emg, record, backend):
    tau_e = law.tick(feedback, emg, record)
    backend.actuator.command_torque(tau_e)
    return tau_e


def _two_phase(law, feedback, emg, record, backend):
    tau_e = law.control(feedback, emg, record)
    backend.actuator.command_torque(tau_e)
    law.complete_tick()
    return tau_e


def test_two_phases_equal_one_tick_bit_for_bit_with_emg_faults():
    """The EMG window verdict (here saturation, found by the window pass) is taken after
    the command in both forms, so records are identical, flags included; a dropout (stale,
    judged before the command) likewise."""
    faults = [("emg-dropout", 0.8, 0.3), ("emg-saturation", 1.8, 0.6)]
    one = _drive(ControlLaw.from_config(truth_config()), _tick, faults=faults)
    two = _drive(ControlLaw.from_config(truth_config()), _two_phase, faults=faults)
    for name in RECORD_DTYPE.names:
        if name != "solve_time":  # wall-clock
            assert one[name].tobytes() == two[name].tobytes(), name
    assert np.isfinite(one["tau_e"]).all() and (one["emg_count"] > 0).any()
    emg_fault = (one["flags"] & int(Flag.EMG_FAULT)) != 0
    t = one["t"]
    assert emg_fault[(t > 0.9) & (t < 1.1)].all()  # stale
    assert emg_fault[(t > 2.0) & (t < 2.4)].all()  # saturated
    assert not emg_fault[t < 0.8].any()


def test_record_is_written_by_complete_tick_and_a_forgotten_one_is_run_by_the_next_control():
    law = ControlLaw.from_config(truth_config())
    backend = SimBackend(SIM, SUBJECT, "EA", seed=4)
    backend.open()
    backend.advance(0.002)
    record = np.zeros((), RECORD_DTYPE)
    law.control(backend.actuator.read(), backend.emg.read(), record)
    assert record["theta_ref"] == 0.0 and record["emg_count"] == 0  # not written yet
    law.complete_tick()
    t0, count0 = float(record["t"]), int(record["emg_count"])
    assert count0 > 0 and np.isfinite(record["theta_ref"])
    backend.advance(0.002)
    second = np.zeros((), RECORD_DTYPE)
    law.control(backend.actuator.read(), backend.emg.read(), second)
    backend.advance(0.002)
    third = np.zeros((), RECORD_DTYPE)
    law.control(backend.actuator.read(), backend.emg.read(), third)  # completes `second`
    assert float(second["t"]) > t0 and int(second["emg_count"]) > 0
    assert third["theta_ref"] == 0.0
    law.complete_tick()
    assert float(third["t"]) > float(second["t"])
    backend.close()
