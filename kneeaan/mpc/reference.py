"""The same discretised problem solved to convergence with IPOPT (the tests' truth).

Used by the tests and ``benchmarks/mpc.py`` to measure the compiled solver's
sub-optimality; IPOPT's own solve times are the naive baseline.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import casadi as ca
import numpy as np

from kneeaan.model import KneeParams, rk4_step
from kneeaan.mpc.ocp import (
    STAGE,
    OcpStructure,
    build_ocp,
    constants_vector,
    initial_guess,
    param_layout,
    split_primal,
)
from kneeaan.mpc.settings import MpcSettings


class ReferenceSolution(NamedTuple):
    """A converged IPOPT solution: first move, plan, costs, timing."""

    tau_e: float
    u_plan: np.ndarray
    predicted_theta: np.ndarray
    predicted_theta_dot: np.ndarray
    cost: float  #: the paper's cost, unscaled
    objective: float  #: full objective (with slack penalties), unscaled (× w_theta)
    success: bool
    iterations: int
    solve_time_s: float


class ReferenceSolver:
    """IPOPT on the NLP of ``kneeaan.mpc.ocp`` (exact Hessian, tight tolerances)."""

    def __init__(self, settings: MpcSettings, params: KneeParams, *, tol: float = 1e-12):
        self.settings = settings
        self.params = params
        self.structure = OcpStructure.from_settings(settings)
        self._ocp = build_ocp(self.structure)
        self._layout = param_layout(settings.intervals)
        self._constants = constants_vector(settings, params)
        opts = {"ipopt.tol": tol, "ipopt.acceptable_tol": tol, "ipopt.print_level": 0,
                "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 500,
                "ipopt.bound_relax_factor": 0.0}
        self._nlp = ca.nlpsol("reference", "ipopt", self._ocp.nlp(), opts)
        self._bounds = self._ocp.bounds_function()
        self._objective = ca.Function("objective", [self._ocp.w, self._ocp.p],
                                      [self._ocp.f, self._ocp.paper_cost])

    def parameters(self, theta, theta_dot, theta_ref, tau_h_hat, mode_weight) -> np.ndarray:
        """The parameter vector ``p`` of one instance."""
        p = np.zeros(self.structure.n_p)
        lay = self._layout
        p[0], p[1] = theta, theta_dot
        p[lay.theta_ref] = theta_ref
        p[lay.tau_h_hat] = tau_h_hat
        p[lay.mode_weight] = mode_weight
        p[lay.constants] = self._constants
        return p

    def solve(self, theta: float, theta_dot: float, theta_ref: np.ndarray,
              tau_h_hat: np.ndarray, mode_weight: np.ndarray, *,
              w0: np.ndarray | None = None) -> ReferenceSolution:
        """Solve one instance (arguments as ``MpcSolver.step``); ``w0`` warm-starts IPOPT."""
        p = self.parameters(theta, theta_dot, theta_ref, tau_h_hat, mode_weight)
        lbw, ubw, lbg, ubg = self._bounds(p)
        if w0 is None:
            w0 = initial_guess(self.structure, theta, theta_dot, self.params, self.settings)
        t0 = time.perf_counter()
        sol = self._nlp(x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
        elapsed = time.perf_counter() - t0
        stats = self._nlp.stats()
        w = np.asarray(sol["x"]).ravel()
        theta_k, theta_dot_k, u = split_primal(w, self.settings.intervals)
        f, cost = self._objective(w, p)
        return ReferenceSolution(
            float(u[0]), u.copy(), theta_k.copy(), theta_dot_k.copy(), float(cost),
            float(f) * self.settings.w_theta, bool(stats["success"]),
            int(stats["iter_count"]), elapsed)

    def objective_of_plan(self, u_plan: np.ndarray, theta: float, theta_dot: float,
                          theta_ref: np.ndarray, tau_h_hat: np.ndarray,
                          mode_weight: np.ndarray) -> float:
        """Unscaled objective of applying ``u_plan`` (N,) from the measured state.

        The states are simulated with the model (so a plan that is not dynamically
        consistent is charged for what it really does), the slacks set to the bound
        violations: this is the objective of the plan as a function of the inputs alone,
        whose minimum is the reference's ``objective``.
        """
        s = self.settings
        n = s.intervals
        tau_h = np.asarray(tau_h_hat, dtype=float) if s.human_torque_in_model \
            else np.zeros(n)
        u = np.clip(np.asarray(u_plan, dtype=float), *s.tau_bounds)
        w = np.zeros(self.structure.n_w)
        x = np.array([theta, theta_dot], dtype=float)
        lo = np.array([s.theta_bounds[0], s.theta_dot_bounds[0]])
        hi = np.array([s.theta_bounds[1], s.theta_dot_bounds[1]])
        for k in range(n):
            w[STAGE * k: STAGE * k + 2] = x
            w[STAGE * k + 2] = u[k]
            x = rk4_step(x, u[k], tau_h[k], self.params, s.dt_s, s.rk4_steps)
            w[STAGE * k + 3: STAGE * k + 5] = np.maximum(0.0, np.maximum(lo - x, x - hi))
        w[STAGE * n: STAGE * n + 2] = x
        p = self.parameters(theta, theta_dot, theta_ref, tau_h_hat, mode_weight)
        f, _ = self._objective(w, p)
        return float(f) * s.w_theta


def reference_solve(settings: MpcSettings, params: KneeParams, theta: float,
                    theta_dot: float, theta_ref: np.ndarray, tau_h_hat: np.ndarray,
                    mode_weight: np.ndarray) -> ReferenceSolution:
    """One converged IPOPT solve (builds the solver; reuse ``ReferenceSolver`` for many)."""
    return ReferenceSolver(settings, params).solve(theta, theta_dot, theta_ref, tau_h_hat,
                                                   mode_weight)
