"""The exo and limb steps' trials and their least-squares analysis.

Paper, "Parametric Identification": sinusoid trials under proportional control, J, B and τg
by least squares.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kneeaan.control.plan import Segment, SessionPlan
from kneeaan.errors import (
    DataError,
    check_option,
)
from kneeaan.identification import (
    KneeIdentification,
    identify_knee,
    subtract_exoskeleton,
)
from kneeaan.model import KneeParams
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.calibration.settings import CalibrationSettings
from kneeaan.workflows.calibration.trials import (
    LoggedTrial,
    LogOrigin,
    Selection,
    StepResult,
    choose_trial,
    envelope_effort_mv,
    make_issue,
    origin_extra,
    read_trials,
    torque_offset_s,
    used_logs,
)


def identification_plan(step: str, settings: CalibrationSettings,
                        frequencies_hz: Sequence[float] | None = None,
                        range_rad: tuple[float, float] | None = None) -> SessionPlan:
    """The trials of the exo or limb step: one segment per frequency, condition R; the
    paper's sine, or one over ``range_rad`` (rad; the subject's measured range of motion
    when the paper's 0.2–1.2 rad leaves it)."""
    check_option("step", step, ("exo", "limb"))
    freqs = settings.frequencies_hz if frequencies_hz is None else tuple(frequencies_hz)
    shape = {} if range_rad is None else {"offset_rad": (range_rad[0] + range_rad[1]) / 2,
                                          "amplitude_rad": (range_rad[1] - range_rad[0]) / 2}
    return SessionPlan(segments=tuple(
        Segment(label=f"{step}-{f:g}Hz", duration_s=settings.trial_duration_s(f),
                reference=SinusoidReference(frequency_hz=f, **shape), condition="R")
        for f in freqs))


def _min_identification_s(settings: CalibrationSettings) -> float:
    return 2 * settings.trim_s + 1.0


def select_identification_trials(trials: Sequence[LoggedTrial], settings: CalibrationSettings,
                                 *, check_effort: bool) -> Selection:
    """Per frequency: the last complete trial without effort, else the longest truncated.

    Trials whose EMG envelope exceeds ``effort_threshold_mv`` (``check_effort``) are never
    used; trials shorter than the edge trims plus 1 s are unusable.
    """
    chosen, issues, rerun, efforts = [], [], [], {}
    min_s = _min_identification_s(settings)
    for f in settings.frequencies_hz:
        label = f"{f:g} Hz"
        same = [tr for tr in trials if math.isclose(tr.frequency_hz, f, rel_tol=1e-6)]
        if not same:
            issues.append(make_issue(label, "missing", f"no trial at {label} in the logs"))
            rerun.append(f)
            continue
        usable = []
        for tr in same:
            where = f"{tr.label} in {Path(tr.log).name}"
            if check_effort:
                effort = envelope_effort_mv(tr, settings.effort_percentile)
                efforts[where] = [float(e) for e in effort]
                if np.any(effort > settings.effort_threshold_mv):
                    issues.append(make_issue(label, "effort", (
                        f"{where}: EMG envelope p{settings.effort_percentile:g} = "
                        + ", ".join(f"{e:.4f}" for e in effort) + " mV exceeds "
                        f"{settings.effort_threshold_mv:g} mV: voluntary effort, not used")))
                    continue
            if tr.duration_s < min_s:
                issues.append(make_issue(label, "too-short", (
                    f"{where}: {tr.duration_s:.2f} s usable of {tr.planned_s:g} s "
                    f"({tr.cut}); at least {min_s:g} s needed, not used")))
                continue
            usable.append(tr)
        best, truncated = choose_trial(usable)
        if best is not None:
            if truncated:
                issues.append(make_issue(label, "truncated", (
                    f"{best.label} in {Path(best.log).name}: {best.duration_s:.2f} s usable "
                    f"of {best.planned_s:g} s ({best.cut}); fitted as it is")))
            chosen.append(best)
        if best is None or truncated:
            rerun.append(f)
    return Selection(tuple(chosen), tuple(issues), tuple(rerun), efforts)


