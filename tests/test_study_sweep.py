"""The study draws the dial (issue 13, item 7): the sweep's plots, its numbers in
study.json and the one sentence saying whether the dial is monotonic.

The console-script test runs a small real study (paper-S1, 2 s calibration trials, 6 s EA
and FA sessions each run with two seeds, pA = 0, 0.5, 1 under `safe`); the wording is
tested on constructed numbers, and the pS plots on a constructed study under both presets.
"""

import json
import math
from html import escape

import matplotlib.image
import pytest
import tomli_w
from console import assert_no_traceback, run_kneeaan
from test_study import TINY

from kneeaan.report.study import build_study_report, dial_verdicts
from kneeaan.report.sweep import dial_sentence, monotonicity
from kneeaan.workflows.dial import YIELD_SIGN
from kneeaan.workflows.study import DIAL_QUANTITIES, dial_numbers

#: test_study's tiny protocol, with FA in the HTE calibration and 6 s EA and FA sessions.
SMALL = {**TINY, "name": "sweep-small", "steps": [
    *TINY["steps"][:2], {"kind": "hte-calibration", "conditions": ["R", "EA", "FA"]},
    {"kind": "session", "condition": "EA", "duration_s": 6.0},
    {"kind": "session", "condition": "FA", "duration_s": 6.0}]}


def _points(means, spread=0.0, n=3, values=(0.0, 0.5, 1.0)):
    """Stats per swept value: n sessions at mean ± spread."""
    points = []
    for value, mean in zip(values, means, strict=True):
        samples = {f"S{i}": mean + spread * (i - (n - 1) / 2) for i in range(n)}
        points.append({"value": value, "mean": mean, "min": min(samples.values()),
                       "max": max(samples.values()), "n": n, "per_subject": samples})
    return points


# ------------------------------------------------------------------ the verdict, constructed


def test_every_step_beyond_the_spread_is_monotonic():
    v = monotonicity(_points([0.01, 0.05, 0.10], spread=0.01), direction=+1)
    assert v["verdict"] == "monotonic" and v["moves"] == "rises"
    assert v["levels"] == 3 and v["spread_known"] and not v["breaking"]


def test_a_step_that_reverses_breaks_it_and_is_named():
    v = monotonicity(_points([0.01, 0.05, 0.04, 0.10], values=(0, 0.25, 0.5, 0.75)),
                     direction=+1)
    assert v["verdict"] == "not-monotonic" and v["moves"] is None
    assert [(s["from"], s["to"]) for s in v["breaking"]] == [(0.25, 0.5)]
    assert v["breaking"][0]["change"] == pytest.approx(-0.01)


def test_a_step_inside_the_spread_is_not_resolved():
    # the mean rises at every step, but 0.5 -> 1 (+0.005) is inside the +-0.01 spread
    v = monotonicity(_points([0.01, 0.05, 0.055], spread=0.01), direction=+1)
    assert v["verdict"] == "within-spread" and v["moves"] == "rises"
    assert [(s["from"], s["to"]) for s in v["unresolved"]] == [(0.5, 1.0)]
    assert v["levels"] == 2


def test_the_wrong_direction_and_missing_numbers():
    assert monotonicity(_points([3.0, 2.0, 1.0], spread=0.1), +1)["verdict"] == \
        "wrong-direction"
    assert monotonicity(_points([3.0, 2.0, 1.0], spread=0.1), -1)["verdict"] == "monotonic"
    assert monotonicity(_points([3.0, 2.0, 1.0], spread=0.1), None)["moves"] == "falls"
    missing = monotonicity(_points([0.1, math.nan, 0.3]), +1)
    assert missing["verdict"] == "incomplete" and missing["missing"] == [0.5]


def _dial(parameter="p_a", values=(0.0, 0.5, 1.0)):
    quantity, direction = (("torque_met_nm", -1) if parameter == "p_s"
                           else ("yield_error_rad", +1))
    return {"parameter": parameter, "values": list(values), "quantity": quantity,
            "direction": direction, "cells": ["EA-extension", "FA-flexion"]}


