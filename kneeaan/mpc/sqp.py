"""One Gauss–Newton SQP iteration of the OCP as a single casadi Function (DESIGN §5).

``sqp_step(w, lam_w, lam_g, p) -> (w_new, lam_w_new, lam_g_new, w_shift, lam_w_shift,
lam_g_shift, info)``: linearise at ``w`` (exact constraint Jacobian, full symmetric
Gauss–Newton Hessian), solve the QP in the step with ``qrqp`` warm-started from the given
multipliers, take the full step. One call is a real-time iteration; repeated calls on the
unshifted outputs converge to the NLP's solution. The outputs also carry the solution
shifted forward by one control period (the warm start of the next tick) and diagnostics,
so a tick is one call of generated C.

``info`` entries (``INFO_*``): the paper's cost at ``w_new`` (unscaled), the largest
residual of the QP's constraints and bounds at its solution, the largest state-bound slack,
the max-norm of the primal step, and a probe that is non-finite iff any output is.
A failed QP makes the generated function return non-zero (and the interpreted one raise).
"""

from __future__ import annotations

import casadi as ca

from kneeaan.mpc.ocp import CONSTANTS, G_STAGE, STAGE, Ocp, param_layout
from kneeaan.mpc.settings import MpcSettings

INFO_COST, INFO_QP_VIOLATION, INFO_MAX_SLACK, INFO_STEP, INFO_PROBE = range(5)
N_INFO = 5
OUTPUT_NAMES = ("w_new", "lam_w_new", "lam_g_new", "w_shift", "lam_w_shift", "lam_g_shift",
                "info")
INPUT_NAMES = ("w", "lam_w", "lam_g", "p")


def qp_options(settings: MpcSettings) -> dict:
    """qrqp options: quiet, DESIGN §5 tolerances, errors reported by the return code."""
    return {
        "print_iter": False,
        "print_header": False,
        "print_info": False,
        "print_time": False,
        "dual_inf_tol": settings.qp_dual_inf_tol,
        "constr_viol_tol": settings.qp_constr_viol_tol,
        "max_iter": settings.qp_max_iter,
        "error_on_fail": True,
    }


def _shift(v: ca.MX, stage: int, n_tail: int, fraction: ca.MX) -> ca.MX:
    """``v`` moved forward in time by ``fraction`` of an interval (linear interpolation
    between stages; the last stage is repeated, a tail of ``n_tail`` entries kept)."""
    return v + fraction * (_shift_one(v, stage, n_tail) - v)


def _shift_one(v: ca.MX, stage: int, n_tail: int) -> ca.MX:
    """Drop the first stage, repeat the last one (and keep a tail of ``n_tail`` entries)."""
    n_body = v.shape[0] - n_tail
    body = v[stage:n_body]
    last = v[n_body - stage:n_body]
    if n_tail == 0:
        return ca.vertcat(body, last)
    tail = v[n_body:]
    return ca.vertcat(body, tail, last[tail.shape[0]:], tail)


def build_sqp_step(ocp: Ocp, settings: MpcSettings, name: str) -> ca.Function:
    """The casadi Function of one SQP iteration for ``ocp``, named ``name``."""
    w, p = ocp.w, ocp.p
    hess = ocp.gauss_newton_hessian()
    grad = ca.gradient(ocp.f, w)
    jac_g = ca.jacobian(ocp.g, w)
    linearise = ca.Function(
        "linearise", [w, p],
        [hess, grad, ocp.g, jac_g, ocp.lbw, ocp.ubw, ocp.lbg, ocp.ubg],
    )
    cost = ca.Function("paper_cost", [w, p], [ocp.paper_cost])
    qp = ca.conic("qp", settings.qp_solver,
                  {"h": hess.sparsity(), "a": jac_g.sparsity()}, qp_options(settings))

    n_w, n_g = ocp.structure.n_w, ocp.structure.n_g
    w_in = ca.MX.sym("w", n_w)
    lam_w_in = ca.MX.sym("lam_w", n_w)
    lam_g_in = ca.MX.sym("lam_g", n_g)
    p_in = ca.MX.sym("p", p.shape[0])
    h_k, grad_k, g_k, jac_k, lbw, ubw, lbg, ubg = linearise(w_in, p_in)
    lba, uba = lbg - g_k, ubg - g_k
    lbx, ubx = lbw - w_in, ubw - w_in
    sol = qp(h=h_k, g=grad_k, a=jac_k, lba=lba, uba=uba, lbx=lbx, ubx=ubx,
             x0=ca.DM.zeros(n_w), lam_x0=lam_w_in, lam_a0=lam_g_in)
    step = sol["x"]
    a_step = ca.mtimes(jac_k, step)
    qp_violation = ca.mmax(ca.vertcat(
        0, lba - a_step, a_step - uba, lbx - step, step - ubx))
    # Bounds held exactly: project onto the box (moves u, s, x0 by at most qp_violation).
    w_new = ca.fmin(ca.fmax(w_in + step, lbw), ubw)
    lam_w_new, lam_g_new = sol["lam_x"], sol["lam_a"]
    n = ocp.structure.intervals
    slacks = ca.vertcat(*[w_new[STAGE * k + 3: STAGE * k + 5] for k in range(n)])
    info = ca.vertcat(
        cost(w_new, p_in),
        qp_violation,
        ca.mmax(slacks),
        ca.norm_inf(step),
        ca.sum1(w_new) + ca.sum1(lam_w_new) + ca.sum1(lam_g_new) + qp_violation,
    )
    fraction = p_in[param_layout(n).constants][CONSTANTS.index("shift_fraction")]
    outputs = [
        w_new, lam_w_new, lam_g_new,
        _shift(w_new, STAGE, 2, fraction), _shift(lam_w_new, STAGE, 2, fraction),
        _shift(lam_g_new, G_STAGE, 0, fraction),
        info,
    ]
    return ca.Function(name, [w_in, lam_w_in, lam_g_in, p_in], outputs,
                       list(INPUT_NAMES), list(OUTPUT_NAMES))
