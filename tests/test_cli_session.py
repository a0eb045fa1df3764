"""``kneeaan session`` on the command line: bad input, --json, SIGTERM and SIGKILL."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_run import run_cli

from kneeaan.control.flags import Flag
from kneeaan.storage import read_session_log

RATE = 500.0


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    root = tmp_path_factory.mktemp("home")
    assert run_cli(root, "subject", "new", "S1", "--from-virtual", "paper-S1") == 0
    assert run_cli(root, "subject", "new", "RAW") == 0  # no calibration at all
    return root


@pytest.mark.parametrize("args, needle", [
    (["--subject", "S1", "--mode", "turbo"], "'--mode'"),
    (["--subject", "S1", "--mode", "aan", "--condition", "XX"], "'--condition'"),
    (["--subject", "NOBODY", "--mode", "passive"], "NOBODY"),
    (["--subject", "S1", "--mode", "passive", "--duration", "0"], "--duration"),
    (["--subject", "S1", "--mode", "passive", "--duration", "-3"], "--duration"),
    (["--subject", "S1", "--mode", "passive", "--sim-fault", "encoder-nan"], "--sim-fault"),
    (["--subject", "S1", "--mode", "passive", "--sim-fault", "meteor@2"], "--sim-fault"),
    (["--subject", "S1", "--mode", "passive", "--preset", "fast"], "'--preset'"),
    (["--subject", "RAW", "--mode", "aan", "--virtual-subject", "paper-S1"], "calibration"),
    (["--subject", "S1", "--mode", "passive", "--virtual-subject", "paper-S9"], "paper-S9"),
    (["--subject", "S1", "--mode", "passive", "--emg", "lsl"], "--fast"),
    (["--subject", "S1", "--mode", "passive", "--p-a", "1.5"], "--p-a"),
])
def test_bad_input_exits_2_with_one_line(home, capsys, args, needle):
    before = sorted(home.rglob("*.h5"))
    assert run_cli(home, "session", *args, "--fast", "--json") == 2
    captured = capsys.readouterr()
    # --json: the error is also one JSON object on stdout (DESIGN §7)
    assert json.loads(captured.out) == {"error": captured.err.strip().removeprefix(
        "kneeaan: error: "), "exit_code": 2}
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert needle in lines[0] and "Traceback" not in captured.err
    assert sorted(home.rglob("*.h5")) == before  # nothing written


def test_json_prints_log_path_and_summary(home, capsys):
    code = run_cli(home, "session", "--subject", "S1", "--mode", "aan", "--condition", "EA",
                    "--duration", "4", "--fast", "--json", "--preset", "paper", "--p-a",
                    "0.3", "--adaptation", "--r-th", "0.9")
    out = capsys.readouterr().out
    assert code == 0
    payload = json.loads(out)  # stdout is exactly one JSON object
    log_path = Path(payload["log_path"])
    assert log_path.is_file() and log_path.parent == home / "subjects" / "S1" / "sessions"
    summary = payload["summary"]
    for phase in ("extension", "flexion"):
        err = summary["phases"][phase]["tracking_error_rad"]
        assert err["q1"] <= err["median"] <= err["q3"]
        assert 0.0 <= summary["phases"][phase]["r_h"] <= 1.0
        assert summary["phases"][phase]["rms_mu_a"] >= 0.0
    # Extension assist: μA in the extension phase exceeds μA in flexion.
    assert summary["phases"]["extension"]["rms_mu_a"] > summary["phases"]["flexion"]["rms_mu_a"]
    assert summary["deadline_misses"] == 0  # unpaced: no deadlines
    # halting acted (with R_th 0.9 the reference still reaches flexion within 4 s: at the
    # default 0.5 it may stay halted in extension, so the phase checks above would not run)
    assert summary["event_counts"]["halt"] >= 1
    log = read_session_log(log_path)
    assert payload["rows"] == payload["ticks"] == log.n_ticks
    assert log_path.name.endswith("-aan-EA.h5")
    # The root attributes state the preset, what differs from it, and the ground truth.
    attrs = log.attrs
    assert attrs["preset"] == "paper" and attrs["mode"] == "aan"
    assert bool(attrs["ground_truth"]) and attrs["virtual_subject"] == "paper-S1"
    assert attrs["config"]["p_a"] == 0.3
    assert attrs["preset_differences"]["adaptation"] == {"preset": False, "value": True}
    assert attrs["config"]["r_th"] == 0.9


def _spawn_session(home, duration_s, extra=()):
    """A paced session in ``pd`` mode: the signal tests are about the process pair, so
    its tick is kept far from the overrun budget that a loaded 2-core machine could
    otherwise make the supervisor act on (a burst of overruns is a fault of its own)."""
    env = {**os.environ, "KNEEAAN_HOME": str(home)}
    return subprocess.Popen(
        [sys.executable, "-m", "kneeaan", "session", "--subject", "S1", "--mode", "pd",
         "--duration", str(duration_s), "--realtime", "--json", *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_rows(home, before, min_rows, proc, timeout_s=90.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the session ended early: {proc.communicate()[1]}")
        new = sorted(set(home.rglob("*.h5")) - before)
        if new:
            try:
                if read_session_log(new[0]).n_ticks >= min_rows:
                    return new[0]
            except Exception:  # noqa: BLE001 - the writer may not have the layout yet
                pass
        time.sleep(0.1)
    raise AssertionError("the session log did not grow in time")


def test_sigterm_gives_a_closed_valid_log(home):
    before = set(home.rglob("*.h5"))
    proc = _spawn_session(home, 60)
    try:
        path = _wait_for_rows(home, before, 400, proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err  # interrupted by the operator
    payload = json.loads(out)
    log = read_session_log(path)
    assert Path(payload["log_path"]) == path and log.complete
    kinds = [e[1] for e in log.events]
    assert "signal" in kinds and "estop" in kinds and "stopped" in kinds
    assert payload["rows"] == payload["ticks"] == log.n_ticks
    assert log.n_ticks < 60 * RATE / 2
    assert log.control["flags"][-1] & Flag.SAFE_STOP and log.control["tau_e"][-1] == 0.0


def test_sigkill_of_the_supervisor_stops_the_controller_and_keeps_the_log(home):
    before = set(home.rglob("*.h5"))
    proc = _spawn_session(home, 60)
    try:
        path = _wait_for_rows(home, before, 600, proc)
        proc.send_signal(signal.SIGKILL)
        # The controller (a grandchild) still holds stderr: it closes when it exits.
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    report = re.search(r"supervisor heartbeat lost at tick (\d+); (.*)safe stop complete=(\w+)",
                       err)
    assert report, err
    tick_lost = int(report.group(1))
    assert report.group(3) == "True"
    log = read_session_log(path)  # still a valid file, though never closed
    assert not log.complete
    rows = log.n_ticks
    # The supervisor died heartbeat_timeout (0.5 s) before the controller noticed: at most
    # 0.5 s of what ran before the kill is missing from the log.
    ticks_at_kill = tick_lost - 0.5 * RATE
    assert rows >= ticks_at_kill - 0.5 * RATE - 10
    assert rows <= tick_lost
    np.testing.assert_array_equal(log.control["t"], np.arange(rows) * (1 / RATE))


def test_live_view_renders_the_tick_and_the_progress():
    import io

    from rich.console import Console

    from kneeaan.cli.live import LiveView
    from kneeaan.control.record import RECORD_DTYPE
    from kneeaan.workflows.session import LiveSnapshot

    record = np.zeros((), RECORD_DTYPE)
    record["theta"], record["theta_ref"], record["tau_e"] = 0.612, 0.655, 7.25
    record["mu_a"], record["mu_s"], record["mode_weight"] = 0.8, 0.05, 0.6
    buffer = io.StringIO()
    console = Console(file=buffer, width=100, force_terminal=False)
    with LiveView(console, "S1 · aan · EA") as view:
        view.update(LiveSnapshot(record=record[()], elapsed_s=6.0, total_s=24.0, mode="aan",
                                 counters={"ticks": 3000, "late_ticks": 2},
                                 recent_events=((5.5, "emg-fault", "EMG stale"),),
                                 stopping=False))
    text = buffer.getvalue()
    for needle in ("35.1 °", "37.5 °", "-2.46 °", "7.25", "0.80", "aan → assist",
                   "2 of 3000", "emg-fault", "6.0 s / 24.0 s"):  # angles in degrees
        assert needle in text, (needle, text)