def test_the_sentence_says_monotonic_when_every_cell_is():
    verdicts = {"safe": {"EA-extension": monotonicity(_points([0.01, 0.05, 0.1], 0.01), +1),
                         "FA-flexion": monotonicity(_points([0.0, 0.02, 0.04], 0.005), +1)}}
    sentence = dial_sentence(_dial(), verdicts)
    assert sentence.startswith("The p_a dial is monotonic under the safe preset over "
                               "p_a = 0, 0.5, 1")
    assert "in EA-extension it rises at every step (+0.01 rad → +0.1 rad, 3 " \
           "distinguishable levels)" in sentence
    assert "spread" in sentence and "not known" not in sentence
    assert sentence.endswith(".") and ". " not in sentence  # one sentence


def test_the_sentence_names_the_step_that_breaks_it_and_by_how_much():
    verdicts = {
        "paper": {"EA-extension": monotonicity(_points([0.01, 0.05, 0.1], 0.01), +1),
                  "FA-flexion": monotonicity(_points([0.02, 0.03, 0.025], 0.001), +1)},
        "safe": {"EA-extension": monotonicity(_points([0.01, 0.05, 0.055], 0.01), +1),
                 "FA-flexion": monotonicity(_points([0.0, 0.02, 0.04], 0.001), +1)},
    }
    sentence = dial_sentence(_dial(), verdicts)
    assert sentence.startswith("The p_a dial is monotonic under no preset")
    assert "in FA-flexion it is not monotonic (+0.02 rad → +0.025 rad): the step " \
           "p_a = 0.5 → 1 lowers it by 0.005 rad" in sentence
    assert "in EA-extension its mean rises at every step (+0.01 rad → +0.055 rad) but " \
           "the step p_a = 0.5 → 1 (+0.005 rad) is within the spread" in sentence
    one_good = dict(verdicts, safe={k: monotonicity(_points([0.0, 0.02, 0.04], 0.001), +1)
                                    for k in ("EA-extension", "FA-flexion")})
    assert dial_sentence(_dial(), one_good).startswith(
        "The p_a dial is monotonic under safe only")


def test_the_sentence_of_one_session_per_value_says_the_spread_is_unknown():
    verdicts = {"safe": {c: monotonicity(_points([0.3, 0.2, 0.1], n=1), -1)
                         for c in ("ER-extension", "FR-flexion")}}
    sentence = dial_sentence(_dial("p_s"), verdicts)
    assert sentence.startswith("The p_s dial is monotonic under the safe preset")
    assert "which it should lower" in sentence and "spread is not known" in sentence


# ------------------------------------------------------------------ pS, constructed study


def _phase(err, r_h, tau_e, braking, human):
    return {"tracking_error_rad": {"median": err, "q1": err, "q3": err, "n": 10},
            "r_h": r_h, "rms_mu_a": 0.1, "rms_mu_s": 0.9, "mean_tau_e_nm": tau_e,
            "braking_work_j": braking, "human_work_j": human}


def _constructed_ps_study(values=(0.0, 0.5, 1.0)):
    """Two subjects, ER and FR sessions: a robot that yields more as pS rises (ER: the
    torque pushing the leg up falls, paper 2 N·m above safe; FR: the one pushing it down)."""
    subjects = []
    for k, name in enumerate(("A", "B")):
        steps = {}
        for position, (cond, phase) in enumerate((("ER", "extension"), ("FR", "flexion"))):
            runs = []
            for preset, offset in (("paper", 2.0), ("safe", 0.0)):
                for i, value in enumerate(values):
                    sign = YIELD_SIGN[cond]
                    met = 10.0 + offset - 4.0 * i + 0.3 * k
                    runs.append({"preset": preset, "value": value, "completed": True,
                                 "logs": [], "metrics": {"phases": {phase: _phase(
                                     sign * (0.1 + 0.1 * i), 0.5, -sign * met, -1.0 - k,
                                     4.0)}}})
            steps[f"0{position + 1}-session-{cond}"] = {"kind": "session", "condition": cond,
                                                       "runs": runs}
        subjects.append({"name": name, "subject": {}, "steps": steps, "sim_s": 10.0,
                         "cpu_s": 1.0})
    return {"protocol": "constructed", "presets": ["paper", "safe"], "seed": 0,
            "sweep": {"parameter": "p_s", "values": list(values)}, "subjects": subjects,
            "wall_s": 1.0, "tasks": 0, "resumed": 0, "logs": [], "executor": "none"}


