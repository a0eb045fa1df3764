"""Knee-model identification by linear least squares (paper, "Parametric Identification").

The joint angle of each trial is low-pass filtered at 5 Hz without phase shift
(``scipy.signal.sosfiltfilt``), differentiated twice, and the torque balance of the model
(paper eq. 1 with ``τh = 0``)

    τe = J·θ̈ + B·θ̇ + τg·sin θ

is solved for ``(J, B, τg)`` over every trial jointly with ``numpy.linalg.lstsq``. The
exoskeleton alone gives the device's parameters, the relaxed subject attached the
combined ones; :func:`subtract_exoskeleton` infers the limb by superposition.

Two choices beyond the paper's text, both documented in ``docs/calibration.md``:

- the torque is filtered with the same zero-phase filter as the angle (``filter_torque``),
  so both sides of the balance see the same filter and the resonance of the proportional
  loop near the cut-off does not bias J;
- a torque sample can be time-shifted before the fit (``torque_offset_s``): a command held
  over a control period acts, on average, half a period after its timestamp.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from kneeaan.errors import DataError
from kneeaan.model import KneeParams

#: Names of the regression columns, in order, with the parameter each one multiplies.
REGRESSORS = ("theta_ddot", "theta_dot", "sin_theta")
_PARAMS = ("inertia", "damping", "gravity_torque")
_PARAM_UNITS = {"inertia": "kg*m^2", "damping": "N*m*s/rad", "gravity_torque": "N*m"}


@dataclass(frozen=True)
class TrialFit:
    """How well the identified model explains one trial.

    Attributes
    ----------
    label : str
        The trial's label (e.g. ``"0.25 Hz"``).
    n_samples : int
        Samples of the trial used in the fit (after the edge trim).
    duration_s : float
        Time span of those samples, s.
    rmse_nm : float
        RMS of the torque residual over the trial, N·m.
    """

    label: str
    n_samples: int
    duration_s: float
    rmse_nm: float


@dataclass(frozen=True)
class KneeIdentification:
    """Result of :func:`identify_knee`.

    Attributes
    ----------
    params : KneeParams
        Identified J (kg·m²), B (N·m·s/rad), τg (N·m).
    rmse_nm : float
        RMS of the torque residual over every sample used, N·m.
    residuals_nm : ndarray, shape (n,)
        ``τe − τ̂e`` per sample used, N·m (τe as entered in the fit, i.e. filtered when
        ``filter_torque``).
    condition_number : float
        2-norm condition number of the regressor matrix with unit-norm columns (units do
        not inflate it; a large value means the motion did not separate J, B and τg).
    n_samples : int
        Samples used in the fit.
    trials : tuple of TrialFit
        Per-trial residual statistics, in input order.
    t_s, tau_e_nm, tau_e_hat_nm : ndarray, shape (n,)
        Time (s), fitted torque and model torque (N·m) of the samples used, for plots.
    trial_index : ndarray of int, shape (n,)
        Which entry of ``trials`` each sample belongs to.
    cutoff_hz : float
        Low-pass cut-off used, Hz.
    """

    params: KneeParams
    rmse_nm: float
    residuals_nm: np.ndarray = field(repr=False)
    condition_number: float
    n_samples: int
    trials: tuple[TrialFit, ...]
    t_s: np.ndarray = field(repr=False)
    tau_e_nm: np.ndarray = field(repr=False)
    tau_e_hat_nm: np.ndarray = field(repr=False)
    trial_index: np.ndarray = field(repr=False)
    cutoff_hz: float

    @property
    def rmse_by_label(self) -> dict[str, float]:
        """RMS residual (N·m) per distinct trial label (repetitions pooled), input order."""
        out: dict[str, float] = {}
        labels = [tr.label for tr in self.trials]
        for label in dict.fromkeys(labels):
            members = [i for i, lab in enumerate(labels) if lab == label]
            mask = np.isin(self.trial_index, members)
            out[label] = float(np.sqrt(np.mean(self.residuals_nm[mask] ** 2)))
        return out

    def summary(self) -> dict:
        """Plain-data summary (numbers and labels only) for JSON output and profiles."""
        return {
            "params": self.params.as_dict(),
            "rmse_nm": self.rmse_nm,
            "condition_number": self.condition_number,
            "n_samples": self.n_samples,
            "cutoff_hz": self.cutoff_hz,
            "rmse_by_label_nm": self.rmse_by_label,
            "trials": [
                {"label": tr.label, "n_samples": tr.n_samples, "duration_s": tr.duration_s,
                 "rmse_nm": tr.rmse_nm}
                for tr in self.trials
            ],
        }


@dataclass(frozen=True)
class _Trial:
    label: str
    t: np.ndarray
    theta: np.ndarray
    tau_e: np.ndarray


def identify_knee(
    t,
    theta,
    tau_e,
    *,
    cutoff_hz: float = 5.0,
    filter_order: int = 4,
    trim_s: float = 0.5,
    filter_torque: bool = True,
    torque_offset_s: float = 0.0,
    trial=None,
    labels: Sequence[str] | None = None,
    min_trial_s: float = 1.0,
    max_condition_number: float = 100.0,
    min_excursion_rad: float = 0.05,
) -> KneeIdentification:
    """Identify ``J, B, τg`` of ``τe = J·θ̈ + B·θ̇ + τg·sin θ`` from recorded trials.

    Parameters
    ----------
    t, theta, tau_e : array-like or sequence of array-like
        Time (s), joint angle (rad) and exoskeleton torque (N·m). Either three 1-D arrays of
        equal length (one trial, or several split by ``trial``), or three sequences with
        one 1-D array per trial. Time must increase strictly within a trial; sampling
        should be uniform (the filter uses the median step).
    cutoff_hz : float
        Cut-off of the zero-phase Butterworth low-pass, Hz (paper: 5).
    filter_order : int
        Order of the Butterworth prototype (applied forward and backward, so the
        magnitude response is its square).
    trim_s : float
        Time dropped at both ends of every trial after filtering and differentiating, s:
        edge effects of the filter and of the finite differences.
    filter_torque : bool
        Filter ``tau_e`` with the same zero-phase filter as ``theta`` before the fit.
    torque_offset_s : float
        Time at which a torque sample acts relative to its timestamp, s (e.g. half the
        control period for a commanded torque held over each period). The torque is
        re-sampled at the angle's timestamps by linear interpolation.
    trial : array-like, optional
        With 1-D inputs: one trial key per sample; samples with equal keys form a trial
        (trials in order of first appearance).
    labels : sequence of str, optional
        One label per trial (e.g. the reference frequency ``"0.25 Hz"``); repeated labels
        are pooled in :attr:`KneeIdentification.rmse_by_label`. Default ``"trial <i>"``.
    min_trial_s : float
        Least time a trial must keep after trimming, s.
    max_condition_number : float
        Regressions with a larger (column-normalised) condition number are refused.
    min_excursion_rad : float
        Least peak-to-peak range of the filtered angle, over all trials, rad: below it the
        joint did not move enough for the velocity and acceleration to carry information.

    Returns
    -------
    KneeIdentification

    Raises
    ------
    DataError
        Malformed or too little data, a degenerate regression, or identified parameters
        that are not physical (J ≤ 0, B < 0, τg < 0).
    """
    if cutoff_hz <= 0:
        raise DataError(f"identify_knee: cutoff_hz must be > 0 Hz, got {cutoff_hz!r}")
    if trim_s < 0:
        raise DataError(f"identify_knee: trim_s must be >= 0 s, got {trim_s!r}")
    trials = _split_trials(t, theta, tau_e, trial, labels)

    rows, targets, times, owners, kept, angles = [], [], [], [], [], []
    for i, tr in enumerate(trials):
        dt = _sample_step(tr)
        fs = 1.0 / dt
        if cutoff_hz >= 0.5 * fs:
            raise DataError(
                f"identify_knee: trial {tr.label!r} is sampled at {fs:.4g} Hz; the cut-off "
                f"{cutoff_hz:g} Hz must be below its Nyquist frequency {0.5 * fs:.4g} Hz"
            )
        sos = signal.butter(filter_order, cutoff_hz, btype="low", fs=fs, output="sos")
        padlen = min(tr.t.size - 1, 3 * (2 * len(sos) + 1))
        theta_f = signal.sosfiltfilt(sos, tr.theta, padlen=padlen)
        tau = tr.tau_e
        if torque_offset_s != 0.0:
            tau = np.interp(tr.t, tr.t + torque_offset_s, tau)
        if filter_torque:
            tau = signal.sosfiltfilt(sos, tau, padlen=padlen)
        theta_dot = np.gradient(theta_f, tr.t)
        theta_dd = np.gradient(theta_dot, tr.t)
        keep = (tr.t >= tr.t[0] + trim_s + abs(torque_offset_s)) & (
            tr.t <= tr.t[-1] - trim_s - abs(torque_offset_s)
        )
        span = float(tr.t[keep][-1] - tr.t[keep][0]) if keep.sum() > 1 else 0.0
        if span < min_trial_s:
            raise DataError(
                f"identify_knee: trial {tr.label!r} lasts {tr.t[-1] - tr.t[0]:.3g} s; after "
                f"trimming {trim_s:g} s at each end {span:.3g} s remain, at least "
                f"{min_trial_s:g} s are needed"
            )
        rows.append(np.column_stack([theta_dd[keep], theta_dot[keep], np.sin(theta_f[keep])]))
        angles.append(theta_f[keep])
        targets.append(tau[keep])
        times.append(tr.t[keep])
        owners.append(np.full(int(keep.sum()), i))
        kept.append((tr.label, int(keep.sum()), span))

    phi = np.concatenate(rows)
    y = np.concatenate(targets)
    excursion = float(np.ptp(np.concatenate(angles)))
    if excursion < min_excursion_rad:
        raise DataError(
            f"identify_knee: degenerate regression, the joint angle spans {excursion:.3g} rad "
            f"over all trials, at least {min_excursion_rad:g} rad are needed (did the joint "
            "move?)"
        )
    scale = np.linalg.norm(phi, axis=0)
    if np.any(scale == 0):
        idle = [REGRESSORS[k] for k in np.flatnonzero(scale == 0)]
        raise DataError(
            f"identify_knee: degenerate regression, the regressor(s) {idle} are identically "
            "zero (did the joint move?)"
        )
    phi_n = phi / scale
    cond = float(np.linalg.cond(phi_n))
    if not np.isfinite(cond) or cond > max_condition_number:
        raise DataError(
            f"identify_knee: degenerate regression, condition number {cond:.3g} exceeds "
            f"{max_condition_number:.3g}: the motion does not separate inertia, damping and "
            "gravity (use several reference frequencies)"
        )
    coef_n, _, rank, _ = np.linalg.lstsq(phi_n, y, rcond=None)
    if rank < len(REGRESSORS):
        raise DataError(f"identify_knee: degenerate regression of rank {rank} < 3")
    coef = coef_n / scale
    params = _physical_params(coef)
    tau_hat = phi @ coef
    residuals = y - tau_hat
    owner = np.concatenate(owners)
    fits = tuple(
        TrialFit(label, n, span, float(np.sqrt(np.mean(residuals[owner == i] ** 2))))
        for i, (label, n, span) in enumerate(kept)
    )
    return KneeIdentification(
        params=params,
        rmse_nm=float(np.sqrt(np.mean(residuals**2))),
        residuals_nm=residuals,
        condition_number=cond,
        n_samples=int(y.size),
        trials=fits,
        t_s=np.concatenate(times),
        tau_e_nm=y,
        tau_e_hat_nm=tau_hat,
        trial_index=owner,
        cutoff_hz=float(cutoff_hz),
    )


def subtract_exoskeleton(combined: KneeParams, exoskeleton: KneeParams) -> KneeParams:
    """Limb parameters by superposition: ``limb = combined − exoskeleton``.

    Parameters
    ----------
    combined : KneeParams
        Identified with the relaxed subject attached.
    exoskeleton : KneeParams
        Identified with no person attached.

    Returns
    -------
    KneeParams
        The limb's J (kg·m²), B (N·m·s/rad), τg (N·m).

    Raises
    ------
    DataError
        If a difference is not physical (limb J ≤ 0, B < 0 or τg < 0): the combined fit
        is below the exoskeleton's, so one of the two identifications is wrong (wrong
        device profile, subject not attached, or a bad trial).
    """
    bad = []
    values = {}
    for name in _PARAMS:
        c, e = getattr(combined, name), getattr(exoskeleton, name)
        values[name] = c - e
        if values[name] < 0 or (name == "inertia" and values[name] <= 0):
            bad.append(
                f"{name} = {c:.4g} - {e:.4g} = {values[name]:.4g} {_PARAM_UNITS[name]}"
            )
    if bad:
        allowed = "inertia > 0, damping >= 0, gravity_torque >= 0"
        raise DataError(
            "limb parameters by superposition (combined - exoskeleton) are not physical: "
            + "; ".join(bad)
            + f" (allowed: {allowed}); check the device profile and that the subject was "
            "attached during the limb trials"
        )
    return KneeParams(**values)


def _physical_params(coef: np.ndarray) -> KneeParams:
    inertia, damping, gravity = (float(c) for c in coef)
    bad = []
    if inertia <= 0:
        bad.append(f"inertia = {inertia:.4g} kg*m^2 (must be > 0)")
    if damping < 0:
        bad.append(f"damping = {damping:.4g} N*m*s/rad (must be >= 0)")
    if gravity < 0:
        bad.append(f"gravity_torque = {gravity:.4g} N*m (must be >= 0)")
    if bad:
        raise DataError(
            "identify_knee: the least-squares fit is not physical: " + "; ".join(bad)
            + " (too little excitation, a torque sign error, or a person not relaxed)"
        )
    return KneeParams(inertia, damping, gravity)


def _as_1d(x, name: str, where: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1:
        raise DataError(f"identify_knee: {name} of {where} must be 1-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        n_bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise DataError(f"identify_knee: {name} of {where} has {n_bad} non-finite samples")
    return arr


def _split_trials(t, theta, tau_e, trial, labels) -> list[_Trial]:
    per_trial = isinstance(t, list | tuple) and len(t) > 0 and np.ndim(t[0]) == 1
    if per_trial:
        if trial is not None:
            raise DataError("identify_knee: give trials as sequences or via 'trial', not both")
        if not (isinstance(theta, list | tuple) and isinstance(tau_e, list | tuple)):
            raise DataError("identify_knee: t, theta and tau_e must all be sequences of trials")
        if not len(t) == len(theta) == len(tau_e):
            raise DataError(
                f"identify_knee: {len(t)} time arrays, {len(theta)} angle arrays and "
                f"{len(tau_e)} torque arrays given; they must match one per trial"
            )
        parts = list(zip(t, theta, tau_e, strict=True))
    else:
        tt = _as_1d(t, "t", "the input")
        if trial is None:
            parts = [(tt, theta, tau_e)]
        else:
            keys = np.asarray(trial)
            if keys.shape != tt.shape:
                raise DataError(
                    f"identify_knee: 'trial' has shape {keys.shape}, t has {tt.shape}"
                )
            th, tq = np.asarray(theta, dtype=float), np.asarray(tau_e, dtype=float)
            if th.shape != tt.shape or tq.shape != tt.shape:
                raise DataError(
                    f"identify_knee: t, theta, tau_e have shapes {tt.shape}, {th.shape}, "
                    f"{tq.shape}; they must be equal"
                )
            _, first = np.unique(keys, return_index=True)
            parts = []
            for k in keys[np.sort(first)]:
                sel = keys == k
                parts.append((tt[sel], th[sel], tq[sel]))
    if not parts:
        raise DataError("identify_knee: no trials given")
    if labels is None:
        labels = [f"trial {i}" for i in range(len(parts))]
    labels = [str(lab) for lab in labels]
    if len(labels) != len(parts):
        raise DataError(f"identify_knee: {len(labels)} labels for {len(parts)} trials")
    trials = []
    for label, (ti, thi, tqi) in zip(labels, parts, strict=True):
        where = f"trial {label!r}"
        ti, thi, tqi = (_as_1d(ti, "t", where), _as_1d(thi, "theta", where),
                        _as_1d(tqi, "tau_e", where))
        if not ti.shape == thi.shape == tqi.shape:
            raise DataError(
                f"identify_knee: {where} has t, theta, tau_e of lengths {ti.size}, "
                f"{thi.size}, {tqi.size}; they must be equal"
            )
        if ti.size < 8:
            raise DataError(f"identify_knee: {where} has {ti.size} samples, too few to filter")
        if np.any(np.diff(ti) <= 0):
            raise DataError(f"identify_knee: time of {where} does not increase strictly")
        trials.append(_Trial(label, ti, thi, tqi))
    return trials


def _sample_step(tr: _Trial) -> float:
    steps = np.diff(tr.t)
    dt = float(np.median(steps))
    if np.max(np.abs(steps - dt)) > 0.5 * dt:
        raise DataError(
            f"identify_knee: trial {tr.label!r} is not uniformly sampled (steps from "
            f"{steps.min():.3g} s to {steps.max():.3g} s around {dt:.3g} s): a gap or "
            "dropped samples; split the trial at the gap"
        )
    return dt
