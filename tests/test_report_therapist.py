"""The report a therapist reads: its first section's numbers against the truth of synthetic
logs, a well-formed page whose every image decodes at ≥ 1000 px, faults before routine
events, a `simulate` log named and counted right, and one screenshot in headless Chromium."""

import json
import math
import os
import shutil
import subprocess

import numpy as np
import pytest
from console import assert_no_traceback, run_kneeaan
from PIL import Image
from report_logs import check_page, make_records, page_images, write_log

from kneeaan.report.build import build_report
from kneeaan.report.digest import digest_session, exercise_of


def _digest(path):
    from kneeaan.storage import read_session_log

    log = read_session_log(path)
    return digest_session(log.control, log.events, log.attrs)


def test_digest_numbers_match_the_synthetic_truth(tmp_path):
    rec = make_records()
    rec["theta"] = rec["theta_ref"] + np.where(rec["ref_phase"] < 0.5, 0.1, -0.02)
    d = _digest(write_log(tmp_path / "a.h5", rec, events=[(5.0, "emg-fault", "ch 0 flat")]))
    assert d.repetitions == 3
    assert d.median_error_deg["extension"] == pytest.approx(math.degrees(0.1), abs=1e-6)
    assert d.median_error_deg["flexion"] == pytest.approx(math.degrees(-0.02), abs=1e-6)
    assert d.assisted == {"extension": 1.0, "flexion": 0.0}
    assert d.resisted == {"extension": 0.0, "flexion": 1.0}  # μS dominates 60 % of flexion
    lo, hi = np.degrees(np.percentile(rec["theta"], [2, 98]))
    assert d.rom_deg == pytest.approx((lo, hi))
    assert [k for _, k, _ in d.faults] == ["emg-fault"]
    assert d.routine_events == 4
    text = d.paragraph()
    assert text.startswith("3 repetitions in 12 s, knee ")
    assert "assisted in 100 % of extensions and 0 % of flexions" in text
    assert "resisted in 100 % of flexions" in text
    assert "1 safety event (emg-fault" in text
    assert d.mode_name == "assist-as-needed (AAN)" and d.date == "2026-03-02 09:15 UTC"


def test_robot_torque_against_the_relaxed_model(tmp_path):
    d = _digest(write_log(tmp_path / "a.h5", make_records(robot_share=0.55)))
    assert d.torque_vs_relaxed == pytest.approx(0.45, abs=0.01)
    assert "robot torque 45 % lower than for a relaxed leg" in d.paragraph()
    d = _digest(write_log(tmp_path / "b.h5", make_records(robot_share=1.2)))
    assert d.torque_vs_relaxed == pytest.approx(-0.2, abs=0.01)
    assert "20 % higher" in d.paragraph()


def test_exercise_from_the_log_attribute_else_the_fixed_sine():
    fixed = exercise_of({"config": {"reference": {"offset_rad": 0.7, "amplitude_rad": 0.5,
                                                  "frequency_hz": 0.25}}})
    assert fixed.shape == "sine" and fixed.period_s == 4.0 and fixed.source == "reference"
    assert fixed.rom_deg == pytest.approx((math.degrees(0.2), math.degrees(1.2)))
    assert exercise_of({}).label == fixed.label  # no reference at all: the paper's sine
    given = exercise_of({"exercise": json.dumps({"shape": "min-jerk", "rom_deg": [15, 80],
                                                 "period_s": 6, "hold_s": 0.5})})
    assert given.label == "min-jerk 15°–80°, period 6 s, hold 0.5 s" and given.source == "log"
    csv = exercise_of({"exercise": {"shape": "/data/knee/slow.csv", "theta_min_rad": 0.3,
                                    "theta_max_rad": 1.0, "period_s": 8.0}})
    assert csv.shape == "slow.csv" and csv.rom_deg == pytest.approx((17.19, 57.30), abs=0.01)