def test_ps_sweep_reports_the_torque_met_per_preset(tmp_path):
    study = _constructed_ps_study()
    report = build_study_report(study, tmp_path)
    dial = report.numbers["dial"]
    assert dial["parameter"] == "p_s" and dial["cells"] == ["ER-extension", "FR-flexion"]
    assert set(dial["presets"]) == {"paper", "safe"}  # one curve per preset
    met = dial["presets"]["paper"]["ER-extension"]["torque_met_nm"]
    assert [p["mean"] for p in met] == pytest.approx([12.15, 8.15, 4.15])
    assert [(p["min"], p["max"], p["n"]) for p in met][0] == pytest.approx((12.0, 12.3, 2))
    assert met[0]["per_subject"] == pytest.approx({"A": 12.0, "B": 12.3})
    share = dial["presets"]["safe"]["FR-flexion"]["braking_share"][0]
    assert share["per_subject"] == pytest.approx({"A": 0.25, "B": 0.5})
    assert dial["presets"]["safe"]["FR-flexion"]["yield_error_rad"][2]["mean"] == \
        pytest.approx(0.3)
    assert dial["verdicts"]["safe"]["ER-extension"]["torque_met_nm"]["verdict"] == \
        "monotonic"
    assert dial["sentence"].startswith("The p_s dial is monotonic under every preset")
    html = report.html_path.read_text()
    assert escape(dial["sentence"]) in html
    saved = json.loads(report.json_path.read_text())
    assert saved["dial"]["sentence"] == dial["sentence"]
    assert saved["dial"]["presets"]["paper"]["ER-extension"]["torque_met_nm"][1]["mean"] == \
        pytest.approx(8.15)
    sweep_png = tmp_path / "study-sweep.png"
    assert sweep_png in report.png_paths
    assert matplotlib.image.imread(sweep_png).shape[0] > 300
    # the claims that need an R session are not judged, not failed
    assert all(c["holds"] is None for c in saved["claims"]["paper"][:2])


def test_a_study_without_a_sweep_has_no_dial():
    study = _constructed_ps_study()
    study["sweep"] = None
    assert dial_numbers(study) is None


# ------------------------------------------------------------------ a real study, pA


@pytest.fixture(scope="module")
def pa_study(tmp_path_factory):
    home = tmp_path_factory.mktemp("home")
    protocol = home / "sweep-small.toml"
    protocol.write_text(tomli_w.dumps(SMALL), encoding="utf-8")
    out = home / "study"
    result = run_kneeaan(home, "study", protocol, "--subjects", "paper-S1", "--seed", "1",
                         "--preset", "safe", "--sweep", "p_a=0,0.5,1", "--repeats", "2",
                         "--out", out,
                         timeout=600)
    return result, out


def test_pa_sweep_through_the_console_script(pa_study):
    result, out = pa_study
    assert result.code == 0, result.stderr
    assert_no_traceback(result)
    numbers = json.loads((out / "study.json").read_text())
    dial = numbers["dial"]
    assert dial["parameter"] == "p_a" and dial["values"] == [0.0, 0.5, 1.0]
    assert dial["cells"] == ["EA-extension", "FA-flexion"] and list(dial["presets"]) == ["safe"]
    # the sentence is on stderr, in the report and in the JSON, and it is the one the
    # numbers in the JSON give
    recomputed = dial_sentence(dial, {p: {c: v["yield_error_rad"] for c, v in cells.items()}
                                      for p, cells in dial_verdicts(dial).items()})
    assert dial["sentence"] == recomputed
    assert dial["sentence"].startswith("The p_a dial is ")
    assert "steps judged against its spread" in dial["sentence"]  # two seeds per value
    assert escape(dial["sentence"]) in (out / "study.html").read_text()
    assert "The p_a dial is" in result.stderr
    for png in ("study-sweep.png", "study-median_error_rad.png"):
        image = matplotlib.image.imread(out / png)
        assert image.ndim == 3 and image.shape[0] > 300 and image.std() > 0