def _identify(selection: Selection, settings: CalibrationSettings, step: str,
              file_issues: Sequence[dict] = ()) -> KneeIdentification:
    n = len(selection.trials)
    if n < settings.min_frequencies:
        problems = "; ".join(i["message"] for i in (*file_issues, *selection.issues))
        raise DataError(
            f"calibrate {step}: {n} usable identification trial(s), at least "
            f"{settings.min_frequencies} frequencies are needed ({problems})")
    trials = selection.trials
    return identify_knee(
        [tr.t for tr in trials], [tr.theta for tr in trials],
        [tr.torque(settings.torque_signal) for tr in trials],
        labels=[f"{tr.frequency_hz:g} Hz" for tr in trials], cutoff_hz=settings.cutoff_hz,
        filter_order=settings.filter_order, trim_s=settings.trim_s,
        torque_offset_s=torque_offset_s(trials, settings))


def _fit_summary(fit: KneeIdentification, trials: Sequence[LoggedTrial]) -> dict:
    return {
        "rmse_nm": fit.rmse_nm,
        "condition_number": fit.condition_number,
        "n_samples": fit.n_samples,
        "cutoff_hz": fit.cutoff_hz,
        "rmse_by_frequency_nm": fit.rmse_by_label,
        "trials": [
            {"label": tr.label, "log": tr.log, "frequency_hz": tr.frequency_hz,
             "duration_s": tr.duration_s, "planned_s": tr.planned_s,
             "truncated": tr.truncated, "tracking_rms_rad": tr.tracking_rms_rad(),
             "rmse_nm": tf.rmse_nm}
            for tr, tf in zip(trials, fit.trials, strict=True)
        ],
    }


def analyse_exo(paths: Sequence[str | Path], settings: CalibrationSettings = CalibrationSettings(),
                origin: LogOrigin | None = None) -> tuple[StepResult, KneeIdentification]:
    """Identify the exoskeleton from the logs of its trials (no profile written)."""
    trials, issues = read_trials(paths, "exo", origin)
    sel = select_identification_trials(trials, settings, check_effort=False)
    fit = _identify(sel, settings, "exo", issues)
    result = StepResult(step="exo", values=fit.params.as_dict(),
                        fit=_fit_summary(fit, sel.trials), issues=(*issues, *sel.issues),
                        logs=used_logs(sel.trials))
    return result, fit


def analyse_limb(paths: Sequence[str | Path], exo: KneeParams,
                 settings: CalibrationSettings = CalibrationSettings(),
                 origin: LogOrigin | None = None
                 ) -> tuple[StepResult, KneeIdentification, KneeParams]:
    """Identify exoskeleton + relaxed limb and the limb by superposition (no profile written).

    Parameters
    ----------
    paths : sequence of path
        Session logs holding ``limb-`` trials.
    exo : KneeParams
        The exoskeleton's identified parameters (device profile).
    origin : LogOrigin or None
        Whose and which device's logs are accepted.
    """
    trials, issues = read_trials(paths, "limb", origin)
    sel = select_identification_trials(trials, settings, check_effort=True)
    fit = _identify(sel, settings, "limb", issues)
    limb = subtract_exoskeleton(fit.params, exo)
    summary = _fit_summary(fit, sel.trials)
    summary["effort_p_mv"] = sel.efforts
    summary["effort_threshold_mv"] = settings.effort_threshold_mv
    result = StepResult(step="limb", values={**limb.as_dict(), "combined": fit.params.as_dict(),
                                             "exoskeleton": exo.as_dict()},
                        fit=summary, issues=(*issues, *sel.issues), logs=used_logs(sel.trials))
    return result, fit, limb


def fit_extra(settings: CalibrationSettings, fit: KneeIdentification, result: StepResult) -> dict:
    return {"n_samples": fit.n_samples, "cutoff_hz": settings.cutoff_hz,
            "torque_signal": settings.torque_signal,
            "frequencies_hz": tuple(float(t["frequency_hz"]) for t in result.fit["trials"]),
            "issues": len(result.issues), **origin_extra(result.issues)}
