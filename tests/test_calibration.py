"""Calibration end to end on the simulator: truth recovery, --from-log reproduction,
missing/truncated trials, effort flagging, history, and the CLI contract.

One live ``kneeaan calibrate all`` (exo → limb → HTE of ``paper-S1``, through real sessions)
runs once for the module with shortened trials; the other tests re-analyse its logs.
"""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from control_truth import assert_hte_calibration_recovers_truth

from kneeaan.control.law import law_config_from_profiles
from kneeaan.control.plan import Segment, SessionPlan
from kneeaan.errors import DataError, NotCalibratedError
from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject
from kneeaan.storage import ProfileStore, SubjectProfile
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.calibration import (
    CalibrationRun,
    CalibrationSettings,
    StepResult,
    analyse_limb,
    calibrate_hte,
    calibrate_limb,
    describe_result,
    identification_plan,
    result_rows,
)

pytestmark = pytest.mark.slow

SUBJECT = "S1"
VIRTUAL = load_virtual_subject("paper-S1")
TRIAL_S = 5.0  # shortened identification trials (default 20 s)
REPETITIONS = 3  # shortened HTE trials (default 6 cycles per condition)


def kneeaan(home: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kneeaan", "--home", str(home), *args],
                          capture_output=True, text=True, timeout=600)


def _rel(value: float, truth: float) -> float:
    return abs(value / truth - 1)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    home = tmp_path_factory.mktemp("home")
    seeded = kneeaan(home, "subject", "new", SUBJECT, "--from-virtual", "paper-S1")
    assert seeded.returncode == 0, seeded.stderr
    before = ProfileStore(home).load_subject(SUBJECT)
    proc = kneeaan(home, "calibrate", "all", "--subject", SUBJECT, "--yes", "--json",
                   "--trial-duration", str(TRIAL_S), "--repetitions", str(REPETITIONS))
    assert proc.returncode == 0, proc.stderr
    return home, json.loads(proc.stdout), before


def _settings() -> CalibrationSettings:
    return CalibrationSettings(trial_min_s=TRIAL_S, hte_repetitions=REPETITIONS)


def test_exoskeleton_recovered_within_2_percent(live):
    _, out, _ = live
    exo = out["steps"]["exo"]
    for name, truth in PAPER_EXO.as_dict().items():
        assert _rel(exo["values"][name], truth) < 0.02, (name, exo["values"])
    assert set(exo["fit"]["rmse_by_frequency_nm"]) == {"0.1 Hz", "0.2 Hz", "0.25 Hz",
                                                       "0.5 Hz", "1 Hz"}
    assert 1 <= exo["fit"]["condition_number"] < 10
    assert exo["issues"] == []
    assert Path(exo["profile_path"]).name == "profile.toml"


def test_limb_recovered_by_superposition(live):
    _, out, _ = live
    values = out["steps"]["limb"]["values"]
    truth = VIRTUAL.limb
    assert _rel(values["inertia"], truth.inertia) < 0.05
    assert _rel(values["gravity_torque"], truth.gravity_torque) < 0.05
    assert _rel(values["damping"], truth.damping) < 0.20
    combined = values["combined"]
    assert combined["inertia"] == pytest.approx(values["inertia"] + values["exoskeleton"]
                                                ["inertia"])
    fit = out["steps"]["limb"]["fit"]
    assert fit["rmse_nm"] < 1.47  # the paper's average τe fit RMSE; the simulator is cleaner
    # the relaxed subject's EMG stayed below the effort threshold in every trial
    assert all(max(e) < fit["effort_threshold_mv"] for e in fit["effort_p_mv"].values())


def test_hte_coefficients_signs_lead_and_rmse(live):
    _, out, _ = live
    hte = out["steps"]["hte"]
    # the MPC with a high tracking weight kept every condition on the reference
    assert_hte_calibration_recovers_truth(hte["values"], hte["fit"])


def test_profiles_keep_the_replaced_calibrations(live):
    home, out, before = live
    store = ProfileStore(home)
    profile = store.load_subject(SUBJECT)
    assert before.ground_truth and not profile.ground_truth
    assert profile.limb.provenance.source == "identified"
    assert profile.hte.provenance.source == "identified"
    assert [r.kind for r in profile.history] == ["limb", "hte"]
    assert profile.history[0].value == before.limb
    device = store.load_device()
    assert device.exo.provenance.source == "identified"
    assert [r.value.provenance.source for r in device.history] == ["ground-truth"]
    assert out["profile_path"] == str(store.subject_profile_path(SUBJECT))
    # the provenance names the logs, and every log is a session log with trial events
    for step in ("exo", "limb", "hte"):
        logs = out["steps"][step]["logs"]
        assert logs and all(Path(p).is_file() for p in logs)
    assert tuple(out["steps"]["limb"]["logs"]) == profile.limb.provenance.logs


