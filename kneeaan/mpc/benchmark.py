"""Closed-loop benchmark of the MPC (``benchmarks/mpc.py``, ``kneeaan bench mpc``).

A plant made from ``kneeaan.model.rk4_step`` (4 RK4 substeps per 2 ms tick) with the
device's velocity estimate (differentiation + first-order 5 Hz low-pass, DESIGN §1.6) runs
the paper's sinusoid under the MPC; the time of every ``MpcSolver.step`` call is measured
around the Python call, with the horizon's parameters written into the solver's parameter
buffers beforehand, as the control law does. The first solution is converged before the
loop (DESIGN §5), so every timed tick is warm-started; by default the garbage collector is
off during the loop, as in the controller process (DESIGN §4: no garbage collection in
steady state). At evenly spaced ticks the instance and the MPC's plan are recorded; after
the loop (so that IPOPT does not disturb the timed ticks' caches) each is solved to
convergence with IPOPT: the relative sub-optimality of the MPC's plan and IPOPT's own solve time.

With ``phases=True`` a tick is run as the control law runs it: ``MpcSolver.prepare`` (the
part of the step before the measurement), ``solve(prepared=True)`` (the feedback, the
tick's latency) and ``result`` (the outputs), each timed; the step's time is their sum.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from scipy import signal

from kneeaan.model import KneeParams, rk4_step
from kneeaan.mpc.reference import ReferenceSolver
from kneeaan.mpc.settings import MpcSettings
from kneeaan.mpc.solver import MpcSolver
from kneeaan.trajectory import SinusoidReference

#: The paper's S1 relaxed: exoskeleton + limb (Tables of the paper).
PAPER_S1_COMBINED = KneeParams(0.0377, 0.0207, 1.7536) + KneeParams(0.4315, 0.1676, 14.256)


class VelocityFilter:
    """Velocity by differentiating θ and a first-order Butterworth low-pass (scipy)."""

    def __init__(self, cutoff_hz: float, rate_hz: float, theta0: float) -> None:
        self._b, self._a = signal.butter(1, cutoff_hz, fs=rate_hz)
        self._zi = signal.lfilter_zi(self._b, self._a) * 0.0
        self._dt = 1.0 / rate_hz
        self._last = theta0

    def update(self, theta: float) -> float:
        raw = (theta - self._last) / self._dt
        self._last = theta
        out, self._zi = signal.lfilter(self._b, self._a, [raw], zi=self._zi)
        return float(out[0])


class ClosedLoopBenchmark(NamedTuple):
    """Numbers of one closed-loop run (times in µs, angles in rad)."""

    qp_solver: str
    intervals: int
    ticks: int
    solve_us: np.ndarray
    rms_error_rad: float
    max_abs_tau_nm: float
    theta_range_rad: tuple[float, float]
    theta_dot_range_rad_s: tuple[float, float]
    failures: int
    soft_solves: int
    gc_disabled: bool
    suboptimality: np.ndarray
    ipopt_us: np.ndarray
    #: with ``phases``: the time of ``solve`` alone, the feedback (µs; else empty)
    feedback_us: np.ndarray

    def summary(self) -> dict:
        """Plain dict of the headline numbers (for ``--json`` and the printed table)."""
        def stats(us):
            return {"min": float(np.min(us)), "median": float(np.median(us)),
                    "p99": float(np.percentile(us, 99)), "max": float(np.max(us))}
        phases = {"feedback_us": stats(self.feedback_us)} if self.feedback_us.size else {}
        return {
            "qp_solver": self.qp_solver,
            "intervals": self.intervals,
            "ticks": self.ticks,
            "solve_us": stats(self.solve_us),
            **phases,
            "rms_tracking_error_rad": self.rms_error_rad,
            "max_abs_tau_nm": self.max_abs_tau_nm,
            "theta_range_rad": list(self.theta_range_rad),
            "theta_dot_range_rad_s": list(self.theta_dot_range_rad_s),
            "failures": self.failures,
            "soft_qp_solves": self.soft_solves,
            "gc_disabled": self.gc_disabled,
            "suboptimality_max": float(np.max(self.suboptimality)),
            "suboptimality_median": float(np.median(self.suboptimality)),
            "ipopt_us": stats(self.ipopt_us),
        }


def run_closed_loop(settings: MpcSettings, params: KneeParams = PAPER_S1_COMBINED, *,
                    ticks: int = 10_000, compare_every: int = 500,
                    cache_dir=None, velocity_cutoff_hz: float = 5.0,
                    progress: Callable[[int], None] | None = None,
                    disable_gc: bool = True,
                    on_phase: Callable[[str], None] | None = None,
                    on_compile: Callable[[float], None] | None = None,
                    phases: bool = False) -> ClosedLoopBenchmark:
    """Run the paper's sinusoid under the MPC for ``ticks`` ticks (m = 1, no human).

    Parameters
    ----------
    settings : MpcSettings
        The MPC; ``settings.tick_s`` is the control period.
    params : KneeParams
        Plant and model parameters (default: paper-S1 relaxed, exoskeleton + limb).
    ticks : int
        Closed-loop ticks to time.
    compare_every : int
        Every this many ticks (after a 50-tick warm-up) the instance is re-solved with IPOPT.
    progress : callable, optional
        Called with the number of ticks done, every 500 ticks.
    on_phase : callable, optional
        Called with ``"build"``, ``"loop"`` and ``"ipopt"`` as each phase starts.
    on_compile : callable, optional
        ``on_compile(estimate_s)`` when the MPC is compiled (``MpcSolver.build``).
    disable_gc : bool
        Run the loop with the garbage collector off (collected once before), as the
        controller process does; it is restored afterwards.
    phases : bool
        Run each tick as prepare, feedback and result (the control law's order; see the
        module docstring), timing the feedback apart.
    """
    phase = on_phase if on_phase is not None else (lambda name: None)
    phase("build")
    solver = MpcSolver.build(settings, params, cache_dir=cache_dir, on_compile=on_compile)
    reference_solver = ReferenceSolver(settings, params)
    reference = SinusoidReference()
    n, dt, tick = settings.intervals, settings.dt_s, settings.tick_s
    offsets = np.arange(n + 1) * dt
    tau_h = np.zeros(n)
    mode_weight = np.ones(n)
    x = np.array([reference.theta(0.0), 0.0])
    velocity = VelocityFilter(velocity_cutoff_hz, 1.0 / tick, float(x[0]))
    theta_meas, theta_dot_meas = float(x[0]), 0.0
    solve_us = np.empty(ticks)
    feedback_us = np.empty(ticks if phases else 0)
    errors = np.empty(ticks)
    thetas = np.empty(ticks)
    theta_dots = np.empty(ticks)
    taus = np.empty(ticks)
    compared = []  # (instance, plan) at the comparison ticks
    failures = 0
    perf = time.perf_counter_ns
    gc_was_enabled = gc.isenabled()
    phase("loop")
    solver.step(theta_meas, theta_dot_meas, reference.theta(offsets), tau_h, mode_weight,
                shift=False)  # converged before the loop starts
    # the parameters go where the solver reads them, outside the timed call, as the
    # control law's kernels write them (MpcSolver.parameter_buffers)
    theta_ref_in, tau_h_in, mode_weight_in = solver.parameter_buffers
    tau_h_in[:] = tau_h
    mode_weight_in[:] = mode_weight
    if disable_gc:
        gc.collect()
        gc.disable()
    try:
        for i in range(ticks):
            t = i * tick
            theta_ref = reference.theta(t + offsets)
            theta_ref_in[:] = theta_ref
            t0 = perf()
            if phases:
                solver.prepare()
                t1 = perf()
                solver.solve(theta_meas, theta_dot_meas, theta_ref_in, tau_h_in,
                             mode_weight_in, prepared=True)
                feedback_us[i] = (perf() - t1) * 1e-3
                result = solver.result()
            else:
                result = solver.step(theta_meas, theta_dot_meas, theta_ref_in, tau_h_in,
                                     mode_weight_in)
            solve_us[i] = (perf() - t0) * 1e-3
            if not result.ok:
                failures += 1
                tau_e = result.planned_torque(result.plan_age_s)
            else:
                tau_e = result.tau_e
            if i >= 50 and (i - 50) % compare_every == 0:
                compared.append(((theta_meas, theta_dot_meas, theta_ref, tau_h, mode_weight),
                                 result.u_plan))
            errors[i] = x[0] - theta_ref[0]
            thetas[i], theta_dots[i], taus[i] = x[0], x[1], tau_e
            x = rk4_step(x, tau_e, 0.0, params, tick, 4)
            theta_meas = float(x[0])
            theta_dot_meas = velocity.update(theta_meas)
            if progress is not None and (i + 1) % 500 == 0:
                progress(i + 1)
    finally:
        if gc_was_enabled:
            gc.enable()
    phase("ipopt")
    subopt, ipopt_us = [], []
    for instance, u_plan in compared:
        ref = reference_solver.solve(*instance)
        mine = reference_solver.objective_of_plan(u_plan, *instance)
        subopt.append((mine - ref.objective) / max(abs(ref.objective), 1e-12))
        ipopt_us.append(ref.solve_time_s * 1e6)
    return ClosedLoopBenchmark(
        settings.hard_qp_solver, n, ticks, solve_us, float(np.sqrt(np.mean(errors**2))),
        float(np.max(np.abs(taus))),
        (float(thetas.min()), float(thetas.max())),
        (float(theta_dots.min()), float(theta_dots.max())), failures, solver.soft_solves,
        disable_gc, np.array(subopt), np.array(ipopt_us), feedback_us)
