"""Summary metrics of one session log (what ``kneeaan session --json`` prints).

The numbers come from :func:`kneeaan.report.metrics.session_metrics` (the report uses the
same functions, so a session's summary and its report agree), evaluated over the ticks
inside the trials (between ``trial-start`` and ``trial-end``) that are neither soft start
nor safe stop; counts of deadline misses, overruns, drops, faults and events are over the
whole log.

Layering: this module imports only the pure modules of the report package
(``report.metrics``, ``report.events``: arrays in, numbers out, no files or figures), which
``tests/test_architecture.py`` holds to; the report's figures and HTML sit above it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from kneeaan.control.flags import Flag
from kneeaan.report.events import ROUTINE_EVENTS, is_fault, steady_mask, trial_mask
from kneeaan.report.metrics import PHASES, session_metrics


def _percentiles(p) -> dict:
    return {"median": p.median, "q1": p.q1, "q3": p.q3, "n": p.n}


def _phase(m) -> dict:
    return {"tracking_error_rad": _percentiles(m.tracking_error), "r_h": m.r_h,
            "rms_mu_a": m.rms_mu_a, "rms_mu_s": m.rms_mu_s, "rms_cost": m.rms_cost,
            "rms_tau_e_nm": m.rms_tau_e, "rms_tau_h_hat_nm": m.rms_tau_h_hat,
            "mean_tau_e_nm": m.mean_tau_e, "braking_work_j": m.braking_work_j,
            "human_work_j": m.human_work_j}


def summarize(control: dict, events: list, *, late_threshold_s: float = 1e-3) -> dict:
    """Summary metrics of a session from its ``/control`` arrays and events.

    Parameters
    ----------
    control : dict of ndarray
        ``/control`` datasets (and ``sim_tau_h``, the simulator's true human torque, for
        the person's work; without it τ̂h is used).
    events : list of (t_s, kind, message)
    late_threshold_s : float
        Lateness above which a tick counts as a deadline miss, s.

    Returns
    -------
    dict
        ``phases`` (extension/flexion: tracking error median and quartiles in rad, R_h,
        RMS μA, μS, cost, τe and τ̂h statistics in N·m, the robot's braking work and the
        person's positive work in J), ``overall`` (same over both phases), ``deadline_misses``,
        ``overrun_ticks``, ``lateness_p99_s``, ``lateness_max_s``, ``ticks``,
        ``duration_s``, ``faults`` (events that are not routine) and ``event_counts``.
    """
    t = np.asarray(control["t"], float)
    flags = np.asarray(control["flags"], np.uint32)
    steady = steady_mask(control, events)
    out: dict = {"ticks": int(t.size), "duration_s": float(t[-1] - t[0]) if t.size > 1 else 0.0}
    if steady.any():
        metrics = session_metrics({k: np.asarray(v)[steady] for k, v in control.items()
                                   if np.asarray(v).shape[:1] == t.shape},
                                  miss_threshold_s=late_threshold_s)
        out["phases"] = {p: _phase(metrics.phases[p]) for p in PHASES}
        out["overall"] = _phase(metrics.overall)
        out["mode_occupancy"] = dict(metrics.mode_occupancy)
    else:
        out["phases"] = None
        out["overall"] = None
        out["mode_occupancy"] = None
    lateness = np.asarray(control.get("lateness", np.zeros(t.size)), float)
    out["deadline_misses"] = int(np.sum(lateness > late_threshold_s))
    out["overrun_ticks"] = int(np.count_nonzero(flags & Flag.OVERRUN))
    out["lateness_p99_s"] = float(np.percentile(lateness, 99)) if lateness.size else math.nan
    out["lateness_max_s"] = float(lateness.max()) if lateness.size else math.nan
    out["max_abs_tau_e_nm"] = float(np.nanmax(np.abs(control["tau_e"]))) if t.size else 0.0
    counts: dict[str, int] = {}
    for _, kind, _ in events:
        counts[kind] = counts.get(kind, 0) + 1
    out["event_counts"] = counts
    out["faults"] = [{"t_s": e[0], "kind": e[1], "message": e[2]} for e in events
                     if is_fault(e[1])]
    return out


def summarize_log(path: Path) -> dict:
    """:func:`summarize` of a session log file, plus its path and completeness."""
    from kneeaan.storage import read_session_log

    log = read_session_log(path)
    control = dict(log.control)
    if log.sim is not None and "tau_h" in log.sim:
        control["sim_tau_h"] = log.sim["tau_h"]
    summary = summarize(control, log.events)
    summary["log_path"] = str(path)
    summary["complete"] = log.complete
    return summary


__all__ = ["ROUTINE_EVENTS", "summarize", "summarize_log", "trial_mask"]
