"""The MPC's optimal control problem, described apart from any solver (DESIGN §5).

Multiple shooting over the horizon: N intervals of ``dt = horizon_s / N``, each integrated
with ``rk4_steps`` RK4 steps of ``kneeaan.model`` (the model equation with the sign fix of
DESIGN §1.1), the control held over each interval, parameters θr, τ̂h and m per interval.

Decision vector ``w`` (length ``5N + 2``), stage by stage::

    [θ_0, θ̇_0, u_0, sθ_1, sθ̇_1,  θ_1, θ̇_1, u_1, sθ_2, sθ̇_2,  ...,  θ_N, θ̇_N]

``s`` are the slacks of the soft state bounds at the interval ends k = 1..N (exact L1
penalty: with a resisting human plus gravity beyond the torque limit, hard state bounds
make the problem infeasible). Input bounds are hard. Constraints ``g`` per interval k: the
two continuity conditions ``F(x_k, u_k) − x_{k+1} = 0``, then ``θ + sθ ≥ θmin``,
``θ − sθ ≤ θmax``, ``θ̇ + sθ̇ ≥ θ̇min``, ``θ̇ − sθ̇ ≤ θ̇max`` for x_{k+1}.

Parameter vector ``p`` (``PARAM_*`` offsets below): the measured state, θr (N+1), τ̂h (N),
m (N), then the constants (model, weights, bounds) so that one compiled solver serves every
subject and weight choice of the same structure.

The objective is divided by ``w_theta`` (DESIGN §5: with the raw cost, qrqp reports success
with bounds violated). Its Gauss–Newton Hessian is exact for the quadratic tracking terms
and is assembled as a full symmetric matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from kneeaan.model import KneeParams, rk4_step
from kneeaan.mpc.settings import MpcSettings

#: Entries per stage of ``w`` (θ, θ̇, u, sθ, sθ̇) and of ``g`` per interval.
STAGE = 5
G_STAGE = 6
#: Names of the constants at the end of ``p``, in order.
CONSTANTS = (
    "inertia", "damping", "gravity_torque", "dt_s", "w_theta", "w_tau", "terminal_weight",
    "slack_penalty", "theta_min", "theta_max", "theta_dot_min", "theta_dot_max",
    "tau_min", "tau_max", "shift_fraction", "tracking_decades", "human_torque_exponent",
)
#: Small quadratic slack weight (scaled units) keeping the QP strictly convex in the slacks.
SLACK_QUADRATIC = 1e-2


class _SymbolicParams(NamedTuple):
    """Duck-typed ``KneeParams`` with casadi symbols, for ``kneeaan.model`` functions."""

    inertia: ca.SX
    damping: ca.SX
    gravity_torque: ca.SX


@dataclass(frozen=True)
class OcpStructure:
    """What fixes the shape and the code of the problem (the cache key's content)."""

    intervals: int
    rk4_steps: int
    torque_reference: str
    human_torque_in_model: bool

    @classmethod
    def from_settings(cls, settings: MpcSettings) -> OcpStructure:
        return cls(settings.intervals, settings.rk4_steps, settings.torque_reference,
                   settings.human_torque_in_model)

    @property
    def n_w(self) -> int:
        return STAGE * self.intervals + 2

    @property
    def n_g(self) -> int:
        return G_STAGE * self.intervals

    @property
    def n_p(self) -> int:
        return 2 + (self.intervals + 1) + 2 * self.intervals + len(CONSTANTS)


class ParamLayout(NamedTuple):
    """Slices of the parameter vector ``p``."""

    x0: slice
    theta_ref: slice
    tau_h_hat: slice
    mode_weight: slice
    constants: slice


def param_layout(n: int) -> ParamLayout:
    """Offsets in ``p`` for a horizon of ``n`` intervals."""
    return ParamLayout(
        slice(0, 2),
        slice(2, n + 3),
        slice(n + 3, 2 * n + 3),
        slice(2 * n + 3, 3 * n + 3),
        slice(3 * n + 3, 3 * n + 3 + len(CONSTANTS)),
    )


def constants_vector(settings: MpcSettings, params: KneeParams) -> np.ndarray:
    """The constant block of ``p`` for these settings and model parameters."""
    values = {
        "inertia": params.inertia,
        "damping": params.damping,
        "gravity_torque": params.gravity_torque,
        "dt_s": settings.dt_s,
        "w_theta": settings.w_theta,
        "w_tau": settings.w_tau,
        "terminal_weight": settings.terminal_weight,
        "slack_penalty": settings.slack_penalty,
        "theta_min": settings.theta_bounds[0],
        "theta_max": settings.theta_bounds[1],
        "theta_dot_min": settings.theta_dot_bounds[0],
        "theta_dot_max": settings.theta_dot_bounds[1],
        "tau_min": settings.tau_bounds[0],
        "tau_max": settings.tau_bounds[1],
        "shift_fraction": min(1.0, settings.tick_s / settings.dt_s),
        "tracking_decades": settings.tracking_weight_decades,
        "human_torque_exponent": settings.human_torque_tracking_exponent,
    }
    return np.array([values[name] for name in CONSTANTS], dtype=float)


@dataclass(frozen=True)
class Ocp:
    """Symbolic NLP of one structure: ``min f(w, p)  s.t.  lbg ≤ g(w, p) ≤ ubg, lbw ≤ w ≤ ubw``.

    All expressions are casadi ``SX`` in ``w`` and ``p``; ``f`` is the scaled objective
    (divided by w_theta), ``paper_cost`` the unscaled cost of the paper (plus the terminal
    term when enabled, without slack penalties), ``residuals``/``residual_weights`` give the
    Gauss–Newton form ``f = Σ c_i r_i² + linear slack terms``.
    """

    structure: OcpStructure
    w: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbg: ca.SX
    ubg: ca.SX
    lbw: ca.SX
    ubw: ca.SX
    paper_cost: ca.SX
    residuals: ca.SX
    residual_weights: ca.SX

    def gauss_newton_hessian(self) -> ca.SX:
        """Full symmetric Gauss–Newton Hessian of ``f`` w.r.t. ``w`` (not a triangle)."""
        jac = ca.jacobian(self.residuals, self.w)
        return 2 * ca.mtimes([jac.T, ca.diag(self.residual_weights), jac])

    def nlp(self) -> dict:
        """The problem as a casadi ``nlpsol`` dict (for IPOPT)."""
        return {"x": self.w, "p": self.p, "f": self.f, "g": self.g}

    def bounds_function(self) -> ca.Function:
        """``(p) -> (lbw, ubw, lbg, ubg)`` as a casadi Function."""
        return ca.Function("bounds", [self.p], [self.lbw, self.ubw, self.lbg, self.ubg],
                           ["p"], ["lbw", "ubw", "lbg", "ubg"])


def tracking_factor(mode_weight, decades):
    """The factor of ``w_theta`` in the tracking cost for the mode weight m ∈ [0, 1] (1).

    ``m·10^(−D·(1 − m))`` with ``D = decades`` (``MpcSettings.tracking_weight_decades``):
    D = 0 is the paper's linear ``m``; with D > 0 the tracking weight falls over D more
    decades as m goes from 1 to 0, so that the effective stiffness (∝ wθ·factor/wτ, which
    at wθ/wτ = 1e5 hardly changes over a factor 2 of m) is a dial over the whole range of m.
    Works on floats, numpy arrays and casadi expressions alike.
    """
    return mode_weight * 10.0 ** (-decades * (1.0 - mode_weight))


def human_torque_factor(tracking, exponent):
    """The share of τ̂h the MPC's prediction carries, ``φ^k`` (1), for the tracking factor
    φ = :func:`tracking_factor` and ``k`` = ``MpcSettings.human_torque_tracking_exponent``.

    k = 0 is the paper's model (the whole τ̂h, whatever m). With k > 0 the prediction
    carries an assisting person's torque (one pushing the leg the way the reference goes,
    :func:`build_ocp`) to the extent the MPC tracks: at m = 1 all of it (the robot holds
    the reference against the person, cancelling what it foresees), as m falls less of
    it, so a robot asked to yield no longer predicts that an assisting person runs the
    leg away and brakes them for it (docs/control.md); a resisting torque stays whole.
    φ is floored at 1e-12 so that φ^k stays finite and 0^0 does not arise; works on
    floats, numpy arrays and casadi expressions.
    """
    return ca.fmax(tracking, 1e-12) ** exponent


def _torque_reference(kind: str, theta, tau_h_hat, c: dict):
    """r_k of the torque cost (N·m): 0 (``zero``), τg·sin θ (``gravity``) or the need after
    the person's estimated contribution, ``clip(τg·sin θ − τ̂h, τmin, τmax)`` (``need``)."""
    if kind == "gravity":
        return c["gravity_torque"] * ca.sin(theta)
    if kind == "need":
        need = c["gravity_torque"] * ca.sin(theta) - tau_h_hat
        return ca.fmin(ca.fmax(need, c["tau_min"]), c["tau_max"])
    return 0.0


def build_ocp(structure: OcpStructure) -> Ocp:
    """Build the symbolic problem of ``structure`` from ``kneeaan.model``."""
    n = structure.intervals
    layout = param_layout(n)
    w = ca.SX.sym("w", structure.n_w)
    p = ca.SX.sym("p", structure.n_p)
    c = dict(zip(CONSTANTS, ca.vertsplit(p[layout.constants]), strict=True))
    model = _SymbolicParams(c["inertia"], c["damping"], c["gravity_torque"])
    theta_ref = p[layout.theta_ref]
    tau_h = p[layout.tau_h_hat]
    mode_weight = ca.fmin(ca.fmax(p[layout.mode_weight], 0.0), 1.0)  # DESIGN §1.2
    tracking = tracking_factor(mode_weight, c["tracking_decades"])
    human_share = human_torque_factor(tracking, c["human_torque_exponent"])
    tau_ratio = c["w_tau"] / c["w_theta"]
    inf = ca.inf

    def state(k: int) -> ca.SX:
        return w[STAGE * k: STAGE * k + 2]

    residuals, weights, g, lbg, ubg = [], [], [], [], []
    slack_sum = 0
    paper_cost = 0
    for k in range(n):
        x_k, x_next = state(k), state(k + 1)
        u_k = w[STAGE * k + 2]
        slack = w[STAGE * k + 3: STAGE * k + 5]
        # the share applies to a torque that pushes the leg the way the reference goes (an
        # assisting person, who regulates their own movement); one that resists it stays
        # whole, so that the MPC still foresees a resisting person pushing toward a bound
        assisting = tau_h[k] * (theta_ref[k + 1] - theta_ref[k]) > 0
        share = ca.if_else(assisting, human_share[k], 1.0)
        tau_h_k = share * tau_h[k] if structure.human_torque_in_model else 0.0
        g.append(rk4_step(x_k, u_k, tau_h_k, model, c["dt_s"], structure.rk4_steps) - x_next)
        lbg += [0.0, 0.0]
        ubg += [0.0, 0.0]
        g += [x_next[0] + slack[0], x_next[0] - slack[0],
              x_next[1] + slack[1], x_next[1] - slack[1]]
        lbg += [c["theta_min"], -inf, c["theta_dot_min"], -inf]
        ubg += [inf, c["theta_max"], inf, c["theta_dot_max"]]
        torque_ref = _torque_reference(structure.torque_reference, x_k[0], tau_h[k], c)
        track = theta_ref[k + 1] - x_next[0]
        residuals += [track, u_k - torque_ref, slack[0], slack[1]]
        weights += [tracking[k], tau_ratio, SLACK_QUADRATIC, SLACK_QUADRATIC]
        slack_sum += slack[0] + slack[1]
        paper_cost += c["w_theta"] * tracking[k] * track**2 + c["w_tau"] * (u_k - torque_ref)**2
    # Optional terminal cost on θ and θ̇ at the horizon's end; θ̇r_N by finite difference,
    # the velocity error weighted by dt² so both terms are in rad².
    x_end = state(n)
    theta_dot_ref_end = (theta_ref[n] - theta_ref[n - 1]) / c["dt_s"]
    terminal_w = c["terminal_weight"] * tracking[n - 1]
    residuals += [theta_ref[n] - x_end[0], c["dt_s"] * (theta_dot_ref_end - x_end[1])]
    weights += [terminal_w, terminal_w]
    paper_cost += c["w_theta"] * terminal_w * (
        (theta_ref[n] - x_end[0])**2 + (c["dt_s"] * (theta_dot_ref_end - x_end[1]))**2)

    residuals = ca.vertcat(*residuals)
    weights = ca.vertcat(*weights)
    f = ca.dot(weights, residuals**2) + c["slack_penalty"] * slack_sum

    lbw, ubw = [], []
    for k in range(n):
        lbw += [p[0] if k == 0 else -inf, p[1] if k == 0 else -inf, c["tau_min"], 0.0, 0.0]
        ubw += [p[0] if k == 0 else inf, p[1] if k == 0 else inf, c["tau_max"], inf, inf]
    lbw += [-inf, -inf]
    ubw += [inf, inf]
    return Ocp(structure, w, p, f, ca.vertcat(*g), ca.vertcat(*lbg), ca.vertcat(*ubg),
               ca.vertcat(*lbw), ca.vertcat(*ubw), paper_cost, residuals, weights)


def initial_guess(structure: OcpStructure, theta: float, theta_dot: float,
                  params: KneeParams, settings: MpcSettings) -> np.ndarray:
    """A cold-start ``w``: the state held, torque compensating gravity (clipped to bounds)."""
    n = structure.intervals
    w = np.zeros(structure.n_w)
    u = float(np.clip(params.gravity_torque * np.sin(theta), *settings.tau_bounds))
    for k in range(n):
        w[STAGE * k: STAGE * k + 3] = (theta, theta_dot if k == 0 else 0.0, u)
    w[STAGE * n: STAGE * n + 2] = (theta, 0.0)
    return w


def split_primal(w: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(theta (N+1,), theta_dot (N+1,), u (N,))`` views of a decision vector."""
    return w[0::STAGE], w[1::STAGE], w[2: STAGE * n: STAGE]