def test_pa_sweep_numbers_are_the_sessions_numbers(pa_study):
    _, out = pa_study
    numbers = json.loads((out / "study.json").read_text())
    assert numbers["repeats"] == 2
    dial = numbers["dial"]
    runs = {r["value"]: r for r in numbers["cohort"]["runs"] if r["preset"] == "safe"}
    for cond, phase in (("EA", "extension"), ("FA", "flexion")):
        points = dial["presets"]["safe"][f"{cond}-{phase}"]
        assert set(points) == set(DIAL_QUANTITIES)
        for i, value in enumerate(dial["values"]):
            sessions = runs[value]["conditions"][cond][phase]["per_subject"]
            assert set(sessions) == {"paper-S1", "paper-S1 #2"}  # the two seeds
            error = points["yield_error_rad"][i]
            assert error["n"] == 2 and error["value"] == value
            expected = {k: YIELD_SIGN[cond] * c["median_error_rad"] for k, c in sessions.items()}
            assert error["per_subject"] == pytest.approx(expected)
            assert error["mean"] == pytest.approx(sum(expected.values()) / 2)
            assert (error["min"], error["max"]) == pytest.approx(
                (min(expected.values()), max(expected.values())))
            assert len(set(expected.values())) == 2, "the repeats ran with different seeds"
            assert points["r_h"][i]["per_subject"] == pytest.approx(
                {k: c["r_h"] for k, c in sessions.items()})
            for key in sessions:
                braking = points["braking_work_j"][i]["per_subject"][key]
                human = points["human_work_j"][i]["per_subject"][key]
                # the person helps (positive work); the robot's braking is work it absorbs
                assert human > 0 and braking <= 0, (cond, value, key, braking, human)
                assert points["braking_share"][i]["per_subject"][key] == pytest.approx(
                    -braking / human)
    # every session's log is kept, the repeats apart
    logs = [e["path"] for e in numbers["logs"] if e["preset"] == "safe"]
    assert len(logs) == len(set(logs)) == 2 * 3 * 2
    assert sum("repeat2" in p for p in logs) == 2 * 3


def test_repeats_are_tasks_of_their_own():
    from test_study import _spec

    from kneeaan.workflows.protocol import parse_protocol
    from kneeaan.workflows.study import _stem, parse_sweep, plan_tasks

    spec = _spec(parse_protocol(SMALL, "small"), names=("paper-S1",), presets=("safe",),
                 sweep=parse_sweep("p_a=0,1"), repeats=3)
    sessions = [t for t in plan_tasks(spec) if t.preset is not None]
    assert len(sessions) == 2 * 2 * 3  # steps x values x repeats
    assert len({t.key for t in sessions}) == len({_stem(t) for t in sessions}) == 12
    assert sorted({t.repeat for t in sessions}) == [0, 1, 2]


def test_the_persons_work_is_the_simulators_true_torque(pa_study):
    """The summaries' work terms use /sim/tau_h where the log has it, not τ̂h."""
    from kneeaan.storage import read_session_log
    from kneeaan.workflows.session_summary import summarize, summarize_log

    _, out = pa_study
    numbers = json.loads((out / "study.json").read_text())
    entry = next(e for e in numbers["logs"] if e["preset"] == "safe"
                 and "session" in e["step"] and e["step"].endswith("EA"))
    path = out / entry["path"]
    truth = summarize_log(path)["phases"]["extension"]
    log = read_session_log(path)
    estimate = summarize(log.control, log.events)["phases"]["extension"]
    assert truth["braking_work_j"] == estimate["braking_work_j"]
    assert truth["human_work_j"] > 0 and truth["human_work_j"] != estimate["human_work_j"]
    key = "paper-S1" if entry["repeat"] == 0 else f"paper-S1 #{entry['repeat'] + 1}"
    point = numbers["dial"]["presets"]["safe"]["EA-extension"]["human_work_j"]
    assert truth["human_work_j"] == pytest.approx(
        point[numbers["dial"]["values"].index(entry["value"])]["per_subject"][key])
