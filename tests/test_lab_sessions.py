"""``kneeaan sessions list|show|archive`` and ``kneeaan subject edit`` through the console
script, on a real session log and a crashed one."""

from __future__ import annotations

import json
import shutil
import tomllib

import pytest
from console import assert_no_traceback, assert_one_line_error, run_kneeaan
from lab_data import crashed_log, make_home


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    home, log = make_home(tmp_path_factory.mktemp("sessions"))
    crashed = crashed_log(log.parent / "20990101T000000_000000Z-aan-R.h5")
    closed = crashed_log(log.parent / "20990102T000000_000000Z-aan-R.h5", crash=False)
    return home, log, crashed, closed


def _json(home, *args):
    done = run_kneeaan(home, *args, "--json")
    assert done.code == 0, done.stderr
    assert_no_traceback(done)
    return json.loads(done.stdout)


def test_list_gives_every_field_and_marks_the_crashed_log(lab):
    home, log, crashed, closed = lab
    rows = {r["path"]: r for r in _json(home, "sessions", "list")["sessions"]}
    assert set(rows) == {str(log), str(crashed), str(closed)}
    good = rows[str(log)]
    assert good["subject_id"] == "S1" and good["mode"] == "aan" and good["condition"] == "EA"
    assert good["preset"] == "safe" and good["complete"]
    # completed exactly when the session ran to the end of its plan (on a loaded machine a
    # --fast session can end early: "supervisor heartbeat lost")
    assert good["completed"] == (good["end_reason"] == "end of plan")
    assert good["status"] == ("completed" if good["completed"] else "ended early")
    assert rows[str(closed)]["status"] == "completed" and rows[str(closed)]["completed"]
    assert good["exercise"] == "sine 11.5°–68.8°, period 4 s"
    assert good["duration_s"] > 0.5 and good["ticks"] > 250
    assert good["safety_events"] == 0 and good["date"].startswith("20")
    bad = rows[str(crashed)]
    assert bad["status"] == "incomplete" and not bad["completed"] and not bad["complete"]
    assert bad["safety_events"] == 1  # the state-limit event
    assert bad["duration_s"] == pytest.approx(1199 / 500.0)
    table = run_kneeaan(home, "sessions", "list", "--subject", "S1")
    assert table.code == 0 and "incomplete" in table.stdout and "completed" in table.stdout
    assert str(closed.name)[:20] in table.stdout.replace("\n", "")


def test_list_of_a_subject_without_sessions_and_a_bad_id(lab):
    home = lab[0]
    assert _json(home, "sessions", "list", "--subject", "S9")["sessions"] == []
    assert_one_line_error(run_kneeaan(home, "sessions", "list", "--subject", "../x"),
                          mentions="subject ID")


def test_show_reads_a_crashed_log(lab):
    home, crashed = lab[0], lab[2]
    shown = _json(home, "sessions", "show", crashed)
    assert shown["session"]["status"] == "incomplete"
    assert [e["kind"] for e in shown["events"]] == ["trial-start", "state-limit"]
    text = run_kneeaan(home, "sessions", "show", crashed)
    assert text.code == 0 and "incomplete" in text.stdout and "state-limit" in text.stdout


def test_show_of_a_missing_log_is_one_line(lab):
    home, log = lab[0], lab[1]
    assert_one_line_error(run_kneeaan(home, "sessions", "show", log.with_name("no.h5")),
                          mentions="no.h5")


def test_archive_moves_and_never_deletes(lab, tmp_path):
    home, log = lab[0], lab[1]
    copy = log.with_name("20000101T000000_000000Z-aan-EA.h5")
    shutil.copy(log, copy)
    data = copy.read_bytes()
    moved = _json(home, "sessions", "archive", copy)["archived"]
    target = home / "archive" / copy.relative_to(home)
    assert moved == [{"from": str(copy), "to": str(target)}]
    assert not copy.exists() and target.read_bytes() == data
    # once more: the source is gone, an error and nothing changes
    assert_one_line_error(run_kneeaan(home, "sessions", "archive", copy), mentions=copy.name)
    # a file at the target is never replaced; and nothing of the batch moves
    shutil.copy(log, copy)
    result = run_kneeaan(home, "sessions", "archive", log, copy)
    assert_one_line_error(result, mentions="already exists")
    assert log.exists() and copy.exists() and target.read_bytes() == data
    copy.unlink()
    outside = tmp_path / "x.h5"
    shutil.copy(log, outside)
    assert_one_line_error(run_kneeaan(home, "sessions", "archive", outside),
                          mentions="data root")
    assert outside.exists()
    not_a_log = home / "subjects" / "S1" / "sessions" / "junk.h5"
    not_a_log.write_text("not hdf5")
    assert_one_line_error(run_kneeaan(home, "sessions", "archive", not_a_log),
                          mentions="junk.h5")
    not_a_log.unlink()


def test_archive_takes_a_crashed_log(lab, tmp_path):
    home = lab[0]
    path = crashed_log(home / "subjects" / "S1" / "sessions" / "20980101T000000_000000Z-R.h5")
    moved = _json(home, "sessions", "archive", path)["archived"]
    assert not path.exists() and (home / "archive").joinpath(
        path.relative_to(home)).is_file() and len(moved) == 1


def test_subject_edit_validates_and_keeps_the_previous_profile(lab):
    home = lab[0]
    profile = home / "subjects" / "S1" / "profile.toml"
    before = profile.read_bytes()
    edited = _json(home, "subject", "edit", "S1", "--weight-kg", "72.5", "--p-a", "0.3",
                   "--sex", "F")
    assert edited["changes"]["weight_kg"]["to"] == 72.5
    assert edited["changes"]["controller.p_a"] == {"from": 0.5, "to": 0.3}
    data = tomllib.loads(profile.read_text())
    assert data["weight_kg"] == 72.5 and data["controller"]["p_a"] == 0.3
    assert data["sex"] == "female" and data["limb"] and data["hte"]  # calibrations kept
    from pathlib import Path

    backup = Path(edited["backup_path"])
    assert backup.read_bytes() == before
    for args, needle in ((["--weight-kg", "-3"], "--weight-kg"), (["--mode", "turbo"],
                                                                   "--mode"),
                         (["--p-s", "2"], "--p-s"), (["--sex", "X"], "--sex"), ([], "field")):
        current = profile.read_bytes()
        assert_one_line_error(run_kneeaan(home, "subject", "edit", "S1", *args),
                              mentions=needle)
        assert profile.read_bytes() == current
    assert_one_line_error(run_kneeaan(home, "subject", "edit", "NOBODY", "--age", "50"),
                          mentions="NOBODY")
