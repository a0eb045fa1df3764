"""Calibration plans and the deterministic trial selection, without running sessions."""

import math

import numpy as np
import pytest

from kneeaan.workflows.calibration import (
    CalibrationSettings,
    LoggedTrial,
    hte_plan,
    identification_plan,
    select_hte_trials,
    select_identification_trials,
)

RATE_HZ = 500.0


def _trial(frequency_hz, duration_s, *, log="a.h5", cut=None, condition="R",
           envelope_mv=0.005, planned_s=None):
    n = int(round(duration_s * RATE_HZ))
    t = 10.0 + np.arange(n) / RATE_HZ
    zeros = np.zeros(n)
    label = f"limb-{frequency_hz:g}Hz" if condition == "R" else f"hte-{condition}"
    return LoggedTrial(
        log=log, label=label, condition=condition, frequency_hz=frequency_hz,
        planned_s=planned_s or duration_s, rate_hz=RATE_HZ, backend="sim", t_start_s=10.0,
        t=t, theta=zeros, theta_ref=zeros, tau_e=zeros, tau_e_commanded=zeros,
        phase=np.mod((t - 10.0) * frequency_hz, 1.0), envelope=np.full((n, 2), envelope_mv),
        cut=cut)


def test_identification_plan_runs_whole_cycles_at_the_paper_frequencies():
    settings = CalibrationSettings()
    plan = identification_plan("exo", settings)
    assert [s.label for s in plan.segments] == ["exo-0.1Hz", "exo-0.2Hz", "exo-0.25Hz",
                                                "exo-0.5Hz", "exo-1Hz"]
    for seg in plan.segments:
        cycles = seg.duration_s * seg.reference.frequency_hz
        assert cycles == pytest.approx(round(cycles)) and seg.duration_s >= 20.0
        assert seg.condition == "R"
        assert (seg.reference.offset_rad, seg.reference.amplitude_rad) == (0.7, 0.5)
    short = identification_plan("limb", CalibrationSettings(trial_min_s=5), [0.1, 1.0])
    assert [s.duration_s for s in short.segments] == [10.0, 5.0]


def test_hte_plan_has_a_lead_in_and_the_repetitions_per_condition():
    plan = hte_plan(CalibrationSettings(hte_pause_s=0))
    assert [s.condition for s in plan.segments] == ["R", "EA", "ER", "FA", "FR"]
    assert all(s.duration_s == pytest.approx(7 * 4.0) for s in plan.segments)
    assert all(s.reference.frequency_hz == 0.25 for s in plan.segments)
    assert not any(s.is_pause for s in plan.segments)


def test_hte_plan_pauses_between_conditions_holding_the_start_angle():
    paused = hte_plan(CalibrationSettings())  # default: a 5 s pause
    trials = [s for s in paused.segments if not s.is_pause]
    assert trials == list(hte_plan(CalibrationSettings(hte_pause_s=0)).segments)
    assert [s.label for s in paused.segments] == [
        "hte-R", "pause-hte-EA", "hte-EA", "pause-hte-ER", "hte-ER", "pause-hte-FA",
        "hte-FA", "pause-hte-FR", "hte-FR"]
    for pause, after in zip(paused.segments[1::2], paused.segments[2::2], strict=True):
        assert pause.duration_s == 5.0 and pause.condition == "R"  # the person relaxed
        assert pause.next_condition == after.condition
        t = np.linspace(0.0, 5.0, 101)
        # held still where the next condition's reference starts (its minimum, 0.2 rad)
        assert np.allclose(pause.reference.theta(t), after.reference.theta(0.0))
        assert np.allclose(pause.reference.theta_dot(t), 0.0)
    assert paused.duration_s == pytest.approx(5 * 28.0 + 4 * 5.0)
    # a re-run of two conditions pauses between them too
    again = hte_plan(CalibrationSettings(hte_pause_s=2.5), ("EA", "FR"))
    assert [(s.label, s.duration_s) for s in again.segments] == [
        ("hte-EA", 28.0), ("pause-hte-FR", 2.5), ("hte-FR", 28.0)]


def test_settings_are_validated():
    with pytest.raises(ValueError, match="relaxed baseline"):
        CalibrationSettings(hte_conditions=("EA", "ER"))
    with pytest.raises(ValueError, match="'XX'"):
        CalibrationSettings(hte_conditions=("R", "XX"))
    with pytest.raises(ValueError, match="frequencies"):
        CalibrationSettings(frequencies_hz=(0.1, -1.0))
    with pytest.raises(ValueError, match="extra"):
        CalibrationSettings(trial_min=3)
    with pytest.raises(ValueError, match="hte_pause_s"):
        CalibrationSettings(hte_pause_s=-1)


def test_last_complete_trial_wins_else_the_longest_truncated():
    settings = CalibrationSettings(frequencies_hz=(0.1, 0.2, 0.5, 1.0))
    trials = [
        _trial(0.1, 20, log="first.h5"), _trial(0.1, 20, log="second.h5"),
        _trial(0.2, 6, log="first.h5", cut="the log ends inside the trial", planned_s=20),
        _trial(0.2, 9, log="second.h5", cut="safe stop", planned_s=20),
        _trial(0.5, 1.5, cut="safe stop", planned_s=20),
    ]
    sel = select_identification_trials(trials, settings, check_effort=False)
    assert [(tr.frequency_hz, tr.log) for tr in sel.trials] == [(0.1, "second.h5"),
                                                                (0.2, "second.h5")]
    kinds = [(i["trial"], i["kind"]) for i in sel.issues]
    assert kinds == [("0.2 Hz", "truncated"), ("0.5 Hz", "too-short"), ("1 Hz", "missing")]
    assert sel.rerun == (0.2, 0.5, 1.0)


def test_effort_trials_are_never_used():
    settings = CalibrationSettings(frequencies_hz=(0.25,))
    trials = [_trial(0.25, 20, log="clean.h5"), _trial(0.25, 20, log="push.h5",
                                                       envelope_mv=0.08)]
    sel = select_identification_trials(trials, settings, check_effort=True)
    assert [tr.log for tr in sel.trials] == ["clean.h5"]
    assert [i["kind"] for i in sel.issues] == ["effort"]
    assert "0.0800, 0.0800 mV exceeds 0.03 mV" in sel.issues[0]["message"]
    assert sel.rerun == ()
    unchecked = select_identification_trials(trials, settings, check_effort=False)
    assert [tr.log for tr in unchecked.trials] == ["push.h5"]


def test_hte_selection_drops_the_lead_in_and_reports_short_conditions():
    settings = CalibrationSettings(hte_conditions=("R", "EA", "ER"), hte_repetitions=2)
    trials = [_trial(0.25, 12, condition="R"), _trial(0.25, 6, condition="EA",
                                                      cut="safe stop", planned_s=12)]
    sel = select_hte_trials(trials, settings)
    assert [tr.condition for tr in sel.trials] == ["R"]
    assert sel.trials[0].duration_s == pytest.approx(8.0)  # 12 s minus the 4 s lead-in
    assert math.isclose(sel.trials[0].t[0], 14.0)
    kinds = [(i["trial"], i["kind"]) for i in sel.issues]
    assert kinds == [("EA", "too-short"), ("ER", "missing")]
    assert sel.rerun == ("EA", "ER")
