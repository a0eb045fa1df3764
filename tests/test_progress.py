"""`kneeaan progress SUBJECT`: every exercise session against its date, grouped by the
exercise prescribed, with the numbers of each session; calibration logs left out."""

import json

import numpy as np
import pytest
from console import assert_no_traceback, assert_one_line_error, run_kneeaan
from report_logs import check_page, make_records, page_images, write_log

from kneeaan.report.digest import digest_session
from kneeaan.report.metrics import human_torque_ratio
from kneeaan.report.progress import SessionPoint, group_sessions
from kneeaan.storage import ProfileStore, SubjectProfile, read_session_log

SLOW = {"shape": "min-jerk", "rom_deg": [15, 80], "period_s": 6.0, "hold_s": 0.5}


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """Subject P07: four sine sessions over three weeks (R_h rising), two min-jerk ones,
    one with a fault, one calibration log and one broken file."""
    home = tmp_path_factory.mktemp("progress") / "home"
    store = ProfileStore(home)
    store.save_subject(SubjectProfile(subject_id="P07"))
    sessions = store.sessions_dir("P07")
    sessions.mkdir(parents=True)
    plan = [("2026-03-02", 2.0, None, ()), ("2026-03-09", 4.0, None, ()),
            ("2026-03-16", 6.0, None, [(5.0, "torque-clamp", "|τe| clamped")]),
            ("2026-03-23", 8.0, None, ()),
            ("2026-03-10", 3.0, SLOW, ()), ("2026-03-20", 5.0, SLOW, ())]
    for k, (day, human, exercise, events) in enumerate(plan):
        write_log(sessions / f"{day.replace('-', '')}T090000Z-{k}-aan-EA.h5",
                  make_records(human_nm=human), events=events, exercise=exercise,
                  started_at=f"{day}T09:00:00+00:00")
    write_log(sessions / "20260301T080000Z-calibrate-hte.h5", make_records(),
              started_at="2026-03-01T08:00:00+00:00", extra_attrs={"calibration": "hte"})
    (sessions / "20260302T100000Z-broken.h5").write_bytes(b"not hdf5")
    return home


def test_sessions_are_grouped_by_exercise_and_ordered_by_date(home):
    paths = ProfileStore(home).list_sessions("P07")
    points = []
    for path in paths:
        if "calibrate" in path.name or "broken" in path.name:
            continue
        log = read_session_log(path)
        points.append(SessionPoint(str(path), True,
                                   digest_session(log.control, log.events, log.attrs)))
    groups = group_sessions(points)
    assert [g.exercise for g in groups] == ["sine 11.5°–68.8°, period 4 s",
                                            "min-jerk 15°–80°, period 6 s, hold 0.5 s"]
    sine = groups[0]
    assert [p.digest.date[:10] for p in sine.points] == ["2026-03-02", "2026-03-09",
                                                         "2026-03-16", "2026-03-23"]
    # R_h in extension against the truth of each synthetic session
    rec = make_records()
    ext = rec["ref_phase"] < 0.5
    expected = [human_torque_ratio(np.full(ext.sum(), h), rec["tau_e"][ext])
                for h in (2.0, 4.0, 6.0, 8.0)]
    assert sine.series("r_h", "extension") == pytest.approx(expected, rel=1e-6)
    assert "R_h in extension" in sine.summary() and "1 safety event" in sine.summary()


def test_progress_cli_writes_page_figures_and_json(home, tmp_path):
    out = tmp_path / "out"
    done = run_kneeaan(home, "progress", "P07", "--out", out, "--json")
    assert done.code == 0, done.stderr
    assert_no_traceback(done)
    doc = json.loads(done.stdout)
    assert [g["exercise"] for g in doc["groups"]] == ["sine 11.5°–68.8°, period 4 s",
                                                      "min-jerk 15°–80°, period 6 s, hold 0.5 s"]
    sine = doc["groups"][0]["sessions"]
    assert [len(s["faults"]) for s in sine] == [0, 0, 1, 0]
    assert all(s["repetitions"] == 3 and s["exercise"]["source"] == "reference" for s in sine)
    slow = doc["groups"][1]["sessions"]
    assert slow[0]["exercise"]["shape"] == "min-jerk" and slow[0]["exercise"]["source"] == "log"
    reasons = {s["path"].rsplit("/", 1)[-1]: s["reason"] for s in doc["skipped"]}
    assert "calibration log" in reasons["20260301T080000Z-calibrate-hte.h5"]
    assert "20260302T100000Z-broken.h5" in reasons
    assert json.loads((out / "progress.json").read_text())["groups"] == doc["groups"]
    text = (out / "progress.html").read_text()
    parser = check_page(text)
    assert {"summary-for-the-therapist", "contents", "logs-left-out"} <= parser.ids
    assert "Progress · P07 · 2026-03-02 to 2026-03-23" in text
    assert "Sessions of different exercises are shown separately" in text
    images = page_images(text)
    assert set(images) == {"progress-1", "progress-2"}
    assert all(img.width >= 1000 for img in images.values())
    assert len(doc["figures"]) == 2


def test_progress_default_out_and_plain_output(home):
    done = run_kneeaan(home, "progress", "P07")
    assert done.code == 0, done.stderr
    path = done.stdout.strip().removeprefix("progress: ")
    assert path.startswith(str(home / "subjects" / "P07" / "reports" / "progress-"))
    assert "sine 11.5°–68.8°, period 4 s: 4 sessions from 2026-03-02 to 2026-03-23" in done.stderr


def test_progress_bad_subjects_exit_2(home, tmp_path):
    assert_one_line_error(run_kneeaan(home, "progress", "nobody"), mentions="no profile")
    ProfileStore(home).save_subject(SubjectProfile(subject_id="EMPTY"))
    out = tmp_path / "never"
    assert_one_line_error(run_kneeaan(home, "progress", "EMPTY", "--out", out),
                          mentions="no exercise session")
    assert not out.exists()
