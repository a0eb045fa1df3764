"""The comfortable range of motion (``kneeaan calibrate rom``, issue 14 §2).

The device runs transparent: the ``pd`` law with no stiffness and no damping, compensating
the exoskeleton's own weight (its identified τg), so the interaction torque between device
and leg is near zero. The therapist moves the relaxed leg slowly to the ends of its
comfortable range, a few times. The extremes of the (5 Hz zero-phase low-passed) angle are
the measured range; the range saved to the subject's profile is that moved ``margin_deg``
inward at each end and kept inside the device's joint range. On the simulator a scripted
hand (``kneeaan.hardware.sim.therapist``) moves the virtual subject's leg to the ends of its
``comfortable_rom_rad``.

Like the other steps the numbers come from the session log alone (``--from-log``), and the
profile is written only after the operator accepts them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from pydantic import Field

from kneeaan.config import FrozenModel
from kneeaan.control.plan import SessionPlan
from kneeaan.errors import DataError
from kneeaan.hardware.sim.therapist import TherapistHandSettings
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.calibration.run import (
    CalibrationRun,
    identified_provenance,
    saved_exo_params,
    step_virtual_subject,
)
from kneeaan.workflows.calibration.trials import StepResult, read_trials, used_logs

#: Least excursion of the leg a ROM measurement accepts, degrees.
MIN_EXCURSION_DEG = 10.0


class RomSettings(FrozenModel):
    """How the range of motion is measured.

    Attributes
    ----------
    margin_deg : float
        Safety margin taken off each measured end, degrees.
    duration_s : float
        Length of the measurement on hardware, s (the simulator runs its hand's script).
    lowpass_hz : float
        Zero-phase low-pass of θ before its extremes are taken, Hz.
    hand : TherapistHandSettings
        The simulator's scripted therapist hand.
    """

    margin_deg: float = Field(2.0, ge=0, le=20)
    duration_s: float = Field(40.0, gt=0, le=600)
    lowpass_hz: float = Field(5.0, gt=0)
    hand: TherapistHandSettings = TherapistHandSettings()


def rom_plan(duration_s: float, theta_rad: float) -> SessionPlan:
    """One transparent trial ``rom-transparent`` of ``duration_s``; its reference is a hold
    at ``theta_rad`` (shown only: the transparent law does not track it)."""
    return SessionPlan.single("R", duration_s, label="rom-transparent",
                              reference=SinusoidReference(offset_rad=theta_rad,
                                                          amplitude_rad=0.0))


def _smoothed(theta: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    from scipy.signal import butter, sosfiltfilt

    if cutoff_hz >= rate_hz / 2 or theta.size < 30:
        return theta
    sos = butter(2, cutoff_hz, fs=rate_hz, output="sos")
    return sosfiltfilt(sos, theta)


def analyse_rom(paths: Sequence[str | Path], settings: RomSettings,
                theta_bounds_rad: tuple[float, float]) -> StepResult:
    """The measured and the saved range from the logs of ``rom-`` trials (nothing written).

    Raises
    ------
    DataError
        No usable trial, or the leg moved less than ``MIN_EXCURSION_DEG``.
    """
    trials, issues = read_trials(paths, "rom")
    usable = [tr for tr in trials if tr.t.size >= tr.rate_hz]  # at least 1 s
    if not usable:
        raise DataError("calibrate rom: no usable transparent trial (at least 1 s) in "
                        + ", ".join(str(p) for p in paths))
    lows, highs = [], []
    issues = list(issues)
    for tr in usable:
        if tr.truncated:  # a range measured in part: narrower, so safe, but say so
            issues.append({"trial": tr.label, "kind": "truncated", "message": (
                f"{tr.label} in {Path(tr.log).name}: {tr.duration_s:.1f} s of "
                f"{tr.planned_s:g} s ({tr.cut}); the range may be incomplete")})
        theta = _smoothed(tr.theta[np.isfinite(tr.theta)], tr.rate_hz, settings.lowpass_hz)
        lows.append(theta.min())
        highs.append(theta.max())
    low_deg, high_deg = math.degrees(min(lows)), math.degrees(max(highs))
    if high_deg - low_deg < MIN_EXCURSION_DEG:
        raise DataError(
            f"calibrate rom: the leg moved over {high_deg - low_deg:.1f}° only "
            f"({low_deg:.1f}°–{high_deg:.1f}°); move it through its whole comfortable range "
            f"(at least {MIN_EXCURSION_DEG:g}°)")
    b_lo, b_hi = (math.degrees(x) for x in theta_bounds_rad)
    rom = (max(low_deg + settings.margin_deg, b_lo), min(high_deg - settings.margin_deg, b_hi))
    if not rom[0] < rom[1]:
        raise DataError(f"calibrate rom: the margin of {settings.margin_deg:g}° leaves no "
                        f"range of the measured {low_deg:.1f}°–{high_deg:.1f}°")
    values = {"rom_deg": [round(rom[0], 3), round(rom[1], 3)],
              "measured_deg": [round(low_deg, 3), round(high_deg, 3)],
              "margin_deg": settings.margin_deg}
    fit = {"n_samples": int(sum(tr.t.size for tr in usable)),
           "duration_s": float(sum(tr.duration_s for tr in usable)),
           "device_theta_bounds_deg": [b_lo, b_hi]}
    if rom != (low_deg + settings.margin_deg, high_deg - settings.margin_deg):
        issues = [*issues, {"trial": None, "kind": "clipped", "message": (
            f"the range was cut to the device's joint range {b_lo:.1f}°–{b_hi:.1f}°")}]
    return StepResult(step="rom", values=values, fit=fit, issues=tuple(issues),
                      logs=used_logs(usable))


def calibrate_rom(run: CalibrationRun, subject_id: str, *,
                  settings: RomSettings = RomSettings(),
                  from_logs: Sequence[str | Path] | None = None,
                  virtual_subject: str | None = None,
                  accept: Callable[[StepResult], bool] | None = None) -> StepResult:
    """Measure the subject's comfortable range of motion and save it to their profile.

    Parameters
    ----------
    run : CalibrationRun
    subject_id : str
    settings : RomSettings
    from_logs : sequence of path, optional
        Analyse these logs instead of running the measurement.
    virtual_subject : str, optional
        ``--virtual-subject`` (simulator; remembered in the profile).
    accept : callable(StepResult) -> bool, optional
        Asked before the profile is written (None: accepted); declined: nothing is saved
        (``profile_path`` None).

    Raises
    ------
    NotCalibratedError
        No exoskeleton calibration (the transparent mode compensates its weight).
    DataError
        See :func:`analyse_rom`.
    """
    from kneeaan.control.law import law_config_from_profiles
    from kneeaan.storage import RomCalibration

    store = run.store
    profile = store.load_subject(subject_id)
    device = store.load_device(missing_ok=True)
    exo = saved_exo_params(store, "rom")
    if from_logs is None:
        profile, subject = step_virtual_subject(run, profile, virtual_subject)
        sim = run.backend == "sim"
        duration = settings.hand.duration_s() if sim else settings.duration_s
        mid = sum(device.theta_bounds) / 2
        plan = rom_plan(duration, mid)
        law = law_config_from_profiles(
            profile, device, mode="pd",
            overrides={"pd": {"kp": 0.0, "kd": 0.0, "gravity_nm": exo.gravity_torque},
                       "reference": plan.segments[0].reference.model_dump(mode="json")})
        run.notify("Range of motion: the exoskeleton is transparent (it carries its own "
                   "weight only). Support the subject's leg and move it slowly to the ends "
                   f"of its comfortable range, two or three times, within {duration:g} s.")
        if sim:
            run.notify("Simulator: a scripted hand moves the virtual subject's leg.")
        log = store.new_session_path(subject_id, "calibrate-rom")
        run.run(plan, law, log, step="rom", subject_id=subject_id, profile=profile,
                virtual_subject=subject,
                simulator={"therapist_hand": settings.hand.model_dump()} if sim else None)
        logs = [log]
    else:
        logs = [Path(p) for p in from_logs]
    result = analyse_rom(logs, settings, tuple(device.theta_bounds))
    if accept is not None and not accept(result):
        return result
    values = result.values
    calibration = RomCalibration(
        rom_deg=tuple(values["rom_deg"]), measured_deg=tuple(values["measured_deg"]),
        margin_deg=settings.margin_deg,
        provenance=identified_provenance(result.logs, {"lowpass_hz": settings.lowpass_hz,
                                             "n_samples": result.fit["n_samples"],
                                             "issues": len(result.issues)}))
    _, path = store.update_subject(  # under the profile lock: no lost update
        profile.subject_id, lambda current: current.with_rom(calibration))
    return dataclasses.replace(result, profile_path=str(path))