@pytest.mark.parametrize("step", ["exo", "limb", "hte"])
def test_from_log_reproduces_the_live_numbers_exactly(live, step):
    home, out, _ = live
    args = ["calibrate", step, "--json"]
    if step != "exo":
        args += ["--subject", SUBJECT]
    if step == "hte":
        args += ["--repetitions", str(REPETITIONS)]
    logs = list(out["steps"][step]["logs"])
    if step == "limb":  # several files after one --from-log; a log of another step is noted
        logs += out["steps"]["hte"]["logs"]
    proc = kneeaan(home, *args, "--from-log", *logs)
    assert proc.returncode == 0, proc.stderr
    again = json.loads(proc.stdout)
    if step == "limb":
        assert [i["kind"] for i in again["issues"]] == ["no-trials"]
    assert again["values"] == out["steps"][step]["values"]
    assert again["fit"] == out["steps"][step]["fit"]
    assert again["profile_path"] == out["steps"][step]["profile_path"]


def _truncated_copy(src: str, dst: Path, keep_s: float) -> Path:
    """A copy of a log as a crash after ``keep_s`` seconds would leave it."""
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        n = int(np.searchsorted(f["control/t"][()], keep_s))
        for group in ("control", "sim"):
            for ds in f[group].values():
                ds.resize(n, axis=0)
        events = f["events"][()]
        events = events[events["t"] < keep_s]
        f["events"].resize(len(events), axis=0)
        f["events"][...] = events
        f.attrs["complete"] = False
        f.attrs["rows_flushed"] = np.int64(n)  # the counts of the crash's last flush
        f.attrs["events_flushed"] = np.int64(len(events))
    return dst


def test_truncated_and_missing_trials_are_reported_and_the_rest_fitted(live, tmp_path):
    home, out, _ = live
    log = out["steps"]["limb"]["logs"][0]
    plan = identification_plan("limb", _settings())
    starts = np.cumsum([0.0] + [s.duration_s for s in plan.segments])
    cut = starts[3] + 3.0  # 3 s into the 0.5 Hz trial; the 1 Hz trial never started
    short = _truncated_copy(log, tmp_path / "crashed.h5", cut)
    proc = kneeaan(home, "calibrate", "limb", "--subject", SUBJECT, "--json",
                   "--trial-duration", str(TRIAL_S), "--from-log", str(short))
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    kinds = {(i["trial"], i["kind"]) for i in result["issues"]}
    assert kinds == {("0.5 Hz", "truncated"), ("1 Hz", "missing")}
    assert [t["label"] for t in result["fit"]["trials"]] == ["limb-0.1Hz", "limb-0.2Hz",
                                                             "limb-0.25Hz", "limb-0.5Hz"]
    assert result["fit"]["trials"][-1]["truncated"]
    assert _rel(result["values"]["gravity_torque"], VIRTUAL.limb.gravity_torque) < 0.05


def test_too_little_left_exits_2_and_writes_nothing(live, tmp_path):
    home, out, _ = live
    store = ProfileStore(home)
    before = store.subject_profile_path(SUBJECT).read_bytes()
    # the 0.1 Hz trial (10 s) and 1 s of the 0.2 Hz one: less than the edge trims need
    short = _truncated_copy(out["steps"]["limb"]["logs"][0], tmp_path / "early.h5", 11.0)
    proc = kneeaan(home, "calibrate", "limb", "--subject", SUBJECT, "--from-log", str(short))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "1 usable identification trial(s), at least 3 frequencies" in lines[0]
    assert "limb-0.2Hz" in lines[0] and "no trial at 1 Hz" in lines[0]
    assert store.subject_profile_path(SUBJECT).read_bytes() == before


