"""A study keeps its session logs and finished tasks, resumes, and cleans up on Ctrl-C.

The console-script test interrupts ``kneeaan study`` (its whole process group, as Ctrl-C
in a terminal does, or SIGTERM to the main process as ``timeout`` does) once a task has
finished, checks that no shared-memory block or
semaphore of it is left in /dev/shm, and finishes the study with ``--resume``.
"""

import glob
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import h5py
import pytest
import tomli_w
from console import Completed, assert_no_traceback, kneeaan_command, run_kneeaan
from test_study import TINY

from kneeaan.hardware.sim import load_virtual_subject
from kneeaan.workflows.protocol import parse_protocol
from kneeaan.workflows.study import StudySpec, cohort_metrics, run_study

SHM = Path("/dev/shm")


def _spec(presets=("paper", "safe")):
    subject = load_virtual_subject("paper-S2").model_dump(mode="json")
    return StudySpec(protocol=parse_protocol(TINY, "tiny"), subjects=(subject,),
                     presets=presets, seed=5)


def _numbers(study):
    cohort = cohort_metrics(study)
    for entry in cohort["calibration"]["subjects"].values():
        entry.pop("hte_coefficients", None)
    return json.dumps(cohort, sort_keys=True)


def test_logs_are_kept_and_a_resumed_study_runs_only_what_is_missing(tmp_path):
    out = tmp_path / "study"
    first = run_study(_spec(), workers=2, out_dir=out)
    assert first["resumed"] == 0 and first["tasks"] == 3 + 2 * 2
    logs = first["logs"]
    # every session and calibration log, under logs/<subject>/<preset or calibration>/
    assert {(e["preset"], e["step"].split("-", 1)[0]) for e in logs if e["preset"]} == {
        ("paper", "05"), ("paper", "06"), ("safe", "05"), ("safe", "06")}
    for entry in logs:
        path = out / entry["path"]
        folder = entry["preset"] or "calibration"
        assert path.parent == out / "logs" / "paper-S2" / folder, path
        with h5py.File(path, "r") as log:
            assert log.attrs["format"] == "kneeaan.session"
    session = next(r for step in first["subjects"][0]["steps"].values()
                   if step["kind"] == "session" for r in step["runs"])
    assert session["logs"] and all((out / p).is_file() for p in session["logs"])

    # a study stopped before its last session: that task's output is missing
    missing = out / "tasks" / "s000-step06-safe.json"
    missing.unlink()
    calls = []
    second = run_study(_spec(), workers=1, out_dir=out,
                       progress=lambda done, total, label: calls.append((done, total)))
    assert calls[0] == (6, 7), "the task count (and what is done) shows from the start"
    assert calls[-1] == (7, 7) and len(calls) == 2, "only the missing task ran"
    assert second["resumed"] == 6
    assert _numbers(second) == _numbers(first)
    assert missing.is_file()


def _leftovers(before: set[str]) -> list[str]:
    """Entries of /dev/shm that appeared since ``before`` and no live process maps."""
    mapped = ""
    for maps in glob.glob("/proc/[0-9]*/maps"):
        try:
            mapped += Path(maps).read_text()
        except OSError:
            continue
    return sorted(n for n in set(os.listdir(SHM)) - before if n not in mapped)


def _start(home, *args) -> subprocess.Popen:
    """``kneeaan`` in its own process group with SIGINT at its default, as in a terminal
    (a test run from a background job inherits SIGINT ignored)."""
    def default_sigint():
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    return subprocess.Popen(kneeaan_command(home, *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=default_sigint)


@pytest.mark.skipif(not SHM.is_dir(), reason="needs /dev/shm (Linux)")
@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_an_interrupted_study_keeps_its_tasks_leaks_nothing_and_resumes(tmp_path, how):
    """Ctrl-C: SIGINT to the whole process group; ``timeout``: SIGTERM to the main
    process only."""
    protocol = tmp_path / "tiny.toml"
    protocol.write_text(tomli_w.dumps(TINY))
    out = tmp_path / "study"
    before = set(os.listdir(SHM))
    proc = _start(tmp_path / "home", "study", str(protocol), "--subjects", "paper-S2",
                         "--preset", "paper", "--out", str(out))
    deadline = time.monotonic() + 600
    while not list(out.glob("tasks/*.json")) and time.monotonic() < deadline:
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    time.sleep(1.0)  # the next task is running: its session holds shared memory
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        os.kill(proc.pid, signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    result = Completed(proc.returncode, stdout, stderr)
    assert result.code == 130, (result.code, stderr)
    assert_no_traceback(result)
    assert "--resume" in stderr and str(out.name) in stderr
    time.sleep(1.0)  # the resource tracker exits after the last process
    assert _leftovers(before) == []
    kept = sorted(p.name for p in out.glob("tasks/*.json"))
    assert kept and len(kept) < 5

    resumed = run_kneeaan(tmp_path / "home", "study", "--resume", str(out), "--json",
                          timeout=900)
    assert resumed.code == 0, resumed.stderr
    report = json.loads((out / "study.json").read_text())
    sessions = [e for e in report["logs"] if e["preset"] == "paper"]
    assert len(sessions) == 2 and all((out / e["path"]).is_file() for e in report["logs"])


def test_resume_refuses_other_settings_and_folders_without_a_study(tmp_path):
    empty = tmp_path / "nothing"
    empty.mkdir()
    result = run_kneeaan(tmp_path, "study", "--resume", str(empty))
    assert result.code == 2 and "study-spec.json" in result.stderr, result.stderr
    assert_no_traceback(result)
    result = run_kneeaan(tmp_path, "study", "--resume", str(empty), "--seed", "3")
    assert result.code == 2 and "--seed" in result.stderr, result.stderr
