"""Calibration provenance (issue 12 §5): whose logs a calibration may use, and a `run`
whose calibration step is interrupted, incomplete or declined saves nothing."""

from __future__ import annotations

import os
import signal
import time
import tomllib
from pathlib import Path

import pytest
import tomli_w
from console import assert_no_traceback, assert_one_line_error, run_kneeaan, start_kneeaan

EXO_PROTOCOL = """\
name = "exo-only"

[[steps]]
kind = "exo-identification"
frequencies_hz = [0.25, 0.5, 1.0]
cycles = 2
instruction = "Detach the subject from the exoskeleton."
"""


def _profile_path(home: Path, subject: str) -> Path:
    return home / "subjects" / subject / "profile.toml"


def _toml(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def test_limb_from_another_subjects_log_is_refused(home_copy):
    home = home_copy.home
    path = _profile_path(home, "S2")
    before = path.read_bytes()
    logs = [str(p) for p in home_copy.limb_logs]
    for step in ("limb", "hte"):
        step_logs = logs if step == "limb" else [str(p) for p in home_copy.hte_logs]
        result = run_kneeaan(home, "calibrate", step, "--subject", "S2", "--from-log",
                             *step_logs)
        assert_one_line_error(result, code=2, mentions="--allow-other-subject")
        assert "'S1'" in result.stderr
    assert path.read_bytes() == before  # nothing written, no backup either
    assert not list(path.parent.glob("profile.toml.*.bak"))


def test_allow_other_subject_is_recorded_in_the_calibration_history(home_copy):
    home = home_copy.home
    logs = [str(p) for p in home_copy.limb_logs]
    for _ in range(2):
        result = run_kneeaan(home, "calibrate", "limb", "--subject", "S2", "--from-log",
                             *logs, "--allow-other-subject", "--json")
        assert result.code == 0, result.stderr
        assert_no_traceback(result)
    profile = _toml(_profile_path(home, "S2"))
    assert "'S1'" in profile["limb"]["provenance"]["extra"]["other_subject"]
    replaced = [h for h in profile["history"] if h["kind"] == "limb"][-1]
    assert "'S1'" in replaced["value"]["provenance"]["extra"]["other_subject"]


def test_logs_of_another_device_are_refused(home_copy):
    home = home_copy.home
    device_path = home / "device" / "profile.toml"
    device = _toml(device_path)
    device["device_id"] = "exo-B"
    device_path.write_text(tomli_w.dumps(device))
    before = device_path.read_bytes()
    exo_logs = [str(p) for p in home_copy.exo_logs]
    result = run_kneeaan(home, "calibrate", "exo", "--from-log", *exo_logs)
    assert_one_line_error(result, code=2, mentions="--allow-other-device")
    assert "'default'" in result.stderr and "'exo-B'" in result.stderr
    limb = run_kneeaan(home, "calibrate", "limb", "--subject", "S1", "--from-log",
                       *[str(p) for p in home_copy.limb_logs])
    assert_one_line_error(limb, code=2, mentions="--allow-other-device")
    assert device_path.read_bytes() == before
    allowed = run_kneeaan(home, "calibrate", "exo", "--from-log", *exo_logs,
                          "--allow-other-device", "--json")
    assert allowed.code == 0, allowed.stderr
    extra = _toml(device_path)["exo"]["provenance"]["extra"]
    assert "'default'" in extra["other_device"]


def test_interrupted_calibration_step_in_run_saves_nothing(tmp_path):
    home = tmp_path / "home"
    protocol = tmp_path / "exo-only.toml"
    protocol.write_text(EXO_PROTOCOL)
    process = start_kneeaan(home, "run", protocol, "--subject", "R1", "--virtual-subject",
                            "paper-S1", "--yes", "--realtime", "--no-report")
    sessions = home / "device" / "sessions"
    deadline = time.monotonic() + 180
    while not list(sessions.glob("*.h5")):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "the exo trials never started"
        time.sleep(0.1)
    time.sleep(3.0)  # inside the first trial
    os.killpg(process.pid, signal.SIGINT)  # Ctrl-C at the terminal
    out, err = process.communicate(timeout=120)
    assert process.returncode == 130, (out, err)
    assert "Traceback" not in err and "--resume" in err
    device = home / "device" / "profile.toml"
    assert not device.exists() or "exo" not in _toml(device)  # no exo calibration saved
    show = run_kneeaan(home, "subject", "show", "R1", "--json")
    assert show.code == 0 and "identified" not in show.stdout
    manifest = next((home / "subjects" / "R1" / "runs").glob("*.json"))
    import json

    step = json.loads(manifest.read_text())["steps"][0]
    assert step["status"] == "interrupted"


# ---- the workflow in the library: incomplete trials, the accept/repeat prompt -----------


def _protocol(tmp_path):
    from kneeaan.workflows.protocol import load_protocol

    path = tmp_path / "exo-only.toml"
    path.write_text(EXO_PROTOCOL)
    return load_protocol(path)


def _options():
    from kneeaan.workflows.runner import RunOptions

    return RunOptions(paced=False, virtual_subject="paper-S1", handle_signals=False)


def test_incomplete_calibration_step_stops_the_run_and_saves_nothing(tmp_path):
    from kneeaan.control.plan import SessionPlan
    from kneeaan.workflows.inprocess import run_session_in_process
    from kneeaan.workflows.runner import (
        RunStopped,
        ScriptedOperator,
        latest_manifest,
        read_manifest,
    )

    def cut_short(plan, **kwargs):  # every session stops after its first trial
        return run_session_in_process(SessionPlan(segments=plan.segments[:1]), **kwargs)

    home = tmp_path / "home"
    operator = ScriptedOperator(answer=True)
    from kneeaan.workflows.runner import run_protocol

    with pytest.raises(RunStopped, match="--resume") as stopped:
        run_protocol(home, _protocol(tmp_path), "R1", options=_options(), operator=operator,
                     yes=True, session_runner=cut_short)
    assert stopped.value.exit_code == 130
    assert "nothing was saved" in str(stopped.value)
    assert not (home / "device" / "profile.toml").exists()
    manifest = read_manifest(latest_manifest(home, "R1", "exo-only"))
    assert manifest.steps[0].status == "interrupted"


def test_a_declined_calibration_result_repeats_the_step(tmp_path):
    from kneeaan.storage import ProfileStore
    from kneeaan.workflows.inprocess import run_session_in_process
    from kneeaan.workflows.runner import ScriptedOperator, run_protocol

    answers = iter([False, True])  # decline the first result, accept the second

    def answer(question: str) -> bool:
        return next(answers) if question.startswith("Accept the exo calibration") else True

    home = tmp_path / "home"
    operator = ScriptedOperator(answer=answer)
    result = run_protocol(home, _protocol(tmp_path), "R1", options=_options(),
                          operator=operator, yes=True, session_runner=run_session_in_process)
    assert result.manifest.complete
    shown = [m for m in operator.messages if m.startswith("calibrate exo:\n")]
    assert len(shown) == 2 and "inertia" in shown[0]  # each result shown before it is saved
    logs = sorted((home / "device" / "sessions").glob("*.h5"))
    assert len(logs) == 2  # the declined step ran its trials again
    device = ProfileStore(home).load_device()
    assert device.history == ()  # saved once: the declined result never reached the profile
    assert list(device.exo.provenance.logs) == [str(logs[1])]


def test_a_declined_result_not_repeated_stops_the_run_and_saves_nothing(tmp_path):
    from kneeaan.workflows.inprocess import run_session_in_process
    from kneeaan.workflows.runner import RunStopped, ScriptedOperator, run_protocol

    def answer(question: str) -> bool:  # decline the result, then decline the repeat
        return not question.startswith(("Accept the exo", "Repeat the exo step"))

    home = tmp_path / "home"
    with pytest.raises(RunStopped, match="not accepted.*--resume") as stopped:
        run_protocol(home, _protocol(tmp_path), "R1", options=_options(),
                     operator=ScriptedOperator(answer=answer), yes=True,
                     session_runner=run_session_in_process)
    assert stopped.value.exit_code == 130
    assert not (home / "device" / "profile.toml").exists()
