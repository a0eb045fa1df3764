"""The law's two phases: ``control`` (joint reading → torque, the tick's latency) and
``complete_tick`` (after the command: the record, and the EMG read then turned into the
next tick's human-torque horizon)."""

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
    tau_e = law.control(feedback, record)
    backend.actuator.command_torque(tau_e)
    law.complete_tick(emg)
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


def test_the_emg_read_after_a_command_shapes_the_next_tick_only():
    """τ̂h of tick k comes from EMG up to tick k − 1: the record says what was used."""
    cfg = truth_config(preset="paper")  # horizon prediction "hold": τ̂h = HTE(envelope)
    law = ControlLaw.from_config(cfg)
    backend = SimBackend(SIM, SUBJECT, "EA", seed=4)
    backend.open()
    hte = cfg.hte
    recs = []
    for _ in range(400):
        record = np.zeros((), RECORD_DTYPE)
        law.control(backend.actuator.read(), record)
        assert record["theta_ref"] == 0.0 and record["emg_count"] == 0  # not written yet
        law.complete_tick(backend.emg.read())
        recs.append(record)
        backend.advance(0.002)
    recs = np.array(recs)
    assert (recs["emg_count"][1:] > 0).all()
    env = recs["emg_envelope"]
    # the estimate each tick used is the HTE of the envelope its record holds
    np.testing.assert_allclose(recs["tau_h_hat"], hte.b0 + hte.a1 * env[:, 0]
                               + hte.a2 * env[:, 1], rtol=1e-12, atol=1e-12)
    assert np.ptp(recs["tau_h_hat"]) > 0.2  # it moves: the check is not on a constant
    # the record's envelope is the filter's state before this tick's samples: replaying
    # the logged raw EMG through a fresh filter gives it one tick later
    from kneeaan.emg import EnvelopeFilter
    replay = EnvelopeFilter(SIM.timing.emg_rate_hz, 2)
    for k in range(399):
        chunk = recs["emg_raw"][k, :recs["emg_count"][k]].astype(float)
        after_k = replay.update(chunk).copy()
        np.testing.assert_allclose(env[k + 1], after_k, rtol=1e-5, atol=1e-7)
    backend.close()


def test_a_forgotten_complete_tick_is_run_by_the_next_control_without_emg():
    law = ControlLaw.from_config(truth_config())
    backend = SimBackend(SIM, SUBJECT, "EA", seed=4)
    backend.open()
    backend.advance(0.002)
    first = np.zeros((), RECORD_DTYPE)
    law.control(backend.actuator.read(), first)
    backend.advance(0.002)
    second = np.zeros((), RECORD_DTYPE)
    law.control(backend.actuator.read(), second)  # completes `first`, with no EMG
    assert np.isfinite(first["theta_ref"]) and first["emg_count"] == 0
    assert second["theta_ref"] == 0.0
    law.complete_tick(backend.emg.read())
    assert float(second["t"]) > float(first["t"]) and second["emg_count"] > 0
    backend.close()


def _drive_skipping(law: ControlLaw, condition: str, *, prepared: bool, skip_at=(),
                    parameter_at=None, ticks: int = TICKS) -> np.ndarray:
    """Two-phase ticks on the simulator; at the ticks in ``skip_at`` the backend advances
    three periods (two deadlines skipped); at ``parameter_at = (tick, name, value)`` a
    run-time parameter changes between ticks. ``prepared=False`` drops the horizon the
    law prepared after each command, so every tick computes it at the reading's time."""
    backend = SimBackend(SIM, SUBJECT, condition, seed=4)
    backend.open()
    period = 1.0 / law.cfg.rate_hz
    records = np.zeros(ticks, RECORD_DTYPE)
    record = np.zeros((), RECORD_DTYPE)
    for i in range(ticks):
        if parameter_at is not None and i == parameter_at[0]:
            law.set_parameter(parameter_at[1], parameter_at[2])
        if not prepared:
            law._drop_prepared_horizon()
        tau_e = law.control(backend.actuator.read(), record)
        backend.actuator.command_torque(tau_e)
        law.complete_tick(backend.emg.read())
        backend.show_reference(float(record["theta_ref"]), float(record["theta_dot_ref"]))
        records[i] = record
        for _ in range(3 if i in skip_at else 1):
            backend.advance(period)
    backend.close()
    return records


def test_the_horizon_prepared_after_the_command_is_the_one_the_tick_would_compute():
    """The reference and the FLA run after the command, for a reading one period later
    (off the critical path). Through halts and a pS change between ticks (ER with
    adaptation: m falls at once with pS) and through skipped deadlines (EA), the records
    equal those of a law that computes them at each reading (to rounding: one period
    against the difference of two reading times, which the closed loop carries on at the
    1e-9 level)."""
    scenarios = [
        ("ER", truth_config(adaptation=True, r_th=0.3, p_s=0.2),
         {"parameter_at": (1000, "p_s", 1.0)}),
        ("EA", truth_config(), {"skip_at": (700, 1100)}),
    ]
    for condition, cfg, change in scenarios:
        ahead, direct = (_drive_skipping(ControlLaw.from_config(cfg), condition,
                                         prepared=prepared, **change)
                         for prepared in (True, False))
        if condition == "ER":
            halted = (ahead["flags"] & int(Flag.HALTED)) != 0
            assert halted.any() and not halted.all()  # the halting path is exercised
            assert ahead["mode_weight"][999] - ahead["mode_weight"][1000] > 0.5  # pS
        else:
            assert np.diff(ahead["t"]).max() > 0.005  # the skipped deadlines
        for name in ("theta_ref", "theta_dot_ref", "mu_a", "mu_s", "mode_weight", "tau_e",
                     "theta"):
            np.testing.assert_allclose(ahead[name], direct[name], rtol=0, atol=1e-6,
                                       err_msg=f"{condition} {name}")
        np.testing.assert_array_equal(ahead["flags"], direct["flags"])


