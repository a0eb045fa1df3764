"""The controller process through its handle: build errors, commands, heartbeats."""

from __future__ import annotations

import time

import numpy as np
import pytest

from kneeaan.control.flags import Flag
from kneeaan.control.law import LawConfig
from kneeaan.control.plan import SessionPlan
from kneeaan.control.realtime import (
    BackendSpec,
    Command,
    ControllerProcess,
    ControllerSpec,
    LoopSettings,
    State,
    parse_sim_fault,
)
from kneeaan.errors import ConfigError, NotCalibratedError
from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject

SUBJECT = load_virtual_subject("paper-S1")


def _spec(duration_s=30.0, mode="passive", paced=True, **loop):
    knee = PAPER_EXO + SUBJECT.limb_params() if mode != "pd" else None
    # Wide timing budgets: this file tests commands and heartbeats, not the machine's load.
    cfg = LawConfig(mode=mode, preset="safe", knee=knee, safety={"solve_budget_s": 1.0})
    loop = {"burst_count": 1000, "burst_window_ticks": 1000, **loop}
    return ControllerSpec(
        law=cfg.model_dump(mode="json"),
        backend=BackendSpec(virtual_subject=SUBJECT.model_dump(mode="json")),
        plan=SessionPlan.single("R", duration_s),
        loop=LoopSettings(paced=paced, realtime_priority=0, cpu=None, **loop))


def _drain_until_done(proc, *, beat=True, timeout_s=20.0, on_records=None):
    records, events = [], []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if beat:
            proc.beat()
        chunk = proc.drain_records()
        if len(chunk):
            records.append(chunk)
            if on_records is not None:
                on_records(np.concatenate(records))
        events.extend(proc.drain_events())
        if proc.state in (State.DONE, State.FAILED) and proc.join(0.01) is not None:
            break
        time.sleep(0.01)
    records.append(proc.drain_records())
    events.extend(proc.drain_events())
    return np.concatenate(records), events


def _run_to_end(proc, on_records):
    """Start the controller, let it run its plan while draining, always clean up."""
    try:
        proc.start()
        proc.wait_ready(timeout_s=120)
        proc.go()
        return _drain_until_done(proc, on_records=on_records)
    finally:
        proc.join(5)
        proc.close()


def test_build_error_reaches_the_supervisor_with_its_type():
    cfg = LawConfig(mode="aan", preset="safe", knee=PAPER_EXO)  # aan needs an HTE model
    spec = ControllerSpec(law=cfg.model_dump(mode="json"), plan=SessionPlan.single("R", 1.0),
                          backend=BackendSpec(virtual_subject=SUBJECT.model_dump(mode="json")))
    proc = ControllerProcess(spec)
    try:
        proc.start()
        with pytest.raises(NotCalibratedError, match="hte|HTE"):
            proc.wait_ready(timeout_s=120)
        assert proc.state == State.FAILED
    finally:
        proc.join(5)
        proc.close()


def test_commands_change_parameters_and_stop_early():
    proc = ControllerProcess(_spec(duration_s=30.0))
    sent = {}

    def on_records(records):
        if "p_a" not in sent and len(records) > 100:
            sent["p_a"] = proc.send(Command.SET_P_A, 0.25)
            sent["bad"] = proc.send(Command.SET_P_S, 7.0)
        if "stop" not in sent and len(records) > 300:
            sent["stop"] = proc.send(Command.STOP)
            sent["stop_tick"] = int(records[-1]["tick"])

    records, events = _run_to_end(proc, on_records)
    kinds = [e[1] for e in events]
    assert sent["p_a"] and sent["stop"]
    assert any(k == "parameter" and "p_a" in m for _, k, m in events)
    assert "command-rejected" in kinds  # p_s = 7 is outside [0, 1]
    assert "stop-requested" in kinds and "stopped" in kinds
    # It stopped long before the planned 30 s, right after the command (plus the ramp).
    assert len(records) < sent["stop_tick"] + 200
    np.testing.assert_array_equal(records["tick"], np.arange(len(records)))
    assert records["flags"][-1] & Flag.SAFE_STOP
    assert records["tau_e"][-1] == 0.0


