"""Reference human torque for the HTE regression, by superposition aligned on the cycle.

Paper, "Human Torque Model Parameters": the MPC tracks the 0.25 Hz sinusoid closely (m = 1,
high tracking weight, no human torque in its model) in the relaxed condition R and in the
four effort conditions C ∈ {EA, ER, FA, FR}. With the realised motion nearly the same,
the exoskeleton torque differs only by what the person contributes:

    τhr = τe,R − τe,C

Trials are not simultaneous, so the subtraction is aligned by the phase of the reference
cycle: the R condition's torque is averaged over its cycles as a function of phase
(:func:`phase_average`), and each C sample subtracts from that profile at its own phase.
:func:`build_hte_dataset` turns the trials of the five conditions into the arrays the HTE
fit takes (``kneeaan.hte.fit_hte(envelope, tau_ref, fs_hz, ...)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kneeaan.errors import DataError


@dataclass(frozen=True)
class PhaseProfile:
    """A quantity averaged over cycles as a function of the cycle's phase.

    Attributes
    ----------
    bin_centers : ndarray, shape (n_bins,)
        Centre of each phase bin, in [0, 1).
    mean : ndarray, shape (n_bins,)
        Mean of the quantity in each bin (unit of the input, N·m for torque).
    count : ndarray of int, shape (n_bins,)
        Samples averaged in each bin.
    """

    bin_centers: np.ndarray
    mean: np.ndarray
    count: np.ndarray

    def __call__(self, phase) -> np.ndarray:
        """The profile at ``phase`` (in cycles, any real value; periodic linear interp.)."""
        return np.interp(np.mod(np.asarray(phase, dtype=float), 1.0), self.bin_centers,
                         self.mean, period=1.0)


def phase_average(phase, values, *, n_bins: int = 200, where: str = "phase_average"
                  ) -> PhaseProfile:
    """Average ``values`` over cycles in ``n_bins`` equal bins of the phase.

    Parameters
    ----------
    phase : array-like, shape (n,)
        Position in the reference cycle of each sample, cycles (wrapped into [0, 1)).
    values : array-like, shape (n,)
        The quantity to average (e.g. τe in N·m).
    n_bins : int
        Number of phase bins over one cycle (200 bins = 20 ms at 0.25 Hz).
    where : str
        Name of the data in error messages.

    Raises
    ------
    DataError
        Mismatched or non-finite input, or a phase bin without a sample (the data do not
        cover the whole cycle).
    """
    ph = np.asarray(phase, dtype=float)
    v = np.asarray(values, dtype=float)
    if ph.ndim != 1 or ph.shape != v.shape:
        raise DataError(f"{where}: phase {ph.shape} and values {v.shape} must be equal 1-D")
    if not (np.all(np.isfinite(ph)) and np.all(np.isfinite(v))):
        raise DataError(f"{where}: phase or values hold non-finite samples")
    if n_bins < 2:
        raise DataError(f"{where}: n_bins must be >= 2, got {n_bins}")
    idx = np.minimum((np.mod(ph, 1.0) * n_bins).astype(int), n_bins - 1)
    count = np.bincount(idx, minlength=n_bins)
    empty = np.flatnonzero(count == 0)
    if empty.size:
        raise DataError(
            f"{where}: {empty.size} of {n_bins} phase bins hold no sample (first gap at "
            f"phase {empty[0] / n_bins:.3f}); the data must cover at least one whole cycle"
        )
    mean = np.bincount(idx, weights=v, minlength=n_bins) / count
    centers = (np.arange(n_bins) + 0.5) / n_bins
    return PhaseProfile(bin_centers=centers, mean=mean, count=count)


def reference_human_torque(phase, tau_e, relaxed: PhaseProfile) -> np.ndarray:
    """``τhr = τe,R(phase) − τe,C`` per sample of an effort condition C, N·m.

    Parameters
    ----------
    phase : array-like, shape (n,)
        Phase of the reference cycle of each C sample, cycles.
    tau_e : array-like, shape (n,)
        Exoskeleton torque of the C samples, N·m.
    relaxed : PhaseProfile
        The R condition's τe averaged over its cycles (:func:`phase_average`).

    Returns
    -------
    ndarray, shape (n,)
        The reference human torque, N·m (positive = extension).
    """
    ph = np.asarray(phase, dtype=float)
    tau = np.asarray(tau_e, dtype=float)
    if ph.ndim != 1 or ph.shape != tau.shape:
        raise DataError(f"reference_human_torque: phase {ph.shape} and tau_e {tau.shape} "
                        "must be equal 1-D")
    return relaxed(ph) - tau


@dataclass(frozen=True)
class HteTrial:
    """One HTE calibration trial (a segment of the session log).

    Attributes
    ----------
    condition : str
        Involvement condition (``R``, ``EA``, ``ER``, ``FA``, ``FR``).
    phase : ndarray, shape (n,)
        Phase of the reference cycle per control tick, cycles.
    tau_e : ndarray, shape (n,)
        Exoskeleton torque per tick, N·m.
    envelope : ndarray, shape (n, 2)
        EMG envelope per tick at the control rate, mV (extensor, flexor).
    label : str
        Name of the trial in messages (e.g. the segment label of the log).
    """

    condition: str
    phase: np.ndarray = field(repr=False)
    tau_e: np.ndarray = field(repr=False)
    envelope: np.ndarray = field(repr=False)
    label: str = ""


@dataclass(frozen=True)
class HteDataset:
    """The arrays of an HTE regression, trials concatenated in input order.

    Attributes
    ----------
    envelope : ndarray, shape (n, 2)
        EMG envelope, mV.
    tau_ref : ndarray, shape (n,)
        Reference human torque τhr, N·m.
    condition : ndarray of str, shape (n,)
        Condition of each sample.
    trial_index : ndarray of int, shape (n,)
        Index into ``trial_labels`` of each sample.
    phase : ndarray, shape (n,)
        Phase of the reference cycle, cycles.
    trial_labels : tuple of str
        One label per trial included.
    relaxed : PhaseProfile
        The phase-averaged R torque the reference was taken against.
    """

    envelope: np.ndarray = field(repr=False)
    tau_ref: np.ndarray = field(repr=False)
    condition: np.ndarray = field(repr=False)
    trial_index: np.ndarray = field(repr=False)
    phase: np.ndarray = field(repr=False)
    trial_labels: tuple[str, ...]
    relaxed: PhaseProfile = field(repr=False)

    @property
    def n_samples(self) -> int:
        """Samples in the dataset."""
        return int(self.tau_ref.size)

    @property
    def segment_starts(self) -> np.ndarray:
        """Index of the first sample of every trial (trials are contiguous)."""
        return np.flatnonzero(np.r_[True, np.diff(self.trial_index) != 0])

    @property
    def tau_ref_range_nm(self) -> float:
        """``max(τhr) − min(τhr)``, N·m (the paper's NRMSE denominator)."""
        return float(np.ptp(self.tau_ref)) if self.tau_ref.size else 0.0


def build_hte_dataset(
    trials: Sequence[HteTrial],
    *,
    relaxed_condition: str = "R",
    include_relaxed: bool = True,
    n_bins: int = 200,
) -> HteDataset:
    """Reference human torque for every trial, ready for ``kneeaan.hte.fit_hte``.

    Parameters
    ----------
    trials : sequence of HteTrial
        The HTE calibration trials; at least one in ``relaxed_condition`` (the baseline)
        and one other.
    relaxed_condition : str
        The condition with no human torque.
    include_relaxed : bool
        Keep the relaxed trials in the dataset (their τhr is the cycle-to-cycle deviation
        from their own mean, ≈ 0; the paper counts all five conditions in its n).
    n_bins : int
        Phase bins of the relaxed profile.

    Returns
    -------
    HteDataset

    Raises
    ------
    DataError
        No relaxed trial, no effort trial, mismatched arrays, or relaxed trials that do
        not cover the whole cycle.
    """
    checked = [_check_trial(i, tr) for i, tr in enumerate(trials)]
    relaxed = [tr for tr in checked if tr.condition == relaxed_condition]
    effort = [tr for tr in checked if tr.condition != relaxed_condition]
    if not relaxed:
        found = sorted({tr.condition for tr in checked})
        raise DataError(
            f"build_hte_dataset: no trial in the relaxed condition {relaxed_condition!r} "
            f"(the baseline of tau_hr = tau_e,R - tau_e,C); conditions given: {found}"
        )
    if not effort:
        raise DataError("build_hte_dataset: no trial in an effort condition (EA, ER, FA, FR)")
    profile = phase_average(
        np.concatenate([tr.phase for tr in relaxed]),
        np.concatenate([tr.tau_e for tr in relaxed]),
        n_bins=n_bins,
        where=f"relaxed ({relaxed_condition}) trials",
    )
    used = [tr for tr in checked if include_relaxed or tr.condition != relaxed_condition]
    return HteDataset(
        envelope=np.concatenate([tr.envelope for tr in used]),
        tau_ref=np.concatenate([reference_human_torque(tr.phase, tr.tau_e, profile)
                                for tr in used]),
        condition=np.concatenate([np.full(tr.tau_e.size, tr.condition) for tr in used]),
        trial_index=np.concatenate([np.full(tr.tau_e.size, i) for i, tr in enumerate(used)]),
        phase=np.concatenate([tr.phase for tr in used]),
        trial_labels=tuple(tr.label for tr in used),
        relaxed=profile,
    )


def _check_trial(i: int, tr: HteTrial) -> HteTrial:
    label = tr.label or f"trial {i} ({tr.condition})"
    phase = np.asarray(tr.phase, dtype=float)
    tau = np.asarray(tr.tau_e, dtype=float)
    env = np.asarray(tr.envelope, dtype=float)
    if phase.ndim != 1 or tau.shape != phase.shape or env.shape != (phase.size, 2):
        raise DataError(
            f"build_hte_dataset: {label}: phase {phase.shape}, tau_e {tau.shape} and "
            f"envelope {env.shape} must be (n,), (n,) and (n, 2)"
        )
    if phase.size == 0:
        raise DataError(f"build_hte_dataset: {label} holds no sample")
    for name, arr in (("phase", phase), ("tau_e", tau), ("envelope", env)):
        if not np.all(np.isfinite(arr)):
            raise DataError(f"build_hte_dataset: {label}: {name} has non-finite samples")
    return HteTrial(condition=str(tr.condition), phase=phase, tau_e=tau, envelope=env,
                    label=label)
