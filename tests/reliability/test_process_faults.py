"""The controller dies or freezes, the supervisor dies, the whole session is killed (issue 12
§7), and two faults coincide (§9): through the installed console script, with signals.

After a controller death the supervisor commands the actuator's safe state (the watchdog of
``kneeaan.hardware.watchdog``: zero torque on HEBI, a report on the simulator, whose actuator
dies with the controller) and logs it; a SIGKILL of the whole process group leaves shared
memory behind that the next session start removes. The HEBI command lifetime (≤ 100 ms) and
the explicit zero are checked on hebi-py's imitation group.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from console import start_kneeaan
from reliability_rig import (
    assert_safety_stop,
    controller_pid,
    max_abs,
    new_home,
    pid_alive,
    read_log,
    run_session,
    session_logs,
    wait_running,
)

from kneeaan.control.flags import Flag
from kneeaan.limits import MAX_COMMAND_LIFETIME_S, SIMULATOR

with contextlib.redirect_stdout(io.StringIO()):  # hebi prints a pynput notice on stdout
    import hebi


@pytest.fixture
def home(tmp_path):
    return new_home(tmp_path)


def _start(home, *args):
    return start_kneeaan(home, "session", "--subject", "S1", "--mode", "passive", *args)


def _signal_controller(home, sig, *args):
    """Start a session, send ``sig`` to its controller once it runs, wait for the end.

    Returns the exit code and the log; asserts no traceback reached the user.
    """
    proc = _start(home, *args)
    try:
        path = wait_running(home)
        os.kill(controller_pid(proc.pid), sig)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "Traceback" not in out + err
    return proc.returncode, err, read_log(path)


def _events(log, kind):
    return [m for _, k, m in log.events if k == kind]


def test_killed_controller_is_followed_by_a_safe_command(home):
    code, err, log = _signal_controller(home, signal.SIGKILL, "--duration", "120", "--fast")
    assert code == 1, err  # a runtime fault
    assert log.complete  # the supervisor closed the log
    assert any("controller process died" in m for m in _events(log, "fault"))
    assert any("no torque persists" in m for m in _events(log, "safe-command"))
    assert max_abs(log, "tau_e") <= SIMULATOR.torque_nm


def test_frozen_controller_is_killed_and_followed_by_a_safe_command(home):
    """SIGSTOP of the controller (paced): its heartbeat goes stale, the supervisor kills it
    and commands the safe state."""
    code, err, log = _signal_controller(home, signal.SIGSTOP, "--duration", "60",
                                        "--realtime")
    assert code == 1, err
    assert any("heartbeat lost" in m for m in _events(log, "fault"))
    assert _events(log, "safe-command")


@pytest.mark.parametrize("pacing", ["--realtime", "--fast"])
def test_controller_stops_by_itself_when_the_supervisor_is_killed(home, pacing):
    proc = _start(home, "--duration", "120", pacing)
    try:
        wait_running(home)
        controller = controller_pid(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
        deadline = time.monotonic() + 30
        while pid_alive(controller) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not pid_alive(controller), "the controller outlived its supervisor"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    assert "supervisor" in proc.stderr.read()  # it said why it stopped


def _blocks_of(pid: int) -> list[Path]:
    return sorted(Path("/dev/shm").glob(f"kneeaan_{pid}_*"))


@pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="no /dev/shm on this system")
def test_next_session_clears_the_shared_memory_of_a_killed_session(home):
    proc = _start(home, "--duration", "120", "--fast")
    try:
        wait_running(home)
        os.killpg(proc.pid, signal.SIGKILL)  # the session as a whole, resource tracker too
        proc.wait(30)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    time.sleep(0.5)
    leaked = _blocks_of(proc.pid)
    assert len(leaked) == 4  # records, events, commands, status
    done, payload = run_session(home, "--mode", "passive", "--duration", "1", "--fast")
    assert done.code == 0 and payload["completed"], done.stderr
    assert _blocks_of(proc.pid) == []
    log = read_log(session_logs(home)[-1])
    removed = " ".join(_events(log, "stale-shm"))
    # logged, by PID: the killed session's four blocks (other dead sessions' may be listed
    # too; past the first dozen they are only counted, so the message is never cut off)
    assert re.match(r"removed \d+ shared-memory blocks of \d+ dead sessions?: PID", removed)
    assert f"PID {proc.pid} (4 blocks)" in removed or "more session" in removed, removed


@pytest.mark.parametrize(("faults", "expected"), [
    # both at once: the encoder NaN stops the session, the solver failure is still logged
    (("encoder-nan@2", "solver-failure@2"), ("encoder-fault", "mpc-failure")),
    # the solver failure exhausts its fallback (a safe stop); the encoder NaN 10 ms into
    # the ramp is logged too
    (("solver-failure@2", "encoder-nan@2.03"), ("mpc-fallback-exhausted", "encoder-fault")),
])
def test_coinciding_faults_are_all_logged(home, faults, expected):
    fault_args = [arg for fault in faults for arg in ("--sim-fault", fault)]
    done, payload = run_session(home, "--mode", "aan", "--duration", "4", "--fast",
                                *fault_args)
    assert_safety_stop(done, payload)
    log = read_log(session_logs(home)[-1])
    kinds = [k for _, k, _ in log.events]
    assert all(kind in kinds for kind in expected), kinds
    flags = np.asarray(log.control["flags"])
    assert np.any(flags & Flag.ENCODER_FAULT) and np.any(flags & Flag.MPC_FAILURE)
    assert max_abs(log, "tau_e") <= SIMULATOR.torque_nm


# --- HEBI: command lifetime and the watchdog's zero, on hebi-py's imitation group ----------


def _imitation_actuator(lifetime_s=0.05):
    from kneeaan.hardware.hebi import HebiActuator, HebiSettings, JointCalibration

    group = hebi.util.create_imitation_group(1)
    settings = HebiSettings(family="kneeaan-test", name="knee", command_lifetime_s=lifetime_s)
    actuator = HebiActuator(settings, JointCalibration(zero_offset_rad=1.0, direction=-1,
                                                       travel_rad=1.0),
                            control_rate_hz=500.0, group=group)
    return actuator, group, settings


def test_hebi_command_lifetime_is_set_and_at_most_100_ms():
    from pydantic import ValidationError

    from kneeaan.hardware.hebi import HebiSettings

    actuator, group, _ = _imitation_actuator(0.05)
    actuator.open()
    try:
        assert group.command_lifetime == 50  # ms, read back from the module
        assert group.command_lifetime <= MAX_COMMAND_LIFETIME_S * 1e3
        assert actuator.torque_limit_nm == 20.0  # the X8-9's ceiling, not the old 25
    finally:
        actuator.close()
    with pytest.raises(ValidationError, match="command_lifetime_s"):
        HebiSettings(family="f", name="n", command_lifetime_s=0.5)
    with pytest.raises(ValidationError, match="ceiling 20"):
        HebiSettings(family="f", name="n", effort_limit_nm=25.0)


def test_hebi_watchdog_zeroes_the_torque_a_dead_controller_left():
    from kneeaan.hardware.watchdog import HebiWatchdog

    actuator, group, settings = _imitation_actuator()
    actuator.open()
    try:
        actuator.command_torque(14.0)  # the dead controller's last command
        assert float(group.get_next_feedback(timeout_ms=100).effort_command[0]) == -14.0
        watchdog = HebiWatchdog(settings, group=group)
        watchdog.arm()
        message = watchdog.zero()
        assert "zero torque" in message
        assert float(group.get_next_feedback(timeout_ms=100).effort_command[0]) == 0.0
        watchdog.close()
    finally:
        actuator.close()