def test_lost_supervisor_heartbeat_makes_the_controller_stop_safely():
    proc = ControllerProcess(_spec(duration_s=30.0, heartbeat_timeout_s=0.3,
                                   supervisor_stall_s=0.0))
    stopped_beating = {}
    try:
        proc.start()
        proc.wait_ready(timeout_s=120)
        proc.go()
        deadline = time.monotonic() + 10
        records = []
        while time.monotonic() < deadline:  # beat for ~0.5 s of ticks, then fall silent
            chunk = proc.drain_records()
            if len(chunk):
                records.append(chunk)
            n = sum(len(c) for c in records)
            if n < 250:
                proc.beat()
                stopped_beating["last_beat_at_tick"] = n  # the controller is at ≥ this tick
            if proc.state == State.DONE:
                break
            time.sleep(0.01)
        assert proc.join(10) == 0
        records.append(proc.drain_records())
        events = proc.drain_events()
        records = np.concatenate(records)
    finally:
        proc.close()
    assert any(k == "estop" and "heartbeat" in m for _, k, m in events)
    lost = records["flags"] & Flag.HEARTBEAT_LOST != 0
    first = int(np.argmax(lost))
    # Not declared lost while the beats were still coming: the first lost tick comes after
    # the ticks already drained when the last beat was sent. (How long after is wall-clock
    # time, which the tick count measures only on an idle machine: a paced tick on a
    # loaded one runs late, so no tick-count bound here.)
    assert first > stopped_beating["last_beat_at_tick"]
    assert lost[first:].all()
    assert records["tau_e"][-1] == 0.0 and records["flags"][-1] & Flag.SAFE_STOP


@pytest.mark.parametrize("text, match", [
    ("encoder-nan", "KIND@SECONDS"),
    ("warp-drive@1", "kind"),
    ("emg-dropout@soon", "must be numbers of seconds"),
    ("overrun@-1", ">= 0"),
])
def test_malformed_sim_fault_is_a_config_error(text, match):
    with pytest.raises(ConfigError, match=match):
        parse_sim_fault(text)


def test_sim_fault_parses():
    fault = parse_sim_fault("joint-limit@2.5")
    assert (fault.kind, fault.at_s) == ("joint-limit", 2.5)


def _run_with_stalls(stalls, duration_s=1.5):
    """Run a paced PD session, stalling the controller (SIGSTOP/SIGCONT) as told.

    ``stalls`` is a list of (after_ticks, stop_s, gap_s, count): once ``after_ticks``
    records arrived, stop the process for ``stop_s``, resume for ``gap_s``, ``count`` times.
    """
    import os
    import signal

    spec = _spec(duration_s=duration_s, mode="pd")
    # The real settings: SCHED_FIFO where allowed, so that only the stalls make ticks late.
    loop = spec.loop.model_copy(update={"realtime_priority": 80, "cpu": -1,
                                        "burst_count": 5, "burst_window_ticks": 25})
    proc = ControllerProcess(spec.model_copy(update={"loop": loop}))
    pending = list(stalls)

    def on_records(records):
        while pending and len(records) >= pending[0][0]:
            _, stop_s, gap_s, count = pending.pop(0)
            for _ in range(count):
                os.kill(proc.pid, signal.SIGSTOP)
                time.sleep(stop_s)
                os.kill(proc.pid, signal.SIGCONT)
                time.sleep(gap_s)

    return _run_to_end(proc, on_records)


def test_an_isolated_stall_is_ridden_out_and_a_burst_stops_safely():
    records, events = _run_with_stalls([(200, 0.03, 0.0, 1)])
    late = records["flags"] & Flag.LATE != 0
    stalled = int(np.argmax(records["lateness"]))
    assert records["lateness"][stalled] > 0.02 and late[stalled]
    # the deadlines the stall skipped are not re-run as a string of late catch-up ticks
    # (other isolated late ticks may come from the machine itself)
    assert late[stalled + 1:stalled + 16].sum() <= 2
    assert not any("overrun burst" in m for _, _, m in events)
    assert any(k == "session-end" and m == "end of plan" for _, k, m in events)

    records, events = _run_with_stalls([(200, 0.004, 0.002, 8)])
    assert any(k == "fault" and "overrun burst" in m for _, k, m in events)
    assert any(k == "estop" and "overrun burst" in m for _, k, m in events)
    assert records["flags"][-1] & Flag.SAFE_STOP and records["tau_e"][-1] == 0.0
    assert len(records) < 1.5 * 500  # stopped before the end of the plan