def test_voluntary_effort_is_flagged_and_not_used(live, tmp_path):
    home, out, _ = live
    store = ProfileStore(home)
    settings = _settings()
    run = CalibrationRun(home=home, settings=settings, handle_signals=False)
    profile = store.load_subject(SUBJECT)
    law = law_config_from_profiles(profile, store.load_device(), mode="pd",
                                   overrides={"pd": {"kp": settings.limb_kp}})
    effort_plan = SessionPlan(segments=(
        Segment(label="limb-0.25Hz", duration_s=8.0,
                reference=SinusoidReference(frequency_hz=0.25), condition="EA"),))
    effort_log = run.run(effort_plan, law, tmp_path / "effort.h5", step="limb",
                         subject_id=SUBJECT, profile=profile, virtual_subject=VIRTUAL)
    logs = out["steps"]["limb"]["logs"]
    exo = store.load_device().exo.knee_params()
    result, _, _ = analyse_limb([*logs, str(effort_log)], exo, settings)
    effort = [i for i in result.issues if i["kind"] == "effort"]
    assert len(effort) == 1 and effort[0]["trial"] == "0.25 Hz"
    assert "voluntary effort" in effort[0]["message"]
    # the clean earlier trial is used instead: the same numbers as the live calibration
    assert result.values == out["steps"]["limb"]["values"]
    with pytest.raises(DataError, match="voluntary effort"):
        analyse_limb([str(effort_log)], exo, settings)


def test_live_repeat_of_a_flagged_trial(live, tmp_path, monkeypatch):
    # The subject pushes during the first 0.25 Hz trial; the operator agrees to repeat it.
    home, _, _ = live
    store = ProfileStore(home)
    store.save_subject(SubjectProfile(subject_id="S1b", virtual_subject="paper-S1"))
    settings = CalibrationSettings(frequencies_hz=(0.2, 0.25), trial_min_s=4.0,
                                   min_frequencies=2)
    import kneeaan.workflows.calibration.limb as limb_step

    original = limb_step.identification_plan
    calls = []

    def plan_with_effort(step, settings_, frequencies_hz=None, **shape):
        plan = original(step, settings_, frequencies_hz, **shape)
        calls.append(tuple(s.label for s in plan.segments))
        if len(calls) == 1:  # first session: effort in the 0.25 Hz trial
            segments = [s.model_copy(update={"condition": "EA"}) if s.label == "limb-0.25Hz"
                        else s for s in plan.segments]
            plan = SessionPlan(segments=tuple(segments))
        return plan

    monkeypatch.setattr(limb_step, "identification_plan", plan_with_effort)
    questions = []
    run = CalibrationRun(home=home, settings=settings, handle_signals=False,
                         ask=lambda q: questions.append(q) or True)
    result = calibrate_limb(run, "S1b")
    assert calls == [("limb-0.2Hz", "limb-0.25Hz"), ("limb-0.25Hz",)]
    assert len(questions) == 1 and "effort: 0.25 Hz" in questions[0]
    assert len(result.logs) == 2  # the 0.2 Hz trial from the first, 0.25 Hz from the repeat
    assert [i["kind"] for i in result.issues] == ["effort"]
    assert _rel(result.values["gravity_torque"], VIRTUAL.limb.gravity_torque) < 0.05


