"""The pause between HTE conditions, through the installed console script.

One unattended ``kneeaan run`` of a protocol whose HTE step pauses 3 s before each
condition (stderr not a terminal: progress lines). Checked: the lines announce every
condition in order with the pause and its countdown; the log holds the pauses (the leg held
at the reference's start angle, the person relaxed) and every condition still starts its
reference at phase 0; the fit recovers the virtual subject's HTE; ``--from-log`` on the log
and on a copy without the pauses (as a log from before them) gives the same numbers.
"""

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from console import assert_no_traceback, run_kneeaan, run_protocol_text
from control_truth import assert_hte_calibration_recovers_truth

from kneeaan.control.plan import parse_segment_message
from kneeaan.report.digest import CONDITION_INSTRUCTIONS
from kneeaan.storage import ProfileStore, read_session_log

pytestmark = pytest.mark.slow

CONDITIONS = ("R", "EA", "ER", "FA", "FR")
PAUSE_S = 3.0
PROTOCOL = f"""
name = "hte-paused"

[[steps]]
kind = "hte-calibration"
repetitions = 3
pause_s = {PAUSE_S:g}
instruction = "Follow each instruction on the screen."
"""
NEXT = {
    "EA": "Next: Extension assist — push up with the robot, in 3 s",
    "ER": "Next: Extension resist — push down against the robot as it lifts, in 3 s",
    "FA": "Next: Flexion assist — pull down with the robot, in 3 s",
    "FR": "Next: Flexion resist — push up against the robot as it lowers, in 3 s",
}


@pytest.fixture(scope="module")
def paused(tmp_path_factory):
    root = tmp_path_factory.mktemp("paused")
    home = root / "home"
    done = run_protocol_text(home, root, PROTOCOL, "--yes", "--no-report", timeout=900)
    assert done.code == 0, done.stderr
    assert_no_traceback(done)
    manifest = json.loads(Path(done.stdout.strip().splitlines()[-1]).read_text())
    (log,) = manifest["steps"][0]["logs"]
    return home, done.stderr, Path(log), manifest["steps"][0]["result"]


def test_progress_lines_announce_each_condition_in_order_with_the_pause(paused):
    _, err, _, _ = paused
    lines = [line.strip() for line in err.splitlines()]
    expected = [f"trial 1: {CONDITION_INSTRUCTIONS['R']}"]
    for number, cond in enumerate(CONDITIONS[1:], start=2):
        expected += [NEXT[cond], f"trial {number}: {CONDITION_INSTRUCTIONS[cond]}"]
    found = [line for line in lines if line in expected]
    assert found == expected, err
    assert "Before each condition the leg rests for 3 s" in " ".join(err.split())


def test_the_log_holds_the_pauses_and_each_condition_starts_at_phase_0(paused):
    _, _, path, _ = paused
    log = read_session_log(path)
    starts = [(t, parse_segment_message(m)) for t, kind, m in log.events
              if kind == "trial-start"]
    assert [f["label"] for _, f in starts] == [
        "hte-R", "pause-hte-EA", "hte-EA", "pause-hte-ER", "hte-ER", "pause-hte-FA",
        "hte-FA", "pause-hte-FR", "hte-FR"]
    t = np.asarray(log.control["t"])
    theta_ref = np.asarray(log.control["theta_ref"])
    theta_dot_ref = np.asarray(log.control["theta_dot_ref"])
    phase = np.asarray(log.control["ref_phase"])
    activation = np.asarray(log.sim["activation"])  # simulator truth, (n, 2)
    start_angle = 0.2  # the paper's sine starts at its minimum, 0.7 − 0.5 rad
    ends = [t for t, kind, _ in log.events if kind == "trial-end"]
    relaxed = activation[(t >= starts[0][0]) & (t < ends[0])].max()  # the R condition's
    for (t0, fields), t1 in zip(starts, ends, strict=True):
        rows = np.flatnonzero((t >= t0) & (t < t1))
        if "next" in fields:
            assert fields["condition"] == "R" and fields["duration_s"] == PAUSE_S
            assert (t1 - t0) == pytest.approx(PAUSE_S, abs=0.01)
            # held still at the next condition's start angle
            assert np.allclose(theta_ref[rows], start_angle, atol=1e-3)
            assert np.allclose(theta_dot_ref[rows], 0.0, atol=1e-3)
            # the person relaxed by the end of the pause, as in the R condition
            assert activation[rows[-1]].max() <= relaxed + 0.01
        else:
            # the reference clock restarts at 0 at the condition's start, as without pauses
            assert phase[rows[0]] < 0.01 and theta_ref[rows[0]] == pytest.approx(
                start_angle, abs=1e-3)