def test_a_skipped_deadline_advances_the_reference_by_the_time_that_passed():
    """A reading three periods after the last moves the reference's clock three periods
    (the prepared one-period horizon is recomputed), as the shape at the reading's time
    says once the ramp-in is over."""
    law = ControlLaw.from_config(truth_config())
    records = _drive_skipping(law, "EA", prepared=True, skip_at=(1200,))
    reference = law.cfg.reference
    after = records[1201:]
    shape = np.array([reference.theta(t) for t in after["t"] - records["t"][0]])
    np.testing.assert_allclose(after["theta_ref"], shape, rtol=0, atol=1e-9)


def _drive_counting(law: ControlLaw, condition: str, *, whole_steps: bool, skip_at=(),
                    parameter_at=None, faults=(), ticks: int = TICKS):
    """Two-phase ticks as ``_drive_skipping`` (with ``law`` faults), and how many ticks
    ran the MPC's feedback phase only. ``whole_steps``: the solver's preparation is
    switched off, so that every tick runs the whole step."""
    solver = law._solver
    if whole_steps:
        solver.prepare = lambda: None
    backend = SimBackend(SIM, SUBJECT, condition, seed=4)
    for kind, at_s, dur in faults:
        backend.schedule_fault(kind, at_s, dur)
    backend.open()
    period = 1.0 / law.cfg.rate_hz
    records = np.zeros(ticks, RECORD_DTYPE)
    record = np.zeros((), RECORD_DTYPE)
    feedback_only = 0
    for i in range(ticks):
        if parameter_at is not None and i == parameter_at[0]:
            law.set_parameter(parameter_at[1], parameter_at[2])
        tau_e = law.control(backend.actuator.read(), record)
        feedback_only += solver._unfinished is not None
        backend.actuator.command_torque(tau_e)
        law.complete_tick(backend.emg.read())
        records[i] = record
        for _ in range(3 if i in skip_at else 1):
            backend.advance(period)
    backend.close()
    return records, feedback_only


def _drive_prepared_late(law: ControlLaw, condition: str, ticks: int = TICKS):
    """Two-phase ticks whose next-tick preparation runs apart, just before the next
    reading (as the paced loop runs it), not inside ``complete_tick``."""
    backend = SimBackend(SIM, SUBJECT, condition, seed=4)
    backend.open()
    records = np.zeros(ticks, RECORD_DTYPE)
    record = np.zeros((), RECORD_DTYPE)
    feedback_only = 0
    for i in range(ticks):
        law.prepare_next()  # before the first control: nothing to prepare yet
        tau_e = law.control(backend.actuator.read(), record)
        feedback_only += law._solver._unfinished is not None
        backend.actuator.command_torque(tau_e)
        law.prepare_next()  # a record still open: a no-op
        law.complete_tick(backend.emg.read(), prepare=False)
        records[i] = record
        backend.advance(1.0 / law.cfg.rate_hz)
    backend.close()
    return records, feedback_only


def test_the_next_tick_prepared_just_before_its_reading_is_the_same_tick():
    """The paced loop runs ``prepare_next`` shortly before the deadline instead of in
    ``complete_tick``: the records are the same bit for bit (halts and adaptation in ER)."""
    cfg = truth_config(adaptation=True, r_th=0.3, p_s=0.2)
    late, feedback_only = _drive_prepared_late(ControlLaw.from_config(cfg), "ER")
    now, _ = _drive_counting(ControlLaw.from_config(cfg), "ER", whole_steps=False)
    assert feedback_only > 0.9 * TICKS
    for name in RECORD_DTYPE.names:
        if name != "solve_time":  # wall-clock
            assert late[name].tobytes() == now[name].tobytes(), name
    assert ((late["flags"] & int(Flag.HALTED)) != 0).any()


def test_the_mpc_step_prepared_after_the_command_is_the_whole_step_bit_for_bit():
    """The MPC step's preparation (linearisation, Riccati factors, the warm start's working
    set) runs after the command on the prepared horizon; the tick runs only the feedback
    from the reading. Records equal, bit for bit, those of a law whose every tick runs the
    whole step: through halts and a pS change (ER), skipped deadlines (EA), a joint-sensor
    fault (NaN) and an injected solver failure (the fallback plan, the warm start after
    it)."""
    scenarios = [
        ("ER", truth_config(adaptation=True, r_th=0.3, p_s=0.2),
         {"parameter_at": (1000, "p_s", 1.0)}),
        ("EA", truth_config(faults=("solver-failure@1.2+0.02",)),
         {"skip_at": (700, 1100), "faults": [("encoder-nan", 2.8, 0.01)]}),
    ]
    for condition, cfg, change in scenarios:
        (split, n_split), (whole, n_whole) = (
            _drive_counting(ControlLaw.from_config(cfg), condition, whole_steps=w, **change)
            for w in (False, True))
        assert n_whole == 0
        assert n_split > 0.9 * TICKS, (condition, n_split)  # the prepared path is the rule
        for name in RECORD_DTYPE.names:
            if name != "solve_time":  # wall-clock
                assert split[name].tobytes() == whole[name].tobytes(), (condition, name)
        if condition == "ER":
            assert ((split["flags"] & int(Flag.HALTED)) != 0).any()
        else:
            assert ((split["flags"] & int(Flag.MPC_FALLBACK)) != 0).any()
            assert ((split["flags"] & int(Flag.ENCODER_FAULT)) != 0).any()