def test_missing_step_blocks_aan_and_dependent_steps(live):
    home, _, _ = live
    store = ProfileStore(home)
    store.save_subject(SubjectProfile(subject_id="fresh", virtual_subject="paper-S2"))
    fresh = store.load_subject("fresh")
    with pytest.raises(NotCalibratedError, match="limb"):
        fresh.require_calibrations("aan", store.load_device())
    run = CalibrationRun(home=home, settings=_settings(), handle_signals=False)
    with pytest.raises(NotCalibratedError, match="limb"):
        calibrate_hte(run, "fresh")  # the HTE trials need the knee model: refused up front
    proc = kneeaan(home, "session", "--subject", "fresh", "--mode", "aan", "--fast",
                   "--duration", "1")
    assert proc.returncode == 2
    assert "limb" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_limb_needs_the_exoskeleton_calibration(tmp_path):
    store = ProfileStore(tmp_path)
    store.save_subject(SubjectProfile(subject_id="x", virtual_subject="paper-S1"))
    proc = kneeaan(tmp_path, "calibrate", "limb", "--subject", "x", "--from-log", "none.h5")
    assert proc.returncode == 2
    assert "calibrate exo" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_bad_input_exits_2_with_one_line(tmp_path):
    for args, needle in (
        (("calibrate", "exo", "--from-log", str(tmp_path / "absent.h5")), "absent.h5"),
        (("calibrate", "exo", "--backend", "sym"), "'sym'"),
        (("calibrate", "hte", "--subject", "nobody"), "nobody"),
        (("calibrate", "exo", "--trial-duration", "-1"), "--trial-duration"),
        (("calibrate", "limb"), "Missing option '--subject'"),
        (("calibrate", "exo", "stray.h5"), "--from-log FILE"),
    ):
        proc = kneeaan(tmp_path, *args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, args
        assert proc.stdout == ""
    assert not (tmp_path / "device").exists()


def test_report_redraws_the_fits_from_the_calibration_logs(live):
    """The report's calibration section re-analyses the logs the profiles name."""
    from kneeaan.report.calibration import calibration_section
    from kneeaan.storage import ProfileStore

    home, _, _ = live
    store = ProfileStore(home)
    profile = store.load_subject("S1").model_dump(mode="json")
    device = store.load_device().model_dump(mode="json")
    section = calibration_section(profile, device)
    assert [name for name, _, _ in section.figures] == ["fit-exo", "fit-limb", "fit-hte"]
    assert section.notes == []
    values = {(cal, q): v for cal, q, v, _ in section.rows}
    assert values[("exoskeleton", "inertia")] == device["exo"]["params"]["inertia"]
    assert values[("limb", "gravity_torque")] == profile["limb"]["gravity_torque"]
    assert values[("HTE", "a1")] == profile["hte"]["a1"]
    # without the logs the tables stay and each missing figure is explained
    for cal in (profile["limb"], profile["hte"], device["exo"]):
        cal["provenance"]["logs"] = ["/nonexistent.h5"]
    section = calibration_section(profile, device)
    assert section.figures == [] and len(section.notes) == 3


def test_result_rows_give_every_value_its_unit():
    limb = StepResult(step="limb", values={"inertia": 0.43152, "damping": 0.16762,
                                           "gravity_torque": 14.257,
                                           "combined": {"inertia": 0.4693, "damping": 0.1881}},
                      fit={"rmse_nm": 0.0071, "condition_number": 1.258, "nrmse": None},
                      issues=(), logs=())
    assert result_rows(limb) == [
        ("inertia", "0.43152 kg·m²"), ("damping", "0.16762 N·m·s/rad"),
        ("gravity_torque", "14.257 N·m"),
        ("combined", "inertia=0.4693 kg·m², damping=0.1881 N·m·s/rad"),
        ("rmse_nm", "0.0071 N·m"), ("condition_number", "1.258")]
    hte = StepResult(step="hte", values={"b0": -0.47, "a1": 221.33, "a2": -81.2, "lead_s": -0.064},
                     fit={"cv_rmse_nm": 6.331, "accuracy": 0.9287}, issues=(), logs=())
    assert describe_result(hte).splitlines() == [
        "calibrate hte:", "  b0 = -0.47 N·m", "  a1 = 221.33 N·m/mV", "  a2 = -81.2 N·m/mV",
        "  lead_s = -0.064 s", "  accuracy = 0.9287", "  cv_rmse_nm = 6.331 N·m"]
    rom = StepResult(step="rom", values={"rom_deg": [8.0, 75.5], "margin_deg": 3.0}, fit={},
                     issues=(), logs=())
    assert result_rows(rom) == [("rom_deg", "8°–75.5°"), ("margin_deg", "3°")]


@pytest.mark.parametrize(("step", "row"), [("exo", r"inertia +0\.0\d+ kg·m²"),
                                           ("hte", r"a1 +\d+(\.\d+)? N·m/mV")])
def test_the_calibration_table_shows_the_units(live, step, row):
    """What the therapist reads after ``kneeaan calibrate STEP`` (stderr, no --json)."""
    home, out, _ = live
    args = ["calibrate", step] + ([] if step == "exo" else ["--subject", SUBJECT,
                                                            "--repetitions", str(REPETITIONS)])
    proc = kneeaan(home, *args, "--from-log", *out["steps"][step]["logs"])
    assert proc.returncode == 0, proc.stderr
    assert re.search(row, proc.stderr), proc.stderr


def test_a_long_profile_path_stays_on_one_line(live):
    """Rich wraps text at the console's width (80 columns without a terminal); a path split
    over two lines cannot be copied. The path lines are soft-wrapped (the terminal wraps)."""
    home, out, _ = live
    env = {**os.environ, "COLUMNS": "40"}
    proc = subprocess.run([sys.executable, "-m", "kneeaan", "--home", str(home), "calibrate",
                           "exo", "--from-log", *out["steps"]["exo"]["logs"]],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr
    assert f"profile: {out['steps']['exo']['profile_path']}" in proc.stderr.splitlines(), (
        proc.stderr)