def test_the_fit_recovers_the_virtual_subjects_hte(paused):
    home, _, _, result = paused
    assert_hte_calibration_recovers_truth(result["values"], result["fit"])
    assert ProfileStore(home).load_subject("S1").hte.a1 == result["values"]["a1"]


def _without_pauses(src: Path, dst: Path) -> Path:
    """A copy of a log with its pause segments cut out (rows and events), as the same
    trials would have been logged before pauses existed."""
    shutil.copyfile(src, dst)
    log = read_session_log(src)
    pauses = [(t, parse_segment_message(m)) for t, kind, m in log.events
              if kind == "trial-start" and "next=" in m]
    with h5py.File(dst, "r+") as f:
        t = f["control/t"][()]
        keep = np.ones(t.size, bool)
        for t0, fields in pauses:
            keep &= ~((t >= t0) & (t < t0 + fields["duration_s"] - 1e-9))
        for group in ("control", "sim"):
            for ds in f[group].values():
                data = ds[()][keep]
                ds.resize(len(data), axis=0)
                ds[...] = data
        events = f["events"][()]
        events = events[[b"next=" not in m for m in events["message"]]]
        f["events"].resize(len(events), axis=0)
        f["events"][...] = events
        f.attrs["rows_flushed"] = np.int64(keep.sum())
        f.attrs["events_flushed"] = np.int64(len(events))
    return dst


def _numbers(out: dict) -> tuple:
    conditions = {c: {k: v for k, v in d.items() if k != "log"}
                  for c, d in out["fit"]["conditions"].items()}
    return out["values"], {**out["fit"], "conditions": conditions}


def test_from_log_with_and_without_pauses_gives_the_same_fit(paused, tmp_path):
    home, _, path, result = paused
    args = ("calibrate", "hte", "--subject", "S1", "--repetitions", "3", "--json")
    with_pauses = run_kneeaan(home, *args, "--from-log", path)
    assert with_pauses.code == 0, with_pauses.stderr
    again = json.loads(with_pauses.stdout)
    assert (again["values"], again["fit"]) == (result["values"], result["fit"])
    old = _without_pauses(path, tmp_path / "no-pauses.h5")
    assert not any("next=" in m for _, _, m in read_session_log(old).events)
    without = run_kneeaan(home, *args, "--from-log", old)
    assert without.code == 0, without.stderr
    assert _numbers(json.loads(without.stdout)) == _numbers(again)


def test_a_bad_pause_is_a_one_line_error(tmp_path):
    from console import assert_one_line_error

    home = tmp_path / "home"
    assert run_kneeaan(home, "subject", "new", "S1", "--from-virtual", "paper-S1").code == 0
    done = run_kneeaan(home, "calibrate", "hte", "--subject", "S1", "--pause", "-1")
    assert_one_line_error(done, mentions="--pause")
    protocol = tmp_path / "bad.toml"
    protocol.write_text(PROTOCOL.replace(f"pause_s = {PAUSE_S:g}", "pause_s = 90"))
    done = run_kneeaan(home, "run", protocol, "--subject", "S1", "--yes")
    assert_one_line_error(done, mentions="pause_s")
    assert not list(home.rglob("*.h5"))  # nothing ran