def test_report_page_is_well_formed_and_every_image_decodes(tmp_path):
    rec = make_records()
    logs = [write_log(tmp_path / "a.h5", rec, events=[(5.0, "emg-fault", "channel 0 flat")]),
            write_log(tmp_path / "b.h5", make_records(assist=0.0))]
    res = build_report(logs, tmp_path / "out")
    text = res.html_path.read_text()
    parser = check_page(text)
    assert {"summary-for-the-therapist", "contents", "safety-events", "r-h-over-time",
            "fuzzy-logic-over-the-session"} <= parser.ids
    # the therapist's section comes first, the table of contents right after it
    assert text.index("Summary for the therapist") < text.index('id="contents"') \
        < text.index('id="safety-events"')
    assert "Session report · P07 · 2026-03-02" in text
    for word in ("R_h (1)", "μA (1)", "μS (1)", "RMS cost (1)", "wθ in 1/rad²"):
        assert word in text
    # the fault is in the faults table; routine events are collapsed below it
    events = text[text.index('id="safety-events"'):]
    assert events.index("emg-fault") < events.index("<details>") < events.index("trial-start")
    images = page_images(text)
    assert {"tracking", "error-boxes", "ratio", "bars", "fla-1", "fla-2", "hte-1"} <= set(images)
    for name, img in images.items():
        assert img.width >= 1000, (name, img.size)
    for path in res.png_paths:
        assert Image.open(path).width >= 1000
    doc = json.loads(res.json_path.read_text())
    assert doc["logs"][0]["digest"]["repetitions"] == 3
    assert doc["logs"][0]["digest"]["faults"][0]["kind"] == "emg-fault"


def test_cost_band_never_below_zero():
    from matplotlib.collections import PolyCollection

    from kneeaan.report import figures as figs
    from kneeaan.report.metrics import session_metrics

    rec = make_records()
    rng = np.random.default_rng(1)
    rec["cost"] = np.abs(rng.normal(0.0, 2.0, rec.size))  # SD > mean: the band would dip
    control = {k: rec[k] for k in rec.dtype.names}
    entry = figs.ReportEntry("x", control, session_metrics(control), 4.0)
    fig = figs.tracking_figure([entry])
    cost_ax = fig.axes[3]
    bands = [c for c in cost_ax.collections if isinstance(c, PolyCollection)]
    assert bands and min(p.vertices[:, 1].min() for b in bands for p in b.get_paths()) >= 0
    for ax in fig.axes:
        assert ax.get_legend() is not None and ax.get_ylabel()


def test_simulate_log_counts_its_cycles_and_names_pd(tmp_path):
    home = tmp_path / "home"
    log = tmp_path / "sim.h5"
    done = run_kneeaan(home, "simulate", "--condition", "EA", "--duration", "12", "--out", log)
    assert done.code == 0, done.stderr
    done = run_kneeaan(home, "report", log, "--out", tmp_path / "rep", "--json")
    assert done.code == 0, done.stderr
    assert_no_traceback(done)
    doc = json.loads(done.stdout)
    entry = doc["numbers"]["logs"][0]
    assert entry["digest"]["repetitions"] == 3
    assert entry["digest"]["mode_name"] == "PD position control, kneeaan simulate"
    assert entry["metrics"]["mode_occupancy"] == {"passive": None, "active_assist": None,
                                                  "safety": None}
    text = (tmp_path / "rep" / "report.html").read_text()
    assert "passive (robot" not in text and "PD position control" in text
    assert "no intent detection (pd control has no fuzzy logic)" in text
    check_page(text)
    assert "fla-1" not in page_images(text)  # no FLA in a PD run


CHROMIUM = "/usr/bin/chromium"


@pytest.mark.skipif(not os.path.exists(CHROMIUM),
                    reason="headless Chromium is not installed (Debian: apt-get install -y "
                    "chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    logs = [write_log(tmp_path / "a.h5", make_records(), events=[(5.0, "emg-fault", "flat")])]
    res = build_report(logs, tmp_path / "out")
    shot = tmp_path / "shot.png"
    profile = tmp_path / "chromium-profile"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={profile}", "--hide-scrollbars",
           "--window-size=1280,2400", f"--screenshot={shot}", res.html_path.as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=120, check=False)
    assert shot.is_file(), "chromium wrote no screenshot"
    img = Image.open(shot).convert("RGB")
    assert img.size == (1280, 2400)
    pixels = np.asarray(img, dtype=float)
    # not blank: text and the summary box's blue tint are drawn in the first screen
    top = pixels[:900]
    assert (top < 100).all(axis=2).mean() > 0.002  # dark text
    blue = (np.abs(top - np.array([0xee, 0xf5, 0xff])).sum(axis=2) < 6).mean()
    assert blue > 0.01  # the paragraph's box
    if os.environ.get("KNEEAAN_KEEP_SCREENSHOT"):
        shutil.copy(shot, os.environ["KNEEAAN_KEEP_SCREENSHOT"])
