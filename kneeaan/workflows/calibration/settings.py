"""How the calibration trials are run and analysed, its steps and its errors."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator

from kneeaan.config import CONDITIONS, FrozenModel
from kneeaan.control.flags import Flag
from kneeaan.errors import (
    KneeaanError,
    check_option,
)

STEPS = ("exo", "limb", "hte")


BACKENDS = ("sim", "hebi")


class CalibrationInterrupted(KneeaanError):
    """The operator interrupted a live calibration (Ctrl-C, SIGTERM): nothing was saved."""

    exit_code = 130


class CalibrationIncomplete(KneeaanError):
    """A live calibration kept truncated or missing trials after its repeats: nothing was
    saved (a runtime fault, exit code 1)."""


#: Issue kinds that make a live calibration incomplete (its profile is not written).
INCOMPLETE_KINDS = ("truncated", "too-short", "missing")


#: Ticks carrying one of these flags end the usable part of a trial (the law was not in
#: charge: safe stop, e-stop, a state/encoder/device fault, a lost heartbeat).
END_FLAGS = int(Flag.SAFE_STOP | Flag.ESTOP | Flag.STATE_LIMIT | Flag.ENCODER_FAULT
                 | Flag.DEVICE_FAULT | Flag.NONFINITE_TORQUE | Flag.HEARTBEAT_LOST)


class CalibrationSettings(FrozenModel):
    """How the calibration trials are run and analysed.

    Attributes
    ----------
    frequencies_hz : tuple of float
        Reference frequencies of the exo and limb identification trials, Hz (paper).
    trial_min_s : float
        Least length of an identification trial, s; rounded up to whole cycles.
    exo_kp, limb_kp : float
        Proportional gain K of τe = K(θr − θ) without and with the subject, N·m/rad.
    kd : float
        Derivative gain, N·m·s/rad (0: the paper's proportional controller).
    cutoff_hz, filter_order, trim_s
        Zero-phase low-pass of θ (and τe) and edge trim, see ``identify_knee``.
    torque_signal : {"measured", "commanded"}
        The τe entering the fits: the actuator's measurement (paper: the SEA) or the
        command logged by the loop.
    torque_offset_ticks : float or None
        When a τe sample acts relative to its tick, in ticks; None: +0.5 for the command
        (held over the next period), −0.5 for the simulator's measurement (the torque
        applied over the period before the reading), 0 for a hardware measurement.
    min_frequencies : int
        Fewest identification frequencies a fit accepts.
    effort_threshold_mv : float
        Envelope (mV) above which a limb trial shows voluntary effort (relaxed thigh
        muscles stay below ~0.015 mV on the simulator; with HTE gains of 100–200 N·m/mV,
        0.03 mV is 3–6 N·m of torque).
    effort_percentile : float
        Percentile of each channel's envelope over the trial compared with the threshold.
    max_repeats : int
        How often trials that need it (effort, truncated, missing) are re-run live.
    hte_conditions : tuple of str
        Involvement conditions of the HTE trials (R is the baseline).
    hte_repetitions : int
        Cycles per condition used in the fit (paper: six 4 s repetitions).
    hte_frequency_hz : float
        Reference frequency of the HTE trials, Hz (paper: 0.25).
    hte_lead_in_cycles : int
        Cycles run before the repetitions of each condition and not analysed (the person
        changes behaviour, the envelope filter settles).
    hte_pause_s : float
        Pause before each HTE condition but the first, s: the leg held still at the
        reference's start angle, the person relaxed, while the next condition is announced
        with a countdown (0: the conditions run back to back). Not analysed.
    hte_w_theta : float
        Tracking weight of the MPC during the HTE trials, 1/rad² ("high").
    hte_preset : {"paper", "safe"}
        Preset of the MPC during the HTE trials.
    envelope_lowpass_hz : float
        EMG envelope low-pass during the limb and HTE trials, Hz (the HTE model is valid
        for this cut-off only).
    hte_max_lead_s : float
        Largest |lead| searched by the HTE fit, s.
    hte_cv_folds : int
        Folds of the cross-validated HTE RMSE.
    hte_phase_bins : int
        Phase bins of the relaxed torque profile.
    hte_min_cycles : float
        Fewest cycles (after the lead-in) a condition's trial must keep to be used.
    """

    frequencies_hz: tuple[float, ...] = (0.1, 0.2, 0.25, 0.5, 1.0)
    trial_min_s: float = Field(20.0, gt=0)
    exo_kp: float = Field(20.0, gt=0)
    limb_kp: float = Field(100.0, gt=0)
    kd: float = Field(0.0, ge=0)
    cutoff_hz: float = Field(5.0, gt=0)
    filter_order: int = Field(4, ge=1, le=8)
    trim_s: float = Field(0.5, ge=0)
    torque_signal: Literal["measured", "commanded"] = "measured"
    torque_offset_ticks: float | None = None
    min_frequencies: int = Field(3, ge=1)
    effort_threshold_mv: float = Field(0.03, gt=0)
    effort_percentile: float = Field(95.0, gt=0, le=100)
    max_repeats: int = Field(2, ge=0)
    hte_conditions: tuple[str, ...] = CONDITIONS
    hte_repetitions: int = Field(6, ge=1)
    hte_frequency_hz: float = Field(0.25, gt=0)
    hte_lead_in_cycles: int = Field(1, ge=0)
    hte_pause_s: float = Field(5.0, ge=0, le=60)
    hte_w_theta: float = Field(1e5, gt=0)
    hte_preset: Literal["paper", "safe"] = "paper"
    envelope_lowpass_hz: float = Field(2.0, gt=0)
    hte_max_lead_s: float = Field(0.2, ge=0)
    hte_cv_folds: int = Field(5, ge=0)
    hte_phase_bins: int = Field(200, ge=2)
    hte_min_cycles: float = Field(1.0, gt=0)

    @field_validator("frequencies_hz")
    @classmethod
    def _positive_frequencies(cls, value):
        if not value or any(not (f > 0 and math.isfinite(f)) for f in value):
            raise ValueError(f"frequencies must be finite and > 0 Hz, got {value}")
        return value

    @field_validator("hte_conditions")
    @classmethod
    def _known_conditions(cls, value):
        for cond in value:
            check_option("condition", cond, CONDITIONS)
        if "R" not in value:
            raise ValueError("hte_conditions must include the relaxed baseline 'R'")
        return value

    def trial_duration_s(self, frequency_hz: float) -> float:
        """Planned length of an identification trial at ``frequency_hz``: whole cycles, s."""
        cycles = max(1, math.ceil(self.trial_min_s * frequency_hz - 1e-9))
        return cycles / frequency_hz
