"""The exo step, the exoskeleton alone: J, B, τg of the device, saved to the device profile."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from kneeaan.workflows.calibration.identification import (
    analyse_exo,
    fit_extra,
    identification_plan,
    select_identification_trials,
)
from kneeaan.workflows.calibration.run import (
    CalibrationRun,
    accepted_or_measured,
    identified_provenance,
    run_with_repeats,
)
from kneeaan.workflows.calibration.settings import CalibrationSettings
from kneeaan.workflows.calibration.trials import StepResult, read_trials


def _exo_law_config(device, settings: CalibrationSettings):
    from kneeaan.control.law import LawConfig

    limit = device.torque_limit_nm
    return LawConfig.model_validate({
        "mode": "pd", "preset": "safe", "pd": {"kp": settings.exo_kp, "kd": settings.kd},
        "envelope": {"lowpass_hz": settings.envelope_lowpass_hz},
        "mpc": {"tau_bounds": (-limit, limit), "theta_bounds": tuple(device.theta_bounds)},
        "safety": {"tau_limit_nm": limit, "theta_limits_rad": tuple(device.theta_bounds)},
    })


def calibrate_exo(run: CalibrationRun, *, from_logs: Sequence[str | Path] | None = None
                  ) -> StepResult:
    """Identify the exoskeleton (no person attached) and save it to the device profile.

    Live: runs the five-frequency plan (and repeats of missing/truncated trials) through
    ``run_session``; logs go to ``<home>/device/sessions/``. With ``from_logs`` only the
    analysis runs. The device profile keeps the previous calibration in ``history``.
    """
    from kneeaan.storage import ExoCalibration, FrequencyResidual
    from kneeaan.storage.paths import unique_stamped_path

    store = run.store
    device = store.load_device(missing_ok=True)
    settings = run.settings
    origin = run.origin(None, device)

    def measure() -> list[Path]:
        if run.backend == "sim":
            run.notify("Simulator: the exoskeleton alone (no virtual subject attached).")
        run.notify("Remove the subject from the exoskeleton: nothing may be attached.")
        sessions = store.device_profile_path.parent / "sessions"
        sessions.mkdir(parents=True, exist_ok=True)

        def new_log():
            return unique_stamped_path(sessions, lambda s: f"{s}-calibrate-exo.h5")

        return run_with_repeats(
            run, lambda freqs: identification_plan("exo", settings, freqs),
            lambda paths: select_identification_trials(read_trials(paths, "exo", origin)[0],
                                                       settings, check_effort=False),
            new_log, {"law_config": _exo_law_config(device, settings), "step": "exo",
                      "subject_id": ""},
            "Trials at frequencies (Hz)")

    def analyse(logs):
        result, fit = analyse_exo(logs, settings, origin)
        return result, ExoCalibration(
            params=fit.params, rmse_nm=fit.rmse_nm, condition_number=fit.condition_number,
            residual_rms_nm=tuple(FrequencyResidual(frequency_hz=float(label.split()[0]),
                                                    rms_nm=rms)
                                  for label, rms in fit.rmse_by_label.items()),
            provenance=identified_provenance(result.logs, fit_extra(settings, fit, result)))

    result, calibration = accepted_or_measured(run, from_logs, measure, analyse)
    _, path = store.update_device(lambda current: current.with_exo(calibration))
    return dataclasses.replace(result, profile_path=str(path))
