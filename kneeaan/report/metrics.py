"""Evaluation metrics of the paper, as pure functions of logged arrays.

Movement phases follow DESIGN §1: the extension phase is where θ̇r > 0 and the flexion phase
where θ̇r < 0, for any reference shape (:func:`movement_phase_masks`; a halted tick keeps
the phase it halted in, a hold belongs to neither); cycles are told by the reference's own
cycle position ``ref_phase`` ∈ [0, 1) so that halting does not shift them.

- tracking error ``e = θ − θr`` (rad; negative while lagging during extension);
- human torque ratio ``R_h = RMS(τ̂h) / (RMS(τ̂h) + RMS(τe))`` (paper eq. 14);
- RMS of μA, μS and of the MPC cost; mode occupancy; deadline misses;
- the robot's braking work ``∫min(0, τe·θ̇)dt`` and the person's positive work
  ``∫max(0, τh·θ̇)dt`` (J; τh the simulator's true torque when the log has it, else τ̂h).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from kneeaan.errors import DataError

PHASES = ("extension", "flexion")


def rms(x) -> float:
    """Root mean square of the finite entries of ``x`` (NaN when none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def human_torque_ratio(tau_h_hat, tau_e) -> float:
    """Human torque ratio R_h (1) of the paper: RMS(τ̂h) / (RMS(τ̂h) + RMS(τe)).

    Parameters
    ----------
    tau_h_hat, tau_e : array-like
        Estimated human torque and exoskeleton torque over the same samples, N·m.
    """
    h, e = rms(tau_h_hat), rms(tau_e)
    if not (math.isfinite(h) and math.isfinite(e)) or h + e == 0:
        return math.nan
    return h / (h + e)


@dataclass(frozen=True)
class Percentiles:
    """Distribution summary of a signal (same unit as the signal)."""

    median: float
    q1: float
    q3: float
    p5: float
    p95: float
    n: int

    @classmethod
    def of(cls, x) -> Percentiles:
        """Summarise the finite entries of ``x``."""
        x = np.asarray(x, dtype=float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return cls(*(math.nan,) * 5, n=0)
        p5, q1, med, q3, p95 = np.percentile(x, [5, 25, 50, 75, 95])
        return cls(float(med), float(q1), float(q3), float(p5), float(p95), int(x.size))


def phase_masks(ref_phase) -> dict[str, np.ndarray]:
    """Boolean masks of the extension (phase < 0.5) and flexion (≥ 0.5) samples."""
    phase = np.asarray(ref_phase, dtype=float)
    finite = np.isfinite(phase)
    return {
        "extension": finite & (phase < 0.5),
        "flexion": finite & (phase >= 0.5),
    }


def movement_phase_masks(control: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Extension (θ̇r > 0) and flexion (θ̇r < 0) samples of a session, for any reference shape.

    A halted tick (``flags`` has ``HALTED``, θ̇r = 0) keeps the phase it halted in; a hold of
    the reference (θ̇r = 0, not halted, e.g. at the ends of a minimum-jerk cycle) belongs to
    neither. Logs without ``theta_dot_ref`` fall back to :func:`phase_masks` of
    ``ref_phase`` (the sine's halves).
    """
    if "theta_dot_ref" not in control:
        return phase_masks(control["ref_phase"])
    from kneeaan.control.flags import Flag

    velocity = np.asarray(control["theta_dot_ref"], dtype=float)
    # |θ̇r| below 1e-9 rad/s (a turning point sampled exactly, a hold) is no movement
    moving = np.isfinite(velocity) & (np.abs(velocity) > 1e-9)
    sign = np.where(moving, np.sign(velocity), 0.0)
    if "flags" in control:
        halted = (np.asarray(control["flags"]).astype(np.int64) & int(Flag.HALTED)) != 0
        known = ~halted & (sign != 0)
        last = np.maximum.accumulate(np.where(known, np.arange(sign.size), -1))
        carried = np.where(last >= 0, sign[np.maximum(last, 0)], 0.0)
        sign = np.where(halted, carried, sign)
    return {"extension": sign > 0, "flexion": sign < 0}


def cycle_index(ref_phase) -> np.ndarray:
    """Cycle number (0, 1, ...) of every sample: it increments where the phase wraps."""
    phase = np.asarray(ref_phase, dtype=float)
    if phase.size == 0:
        return np.zeros(0, dtype=int)
    wraps = np.diff(phase, prepend=phase[0]) < -0.5
    return np.cumsum(wraps)


@dataclass(frozen=True)
class PhaseMetrics:
    """Metrics over the samples of one movement phase (or of the whole session).

    Attributes
    ----------
    tracking_error : Percentiles
        θ − θr, rad.
    abs_error_rms : float
        RMS tracking error, rad.
    r_h : float
        Human torque ratio, 1.
    rms_mu_a, rms_mu_s, rms_mode_weight, rms_cost : float
        RMS of the FLA likelihoods, mode weight (1) and MPC cost (1).
    mean_tau_e, rms_tau_e, rms_tau_h_hat : float
        Exoskeleton / estimated human torque statistics, N·m.
    braking_work_j : float
        The robot's braking work ``∫min(0, τe·θ̇)dt`` over the samples, J (≤ 0; NaN without
        θ̇ in the log). It includes lowering the leg against gravity.
    human_work_j : float
        The person's positive work ``∫max(0, τh·θ̇)dt``, J, τh the simulator's truth
        (``sim_tau_h``) where the log has it, else τ̂h (NaN without θ̇).
    """

    tracking_error: Percentiles
    abs_error_rms: float
    r_h: float
    rms_mu_a: float
    rms_mu_s: float
    rms_mode_weight: float
    rms_cost: float
    mean_tau_e: float
    rms_tau_e: float
    rms_tau_h_hat: float
    braking_work_j: float = math.nan
    human_work_j: float = math.nan


def tick_period(t) -> float:
    """The median period of the time stamps ``t`` (s; NaN with fewer than two)."""
    t = np.asarray(t, dtype=float)
    return float(np.median(np.diff(t))) if t.size > 1 else math.nan


def work_terms(control: dict[str, np.ndarray], mask: np.ndarray,
               period_s: float) -> tuple[float, float]:
    """``(braking_work_j, human_work_j)`` over the samples of ``mask`` (see PhaseMetrics).

    Parameters
    ----------
    control : dict of ndarray
        ``tau_e``, ``theta_dot``, ``tau_h_hat`` and optionally ``sim_tau_h``.
    mask : ndarray of bool
    period_s : float
        Sample period, s.
    """
    if "theta_dot" not in control or not math.isfinite(period_s):
        return math.nan, math.nan
    theta_dot = np.nan_to_num(np.asarray(control["theta_dot"], dtype=float)[mask])
    tau_e = np.nan_to_num(np.asarray(control["tau_e"], dtype=float)[mask])
    tau_h = np.asarray(control.get("sim_tau_h", control["tau_h_hat"]), dtype=float)[mask]
    if not np.isfinite(tau_h).any():
        tau_h = np.asarray(control["tau_h_hat"], dtype=float)[mask]
    tau_h = np.nan_to_num(tau_h)
    braking = float(np.sum(np.minimum(0.0, tau_e * theta_dot)) * period_s)
    human = float(np.sum(np.maximum(0.0, tau_h * theta_dot)) * period_s)
    return braking, human


def braking_share(braking_work_j: float, human_positive_work_j: float) -> float:
    """The robot's braking work as a share of the person's positive work, 1 (NaN when the
    person did no positive work): ``−braking_work_j / human_positive_work_j``, both J."""
    if not human_positive_work_j > 0:
        return math.nan
    return -braking_work_j / human_positive_work_j


def phase_metrics(control: dict[str, np.ndarray], mask: np.ndarray,
                  period_s: float | None = None) -> PhaseMetrics:
    """Compute ``PhaseMetrics`` over the samples selected by ``mask`` (``period_s``: the
    sample period for the work terms, s; default the median period of ``control["t"]``)."""
    err = control["theta"][mask] - control["theta_ref"][mask]
    tau_e = control["tau_e"][mask]
    tau_h_hat = control["tau_h_hat"][mask]
    mean_tau_e = float(np.nanmean(tau_e)) if np.isfinite(tau_e).any() else math.nan
    if period_s is None:
        period_s = tick_period(control["t"])
    braking, human = work_terms(control, mask, period_s)
    return PhaseMetrics(
        tracking_error=Percentiles.of(err),
        abs_error_rms=rms(err),
        r_h=human_torque_ratio(tau_h_hat, tau_e),
        rms_mu_a=rms(control["mu_a"][mask]),
        rms_mu_s=rms(control["mu_s"][mask]),
        rms_mode_weight=rms(control["mode_weight"][mask]),
        rms_cost=rms(control["cost"][mask]),
        mean_tau_e=mean_tau_e,
        rms_tau_e=rms(tau_e),
        rms_tau_h_hat=rms(tau_h_hat),
        braking_work_j=braking,
        human_work_j=human,
    )


def mode_occupancy(mu_a, mu_s) -> dict[str, float]:
    """Fraction of ticks dominated by each mode: the largest of 1 − μA − μS, μA and μS.

    NaN for every mode when no tick has a finite μA or μS (a controller without the FLA,
    e.g. ``pd``: its ticks are in no assistance mode, not in passive mode).
    """
    mu_a = np.asarray(mu_a, dtype=float)
    mu_s = np.asarray(mu_s, dtype=float)
    without_fla = not (np.isfinite(mu_a).any() or np.isfinite(mu_s).any())
    mu_a, mu_s = np.nan_to_num(mu_a), np.nan_to_num(mu_s)
    if mu_a.size == 0 or without_fla:
        return {"passive": math.nan, "active_assist": math.nan, "safety": math.nan}
    passive = np.clip(1.0 - mu_a - mu_s, 0.0, 1.0)
    winner = np.argmax(np.stack([passive, mu_a, mu_s]), axis=0)
    n = winner.size
    return {
        "passive": float(np.sum(winner == 0) / n),
        "active_assist": float(np.sum(winner == 1) / n),
        "safety": float(np.sum(winner == 2) / n),
    }


@dataclass(frozen=True)
class SessionMetrics:
    """Everything the report and ``session --json`` say about one session log."""

    duration_s: float
    n_ticks: int
    overall: PhaseMetrics
    phases: dict[str, PhaseMetrics]
    cycles: list[dict[str, PhaseMetrics]]
    mode_occupancy: dict[str, float]
    deadline_misses: int
    lateness_p99_s: float
    lateness_max_s: float

    def as_dict(self) -> dict:
        """Plain nested dict (JSON-ready apart from NaN → None, done by the caller)."""
        return asdict(self)


REQUIRED = ("t", "theta", "theta_ref", "tau_e", "tau_h_hat", "mu_a", "mu_s",
            "mode_weight", "cost", "ref_phase")
#: Datasets used when present (the work terms).
OPTIONAL = ("theta_dot", "sim_tau_h")


def session_metrics(
    control: dict[str, np.ndarray],
    *,
    miss_threshold_s: float = 1e-3,
    skip_s: float = 0.0,
) -> SessionMetrics:
    """Evaluate one session.

    Parameters
    ----------
    control : dict of ndarray
        The ``/control`` datasets of a session log (see DESIGN §9).
    miss_threshold_s : float
        A tick counts as a deadline miss when its lateness exceeds this, s.
    skip_s : float
        Leading time excluded from the metrics (e.g. soft start), s.

    Raises
    ------
    DataError
        If a required dataset is missing or the arrays differ in length.
    """
    missing = [k for k in REQUIRED if k not in control]
    if missing:
        raise DataError(f"session log lacks /control datasets: {', '.join(missing)}")
    n = len(control["t"])
    if any(len(control[k]) != n for k in REQUIRED):
        raise DataError("session log /control datasets differ in length")
    t = np.asarray(control["t"], dtype=float)
    keep = t >= (t[0] + skip_s if n else 0.0)
    ctl = {k: np.asarray(control[k])[keep] for k in REQUIRED + OPTIONAL
           if k in control and len(control[k]) == n}
    period = tick_period(t)
    masks = movement_phase_masks({k: np.asarray(control[k])[keep] for k in
                                  ("theta_dot_ref", "flags", "ref_phase") if k in control})
    cycles_idx = cycle_index(ctl["ref_phase"])
    cycles = []
    for c in np.unique(cycles_idx):
        in_cycle = cycles_idx == c
        cycles.append({p: phase_metrics(ctl, in_cycle & masks[p], period) for p in PHASES})
    lateness = np.asarray(control.get("lateness", np.zeros(n)), dtype=float)
    finite_late = lateness[np.isfinite(lateness)]
    return SessionMetrics(
        duration_s=float(t[-1] - t[0]) if n > 1 else 0.0,
        n_ticks=n,
        overall=phase_metrics(ctl, np.ones(int(keep.sum()), dtype=bool), period),
        phases={p: phase_metrics(ctl, masks[p], period) for p in PHASES},
        cycles=cycles,
        mode_occupancy=mode_occupancy(ctl["mu_a"], ctl["mu_s"]),
        deadline_misses=int(np.sum(finite_late > miss_threshold_s)),
        lateness_p99_s=float(np.percentile(finite_late, 99)) if finite_late.size else math.nan,
        lateness_max_s=float(finite_late.max()) if finite_late.size else math.nan,
    )
