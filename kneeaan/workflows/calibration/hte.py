"""The HTE step: five involvement conditions, the human torque reference and the fit of the HTE."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kneeaan.control.plan import Segment, SessionPlan
from kneeaan.errors import (
    DataError,
)
from kneeaan.identification import (
    HteTrial,
    build_hte_dataset,
)
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.calibration.run import (
    CalibrationRun,
    accepted_or_measured,
    identified_provenance,
    run_with_repeats,
    step_virtual_subject,
)
from kneeaan.workflows.calibration.settings import CalibrationSettings
from kneeaan.workflows.calibration.trials import (
    LoggedTrial,
    LogOrigin,
    Selection,
    StepResult,
    choose_trial,
    make_issue,
    origin_extra,
    read_trials,
    used_logs,
)


def hte_plan(settings: CalibrationSettings,
             conditions: Sequence[str] | None = None, reference=None) -> SessionPlan:
    """The HTE trials: per condition a lead-in plus ``hte_repetitions`` cycles of
    ``reference`` (the subject's exercise; default the paper's sine at
    ``hte_frequency_hz``, which must be the reference's frequency), with a pause of
    ``hte_pause_s`` before every condition but the first (the leg held at the reference's
    start angle while the next condition is announced; labels ``pause-hte-<C>``, which
    the analysis skips). Every condition starts its reference at phase 0."""
    conds = settings.hte_conditions if conditions is None else tuple(conditions)
    f = settings.hte_frequency_hz
    reference = reference if reference is not None else SinusoidReference(frequency_hz=f)
    cycles = settings.hte_lead_in_cycles + settings.hte_repetitions
    return SessionPlan(segments=tuple(
        Segment(label=f"hte-{c}", duration_s=cycles / f, reference=reference, condition=c)
        for c in conds)).with_pauses(settings.hte_pause_s)


def select_hte_trials(trials: Sequence[LoggedTrial], settings: CalibrationSettings) -> Selection:
    """Per condition: the last complete trial, else the longest truncated one; each cut
    to the cycles after its lead-in."""
    chosen, issues, rerun = [], [], []
    f = settings.hte_frequency_hz
    lead_in_s = settings.hte_lead_in_cycles / f
    need_s = settings.hte_min_cycles / f
    for cond in settings.hte_conditions:
        same = [tr for tr in trials if tr.condition == cond
                and math.isclose(tr.frequency_hz, f, rel_tol=1e-6)]
        if not same:
            issues.append(make_issue(cond, "missing", f"no HTE trial in condition {cond} at "
                                                  f"{f:g} Hz in the logs"))
            rerun.append(cond)
            continue
        usable = []
        for tr in same:
            kept = _after_lead_in(tr, lead_in_s)
            if kept.duration_s < need_s:
                issues.append(make_issue(cond, "too-short", (
                    f"{tr.label} in {Path(tr.log).name}: {kept.duration_s:.2f} s after the "
                    f"{lead_in_s:g} s lead-in ({tr.cut or 'complete'}); at least "
                    f"{need_s:g} s needed, not used")))
                continue
            usable.append(kept)
        best, truncated = choose_trial(usable)
        if best is not None:
            if truncated:
                issues.append(make_issue(cond, "truncated", (
                    f"{best.label} in {Path(best.log).name}: {best.duration_s:.2f} s after "
                    f"the lead-in of {best.planned_s - lead_in_s:g} s planned ({best.cut}); "
                    "fitted as it is")))
            chosen.append(best)
        if best is None or truncated:
            rerun.append(cond)
    return Selection(tuple(chosen), tuple(issues), tuple(rerun))


def _after_lead_in(tr: LoggedTrial, lead_in_s: float) -> LoggedTrial:
    keep = tr.t >= tr.t_start_s + lead_in_s - 0.5 / tr.rate_hz
    arrays = {name: getattr(tr, name)[keep] for name in
              ("t", "theta", "theta_ref", "tau_e", "tau_e_commanded", "phase", "envelope")}
    return dataclasses.replace(tr, **arrays)


def _envelope_lowpass(trials: Sequence[LoggedTrial]) -> float:
    values = {tr.envelope_lowpass_hz for tr in trials}
    if None in values:
        logs = sorted({tr.log for tr in trials if tr.envelope_lowpass_hz is None})
        raise DataError(f"{logs[0]}: the log's config has no envelope.lowpass_hz")
    if len(values) != 1:
        raise DataError(f"the HTE logs were recorded with different envelope low-pass "
                        f"cut-offs {sorted(values)} Hz; fit them separately")
    return values.pop()


@dataclass(frozen=True)
class HteFitData:
    """The regression data of an HTE calibration, read back from its logs.

    Attributes
    ----------
    trials : tuple of LoggedTrial
        The selected trials (one per condition), in dataset order.
    dataset : kneeaan.identification.HteDataset
        Envelope (mV), reference human torque τhr (N·m), condition and trial index per tick.
    rate_hz : float
        Control rate of the logs, Hz.
    envelope_lowpass_hz : float
        Low-pass cut-off the logged envelopes were made with, Hz.
    issues : tuple of dict
        Missing, truncated or unusable trials.
    """

    trials: tuple[LoggedTrial, ...]
    dataset: object
    rate_hz: float
    envelope_lowpass_hz: float
    issues: tuple[dict, ...]


def hte_fit_data(paths: Sequence[str | Path],
                 settings: CalibrationSettings = CalibrationSettings(),
                 origin: LogOrigin | None = None) -> HteFitData:
    """Select the HTE trials of ``paths`` and build the regression data (τhr by phase)."""
    trials, issues = read_trials(paths, "hte", origin)
    sel = select_hte_trials(trials, settings)
    if not any(tr.condition == "R" for tr in sel.trials):
        raise DataError("calibrate hte: no usable relaxed (R) trial, the baseline of "
                        "tau_hr = tau_e,R - tau_e,C; " + "; ".join(i["message"] for i in
                                                                  (*issues, *sel.issues)))
    rates = {tr.rate_hz for tr in sel.trials}
    if len(rates) != 1:
        raise DataError(f"the HTE logs have different control rates {sorted(rates)} Hz")
    dataset = build_hte_dataset(
        [HteTrial(tr.condition, tr.phase, tr.torque(settings.torque_signal), tr.envelope,
                  label=tr.label) for tr in sel.trials],
        n_bins=settings.hte_phase_bins)
    return HteFitData(trials=tuple(sel.trials), dataset=dataset, rate_hz=rates.pop(),
                      envelope_lowpass_hz=_envelope_lowpass(sel.trials),
                      issues=(*issues, *sel.issues))


def analyse_hte(paths: Sequence[str | Path],
                settings: CalibrationSettings = CalibrationSettings(),
                origin: LogOrigin | None = None):
    """Fit the HTE model from the logs of the HTE trials (no profile written).

    Returns
    -------
    result : StepResult
    model : kneeaan.hte.HteModel
    envelope_lowpass_hz : float
    """
    from kneeaan.hte import fit_hte

    data = hte_fit_data(paths, settings, origin)
    dataset = data.dataset
    model = fit_hte(dataset.envelope, dataset.tau_ref, data.rate_hz,
                    max_lead_s=settings.hte_max_lead_s, cv_folds=settings.hte_cv_folds,
                    trial_ids=dataset.trial_index)
    per_condition = {}
    prediction = model.predict(dataset.envelope)
    for i, tr in enumerate(data.trials):
        mask = dataset.trial_index == i
        per_condition[tr.condition] = {
            "label": tr.label, "log": tr.log, "duration_s": tr.duration_s,
            "truncated": tr.truncated, "tracking_rms_rad": tr.tracking_rms_rad(),
            "tau_ref_rms_nm": float(np.sqrt(np.mean(dataset.tau_ref[mask] ** 2))),
            "rmse_nm_at_zero_lead": float(np.sqrt(np.mean(
                (prediction[mask] - dataset.tau_ref[mask]) ** 2))),
        }
    values = {"b0": model.b0, "a1": model.a1, "a2": model.a2, "lead_s": model.lead_s}
    fit = {"rmse_nm": model.rmse_nm, "nrmse": model.nrmse, "accuracy": model.accuracy,
           "cv_rmse_nm": model.cv_rmse_nm, "r2": model.r2, "tau_range_nm": model.tau_range_nm,
           "n_samples": model.n_samples, "envelope_lowpass_hz": data.envelope_lowpass_hz,
           "conditions": per_condition}
    result = StepResult(step="hte", values=values, fit=fit, issues=data.issues,
                        logs=used_logs(data.trials))
    return result, model, data.envelope_lowpass_hz


def calibrate_hte(run: CalibrationRun, subject_id: str, *,
                  from_logs: Sequence[str | Path] | None = None,
                  virtual_subject: str | None = None) -> StepResult:
    """Calibrate the subject's HTE model and save it to their profile.

    Live: the MPC in ``passive`` mode (m = 1) with ``hte_w_theta`` and no human torque in
    its model follows the subject's exercise (default the paper's 0.25 Hz sine) through the
    conditions of ``settings.hte_conditions``; the reference human torque is τe,R − τe,C
    aligned by phase of the cycle. The profile is re-read under its lock when the result
    is saved.
    """
    from kneeaan.control.law import law_config_from_profiles
    from kneeaan.storage import HteCalibration

    store = run.store
    profile = store.load_subject(subject_id)
    settings = run.settings
    origin = run.origin(subject_id, None)
    if from_logs is None:
        from kneeaan.workflows.session import subject_exercise

        # the trials follow the subject's exercise (shape, range, period)
        exercise = subject_exercise(store, profile)
        settings = settings.model_copy(
            update={"hte_frequency_hz": exercise.reference.frequency_hz})
    else:
        # the logs' HTE trials at one frequency (any exercise): analysed at that frequency
        trials = read_trials([Path(p) for p in from_logs], "hte", origin)[0]
        freqs = {round(tr.frequency_hz, 9) for tr in trials}
        if len(freqs) == 1:
            settings = settings.model_copy(update={"hte_frequency_hz": freqs.pop()})

    def measure() -> list[Path]:
        from kneeaan.exercise import check_exercise, limits_from_law_config

        device = store.load_device(missing_ok=True)
        current, subject = step_virtual_subject(run, profile, virtual_subject)
        law = law_config_from_profiles(
            current, device, mode="passive", preset=settings.hte_preset,
            overrides={"human_torque_in_model": False, "hte": None,
                       "mpc": {"w_theta": settings.hte_w_theta},
                       "envelope": {"lowpass_hz": settings.envelope_lowpass_hz},
                       "reference": exercise.reference.model_dump(mode="json")})
        check_exercise(exercise, limits_from_law_config(
            law, current.rom.rom_rad if current.rom is not None else None))
        pause = (f" Before each condition the leg rests for {settings.hte_pause_s:g} s while "
                 "the next one is announced." if settings.hte_pause_s > 0 else "")
        run.notify(
            "HTE trials: the exoskeleton follows the movement stiffly. Per condition, ask "
            "the subject to: R relax; EA help the extension (lifting); ER resist the "
            "extension; FA help the flexion (lowering); FR resist the flexion." + pause)
        return run_with_repeats(
            run, lambda conds: hte_plan(settings, conds, exercise.reference),
            lambda paths: select_hte_trials(read_trials(paths, "hte", origin)[0], settings),
            lambda: store.new_session_path(subject_id, "calibrate-hte"),
            {"law_config": law, "step": "hte", "subject_id": subject_id,
             "profile": current, "virtual_subject": subject},
            "Conditions")

    def analyse(logs):
        result, model, lowpass = analyse_hte(logs, settings, origin)
        return result, HteCalibration(
            b0=model.b0, a1=model.a1, a2=model.a2, lead_s=model.lead_s,
            rmse_nm=model.rmse_nm, nrmse=model.nrmse, accuracy=model.accuracy,
            cv_rmse_nm=model.cv_rmse_nm, envelope_lowpass_hz=lowpass,
            provenance=identified_provenance(result.logs, {
                "n_samples": model.n_samples, "r2": model.r2,
                "tau_range_nm": model.tau_range_nm,
                "conditions": ",".join(result.fit["conditions"]),
                "w_theta": settings.hte_w_theta, "issues": len(result.issues),
                **origin_extra(result.issues)}))

    result, calibration = accepted_or_measured(run, from_logs, measure, analyse)
    _, path = store.update_subject(subject_id, lambda current: current.with_hte(calibration))
    return dataclasses.replace(result, profile_path=str(path))
