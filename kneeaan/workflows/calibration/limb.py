"""The limb step: the relaxed subject's fit minus the exoskeleton's, saved to the profile."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from kneeaan.workflows.calibration.identification import (
    analyse_limb,
    fit_extra,
    identification_plan,
    select_identification_trials,
)
from kneeaan.workflows.calibration.run import (
    CalibrationRun,
    accepted_or_measured,
    identified_provenance,
    run_with_repeats,
    saved_exo_params,
    step_virtual_subject,
)
from kneeaan.workflows.calibration.trials import StepResult, read_trials


def calibrate_limb(run: CalibrationRun, subject_id: str, *,
                   from_logs: Sequence[str | Path] | None = None,
                   virtual_subject: str | None = None) -> StepResult:
    """Identify the relaxed subject's limb by superposition and save it to their profile.

    The EMG envelope of every trial is checked for voluntary effort; flagged (and missing
    or truncated) trials are repeated live after asking (``run.ask``). The subject profile
    keeps the previous limb calibration in ``history``; the profile is re-read under its
    lock when the result is saved, so a calibration saved meanwhile by another process
    (e.g. the HTE) is kept.
    """
    from kneeaan.control.law import law_config_from_profiles
    from kneeaan.storage import KneeParamsRecord, LimbCalibration

    store = run.store
    profile = store.load_subject(subject_id)
    exo = saved_exo_params(store, "limb")
    device = store.load_device(missing_ok=True)
    settings = run.settings
    origin = run.origin(subject_id, device)

    def measure() -> list[Path]:
        from kneeaan.exercise import PAPER_ROM_RAD

        current, subject = step_virtual_subject(run, profile, virtual_subject)
        run.notify("Attach the subject. Ask them to relax and not to help or resist the "
                   "movement.")
        law = law_config_from_profiles(
            current, device, mode="pd",
            overrides={"pd": {"kp": settings.limb_kp, "kd": settings.kd},
                       "envelope": {"lowpass_hz": settings.envelope_lowpass_hz}})
        rom = current.rom.rom_rad if current.rom is not None else None
        inside = rom is None or (rom[0] <= PAPER_ROM_RAD[0] and PAPER_ROM_RAD[1] <= rom[1])
        in_rom = {} if inside else {"range_rad": rom}
        return run_with_repeats(
            run, lambda freqs: identification_plan("limb", settings, freqs, **in_rom),
            lambda paths: select_identification_trials(read_trials(paths, "limb", origin)[0],
                                                       settings, check_effort=True),
            lambda: store.new_session_path(subject_id, "calibrate-limb"),
            {"law_config": law, "step": "limb", "subject_id": subject_id,
             "profile": current, "virtual_subject": subject},
            "Trials at frequencies (Hz)")

    def analyse(logs):
        result, fit, limb = analyse_limb(logs, exo, settings, origin)
        extra = {**fit_extra(settings, fit, result), "exo_inertia": exo.inertia,
                 "exo_damping": exo.damping, "exo_gravity_torque": exo.gravity_torque}
        return result, LimbCalibration(
            inertia=limb.inertia, damping=limb.damping, gravity_torque=limb.gravity_torque,
            combined=KneeParamsRecord.model_validate(fit.params), rmse_nm=fit.rmse_nm,
            provenance=identified_provenance(result.logs, extra))

    result, calibration = accepted_or_measured(run, from_logs, measure, analyse)
    _, path = store.update_subject(subject_id, lambda current: current.with_limb(calibration))
    return dataclasses.replace(result, profile_path=str(path))
