"""Calibration trials read back from session logs, their origin checks and the results of a step."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kneeaan.control.flags import Flag
from kneeaan.control.plan import parse_segment_message
from kneeaan.errors import (
    DataError,
)
from kneeaan.workflows.calibration.settings import END_FLAGS, CalibrationSettings


@dataclass(frozen=True)
class LoggedTrial:
    """One trial (segment) read back from a session log.

    Attributes
    ----------
    log : str
        The log file.
    label, condition : str
        Segment label and involvement condition.
    frequency_hz, planned_s : float
        Reference frequency (Hz) and planned length (s).
    rate_hz : float
        Control rate of the log, Hz.
    backend : str
        Backend the log was recorded on (``sim``, ``hebi``).
    t_start_s : float
        Session time at the trial's start, s.
    t, theta, theta_ref, tau_e, tau_e_commanded, phase : ndarray, shape (n,)
        The usable ticks: time s, angle rad, reference rad, measured and commanded
        torque N·m, phase of the reference cycle.
    envelope : ndarray, shape (n, 2)
        EMG envelope as the loop computed it, mV.
    cut : str or None
        Why the trial is shorter than planned (None: complete).
    envelope_lowpass_hz : float or None
        Envelope low-pass of the loop that recorded the trial (log config), Hz.
    """

    log: str
    label: str
    condition: str
    frequency_hz: float
    planned_s: float
    rate_hz: float
    backend: str
    t_start_s: float
    t: np.ndarray = field(repr=False)
    theta: np.ndarray = field(repr=False)
    theta_ref: np.ndarray = field(repr=False)
    tau_e: np.ndarray = field(repr=False)
    tau_e_commanded: np.ndarray = field(repr=False)
    phase: np.ndarray = field(repr=False)
    envelope: np.ndarray = field(repr=False)
    cut: str | None = None
    envelope_lowpass_hz: float | None = None

    @property
    def duration_s(self) -> float:
        """Length of the usable part, s."""
        return self.t.size / self.rate_hz

    @property
    def truncated(self) -> bool:
        """True when the usable part is shorter than planned."""
        return self.cut is not None

    def torque(self, signal: str) -> np.ndarray:
        """τe per tick, N·m: ``"measured"`` or ``"commanded"``."""
        return self.tau_e if signal == "measured" else self.tau_e_commanded

    def tracking_rms_rad(self) -> float:
        """RMS of θ − θr over the usable ticks, rad."""
        return float(np.sqrt(np.mean((self.theta - self.theta_ref) ** 2)))


def trials_from_log(log) -> list[LoggedTrial]:
    """Every trial of a session log, cut to its usable ticks.

    A trial spans ``trial-start`` ≤ t < its ``trial-end`` (or the end of the log when the
    log stops inside it). Leading soft-start ticks are dropped; the trial ends at the first
    tick of a safe stop, e-stop or state/encoder/device fault.

    Parameters
    ----------
    log : kneeaan.storage.SessionLog
    """
    control = log.control
    missing = [n for n in ("t", "theta", "theta_ref", "tau_e", "tau_e_measured", "ref_phase",
                           "flags", "emg_envelope") if n not in control]
    if missing:
        raise DataError(f"{log.path}: /control lacks {', '.join(missing)}")
    t = np.asarray(control["t"], dtype=float)
    flags = np.asarray(control["flags"], dtype=np.int64)
    rate_hz = float(log.attrs.get("rate_hz", 0.0))
    if not rate_hz > 0:
        raise DataError(f"{log.path}: root attribute rate_hz is missing or not positive")
    backend = str(log.attrs.get("backend", ""))
    config = log.attrs.get("config") or {}
    if isinstance(config, str):
        config = json.loads(config)
    lowpass = (config.get("envelope") or {}).get("lowpass_hz")
    envelope = np.asarray(control["emg_envelope"], dtype=float)
    envelope = envelope.reshape(envelope.shape[0], -1) if envelope.size else \
        np.zeros((t.size, 2))
    starts = [(ts, parse_segment_message(msg)) for ts, kind, msg in log.events
              if kind == "trial-start"]
    ends = [(ts, parse_segment_message(msg)) for ts, kind, msg in log.events
            if kind == "trial-end"]
    trials = []
    for i, (t0, info) in enumerate(starts):
        end = ends[i] if i < len(ends) else None
        t1 = end[0] if end is not None else math.inf
        rows = np.flatnonzero((t >= t0) & (t < t1))
        planned = float(info.get("duration_s", math.nan))
        cut = None
        if end is None:
            cut = "the log ends inside the trial"
        elif end[1].get("interrupted"):
            cut = "the session was interrupted during the trial"
        soft = (flags[rows] & int(Flag.SOFT_START)) != 0
        first = int(np.argmin(soft)) if soft.size and not soft.all() else soft.size
        rows = rows[first:]
        bad = np.flatnonzero(flags[rows] & END_FLAGS)
        if bad.size:
            tb = t[rows[bad[0]]]
            rows = rows[: bad[0]]
            cut = f"safe stop or fault at t = {tb:.3f} s"
        trials.append(LoggedTrial(
            log=str(log.path), label=str(info.get("label", f"trial-{i}")),
            condition=str(info.get("condition", "R")),
            frequency_hz=float(info.get("frequency_hz", math.nan)), planned_s=planned,
            rate_hz=rate_hz, backend=backend, t_start_s=float(t0),
            t=t[rows], theta=np.asarray(control["theta"][rows], float),
            theta_ref=np.asarray(control["theta_ref"][rows], float),
            tau_e=np.asarray(control["tau_e_measured"][rows], float),
            tau_e_commanded=np.asarray(control["tau_e"][rows], float),
            phase=np.asarray(control["ref_phase"][rows], float),
            envelope=envelope[rows], cut=cut,
            envelope_lowpass_hz=None if lowpass is None else float(lowpass)))
    return trials


@dataclass(frozen=True)
class LogOrigin:
    """Whose logs, made with which device, a calibration may use (issue 12 §5).

    Attributes
    ----------
    subject_id : str or None
        The subject calibrated; a log of another ``subject_id`` is refused (None: not
        checked, the exoskeleton step).
    device : kneeaan.storage.DeviceProfile or None
        The device calibrated or subtracted; a log made with another device is refused
        (None: not checked, the HTE step).
    home : Path or None
        The data root (a simulator log's device is its data root).
    allow_other_subject, allow_other_device : bool
        Use such logs anyway (``--allow-other-subject``, ``--allow-other-device``); each
        use is an issue of the result and is recorded in the calibration's provenance.
    """

    subject_id: str | None = None
    device: Any = None
    home: Path | None = None
    allow_other_subject: bool = False
    allow_other_device: bool = False


def _other_device(log, origin: LogOrigin) -> str | None:
    """What differs between the log's device and ``origin.device`` (None: the same)."""
    device = origin.device
    logged_id = log.attrs.get("device_id")
    if logged_id is not None and str(logged_id) != device.device_id:
        return f"device_id {logged_id!r}, not {device.device_id!r}"
    identity = str(log.attrs.get("device") or "")
    if identity.startswith("hebi:") and device.hebi is not None:
        ours = f"hebi:{device.hebi.family}/{device.hebi.name}"
        if identity != ours:
            return f"actuator {identity[5:]!r}, not {ours[5:]!r}"
    if identity.startswith("sim:") and origin.home is not None:
        home = Path(origin.home).expanduser().resolve()
        inside = home in Path(log.path).resolve().parents
        if not inside and Path(identity[4:]) != home:
            return f"the simulator of data root {identity[4:]!r}, not {str(home)!r}"
    return None


def check_log_origin(log, step: str, origin: LogOrigin | None) -> list[dict]:
    """Refuse a log of another subject or device; the issues of the ones allowed.

    Raises
    ------
    DataError
        The log's ``subject_id`` differs from ``origin.subject_id`` (without
        ``allow_other_subject``), or its device from ``origin.device`` (without
        ``allow_other_device``).
    """
    if origin is None:
        return []
    issues = []
    logged = str(log.attrs.get("subject_id", ""))
    if origin.subject_id is not None and logged != origin.subject_id:
        what = f"{log.path}: recorded with subject {logged!r}, not {origin.subject_id!r}"
        if not origin.allow_other_subject:
            raise DataError(f"calibrate {step}: {what}; nothing was saved (use "
                            "--allow-other-subject to calibrate from another subject's log)")
        issues.append(make_issue(None, "other-subject", f"{what}; used (--allow-other-subject)"))
    if origin.device is not None:
        other = _other_device(log, origin)
        if other is not None:
            what = f"{log.path}: recorded with {other}"
            if not origin.allow_other_device:
                raise DataError(f"calibrate {step}: {what}; nothing was saved (use "
                                "--allow-other-device to calibrate from another device's log)")
            issues.append(make_issue(None, "other-device", f"{what}; used (--allow-other-device)"))
    return issues


def read_trials(paths: Sequence[str | Path], step: str,
                origin: LogOrigin | None = None) -> tuple[list[LoggedTrial], list]:
    """The trials of one step (label prefix ``<step>-``) in the given logs, in order.

    Parameters
    ----------
    paths : sequence of path
    step : str
    origin : LogOrigin or None
        Whose and which device's logs are accepted (see :func:`check_log_origin`).

    Returns
    -------
    trials : list of LoggedTrial
    issues : list of dict
        A ``no-trials`` issue for every log without a trial of the step, and an
        ``other-subject`` / ``other-device`` issue for every log allowed from elsewhere.
    """
    from kneeaan.storage import read_session_log

    if not paths:
        raise DataError(f"calibrate {step}: no session log given")
    trials, issues = [], []
    for path in paths:
        log = read_session_log(path)
        issues.extend(check_log_origin(log, step, origin))
        found = [tr for tr in trials_from_log(log) if tr.label.startswith(f"{step}-")]
        if not found:
            issues.append(make_issue(None, "no-trials", f"{path}: no '{step}-' trial in this log"))
        trials.extend(found)
    return trials, issues


def origin_extra(issues: Sequence[dict]) -> dict:
    """Provenance entries of the logs used from another subject or device."""
    extra = {}
    for kind in ("other-subject", "other-device"):
        found = [i["message"] for i in issues if i["kind"] == kind]
        if found:
            extra[kind.replace("-", "_")] = "; ".join(found)
    return extra


def make_issue(label: str | None, kind: str, message: str) -> dict:
    return {"trial": label, "kind": kind, "message": message}


def envelope_effort_mv(trial: LoggedTrial, percentile: float) -> np.ndarray:
    """The ``percentile``-th percentile of each envelope channel over the trial, mV."""
    env = trial.envelope
    finite = np.all(np.isfinite(env), axis=1)
    if not finite.any():
        return np.full(env.shape[1], math.nan)
    return np.percentile(env[finite], percentile, axis=0)


def torque_offset_s(trials: Sequence[LoggedTrial], settings: CalibrationSettings) -> float:
    rates = {tr.rate_hz for tr in trials}
    backends = {tr.backend for tr in trials}
    if len(rates) > 1 or len(backends) > 1:
        raise DataError(
            f"the trials come from logs with different rates {sorted(rates)} Hz or backends "
            f"{sorted(backends)}; analyse logs of one rig and rate together")
    rate = rates.pop()
    if settings.torque_offset_ticks is not None:
        ticks = settings.torque_offset_ticks
    elif settings.torque_signal == "commanded":
        ticks = 0.5
    else:
        ticks = -0.5 if backends.pop() == "sim" else 0.0
    return ticks / rate


@dataclass(frozen=True)
class Selection:
    """The trials chosen for a fit and what was wrong with the others."""

    trials: tuple[LoggedTrial, ...]
    issues: tuple[dict, ...]
    rerun: tuple  # frequencies (identification) or conditions (HTE) worth re-running
    efforts: dict = field(default_factory=dict)  # label -> [ext, flex] mV


def choose_trial(usable: Sequence[LoggedTrial]) -> tuple[LoggedTrial | None, bool]:
    """The trial to fit among usable repeats: the last complete one, else the longest
    truncated one; and whether it is truncated (None, False when nothing is usable)."""
    complete = [tr for tr in usable if not tr.truncated]
    if complete:
        return complete[-1], False
    if usable:
        return max(usable, key=lambda tr: tr.duration_s), True
    return None, False


@dataclass(frozen=True)
class StepResult:
    """Outcome of one calibration step.

    Attributes
    ----------
    step : {"exo", "limb", "hte"}
    values : dict
        The identified values (parameters or HTE coefficients, SI units).
    fit : dict
        Fit statistics (RMSE, condition number, per-trial residuals, NRMSE, accuracy...).
    issues : tuple of dict
        Missing, truncated, too short or effort-flagged trials (``trial``, ``kind``,
        ``message``).
    logs : tuple of str
        Session logs the result was computed from.
    profile_path : str or None
        The profile written (None: analysis only).
    """

    step: str
    values: dict
    fit: dict
    issues: tuple[dict, ...]
    logs: tuple[str, ...]
    profile_path: str | None = None

    def to_json(self) -> dict:
        """Plain data for ``--json``."""
        return {"step": self.step, "values": self.values, "fit": self.fit,
                "issues": list(self.issues), "logs": list(self.logs),
                "profile_path": self.profile_path}


def used_logs(trials: Sequence[LoggedTrial]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(tr.log for tr in trials))
