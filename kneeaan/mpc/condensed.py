"""The hard-bounded SQP step of ``kneeaan.mpc.sqp`` with a condensed QP solved by DAQP.

The QP of one Gauss–Newton iteration keeps the step of the first state fixed (the
measurement) and its continuity rows ``A_k Δx_k + B_k Δu_k − Δx_{k+1} = −c_k`` determine
every later state: ``Δw = M Δu + m``. Substituting gives a dense QP in the N inputs::

    min ½ Δuᵀ (Mᵀ H M) Δu + (Mᵀ (H m + ∇f))ᵀ Δu   s.t.  lbu ≤ Δu ≤ ubu,
                                                       lbx ≤ M_x Δu + m_x ≤ ubx

What is symbolic comes from ``kneeaan.mpc.ocp`` through ``sqp.hard_linearisation``: the
Hessian (sparse), gradient, continuity Jacobian blocks and bounds are one generated
function, the outputs of the step (``sqp.hard_outputs``: projection onto the box, soft
layout, shift, diagnostics) another — nothing of the cost is re-typed, so a change of the
cost carries over. Between them runs C (``condensed_daqp.c``, compiled into the same
library), all of it linear or quadratic in N, nothing N³ (the N = 100 library compiles
like the N = 20 one): the affine part of the condensing and the condensed gradient by
forward and adjoint recursions over the intervals; the condensed Hessian never formed —
a Riccati recursion of the homogeneous problem factors it as ``H_c = Wᵀ W`` (``W`` lower
triangular: the whitened feedback form ``d_k (Δu_k − K_k Δx_k)``), and ``W⁻¹`` (the closed
loop driven by the whitened inputs, O(N²)) is, with the inputs in reverse order, the
inverse Cholesky factor ``Rinv`` DAQP works with, handed to it in place of its own
Cholesky and inverse of ``H_c`` (O(N³)); DAQP — a dual active-set solver for embedded
MPC, called through its C API from casadi's static ``libdaqpstat.a``, with a workspace
allocated once per memory slot and the working set started from the multipliers given as
input (the previous solution's active set: the same warm start as qrqp's) — first on the
input bounds and the state rows the warm start has active and, while its solution
violates a state bound, again with those rows added (a row of the condensing matrix by
the adjoint recursion); then the step by the forward recursion and the continuity
multipliers by the backward recursion of the stationarity in the states. The outputs
are the full primal–dual solution in the soft layout, interchangeable with the sparse
step's (the exact-penalty check and the soft-bounded fallback, which stays qrqp, use
them).

Input bounds are DAQP's simple bounds, hence exact, and the outputs are projected onto
the box as in ``kneeaan.mpc.sqp``. A failed DAQP solve (iteration limit, cycling,
infeasible) or a Riccati pivot ``R_k + B_kᵀ P_{k+1} B_k`` that is not positive makes the
step return non-zero.
The step exists only compiled: without a C compiler the solver interprets the sparse step.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from kneeaan.compiled.codegen import CSource
from kneeaan.errors import SolverError
from kneeaan.mpc.ocp import CONSTANTS, G_STAGE, STAGE, Ocp, param_layout
from kneeaan.mpc.settings import casadi_daqp_files
from kneeaan.mpc.sqp import (
    INFO_DUAL_RATIO,
    INFO_PROBE,
    INFO_QP_VIOLATION,
    OUTPUT_NAMES,
    hard_linearisation,
    hard_outputs,
)

#: DAQP's tolerance on the primal residual of the condensed constraints (its default 1e-6
#: is the solver's acceptance limit ``qp_violation_tol`` itself).
DAQP_PRIMAL_TOL = 1e-10
#: The glue's C source (package data).
GLUE = "condensed_daqp.c"


def daqp_build_args() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(include flags, link inputs)`` compiling generated C that calls DAQP: the headers
    and the static library casadi ships (``include/daqp``, ``libdaqpstat.a``).

    Raises
    ------
    SolverError
        If this casadi build has no DAQP (use ``qp_solver = "qrqp"``).
    """
    files = casadi_daqp_files()
    if files is None:
        raise SolverError(f"casadi {ca.__version__} at {Path(ca.__file__).parent} ships no "
                          "DAQP headers or libdaqpstat.a, or a DAQP other than the one the "
                          "condensed step is written against (DAQP 0.5.0, casadi 3.8.2); set "
                          "the MPC's qp_solver to \"qrqp\"")
    include, archive = files
    return (f"-I{include}", f"-I{include / 'daqp'}"), (str(archive),)


def _check_continuity_structure(lin, n: int) -> None:
    """The glue assumes the reduced layout ``[x_k, u_k]…, x_N`` and rows
    ``F(x_k, u_k) − x_{k+1}``: Jacobian ``[A_k B_k −I]`` and nothing else."""
    jac = lin.jac_g
    expected = ca.Sparsity(jac.shape[0], jac.shape[1])
    for k in range(n):
        for r in (2 * k, 2 * k + 1):
            for c in range(3 * k, 3 * k + 5):
                expected.add_nz(r, c)
    if not jac.sparsity().is_subset(expected):
        raise SolverError("condensed QP: the continuity rows couple more than one interval")
    for k in range(n):
        block = jac[[2 * k, 2 * k + 1], [3 * k + 3, 3 * k + 4]]
        if not (block.is_constant() and np.array_equal(ca.DM(block).full(), -np.eye(2))):
            raise SolverError("condensed QP: a continuity row is not F(x_k, u_k) − x_{k+1}")


def _stage_blocks(hess: ca.Sparsity, n: int) -> list[int]:
    """Where the glue's Riccati recursion finds H: for each interval k the 3 × 3 block of
    ``[θ_k, θ̇_k, u_k]`` (row-major), then the 2 × 2 block of ``x_N``, as indices of H's
    nonzeros (−1: structurally zero). H must have no other nonzero (no coupling of two
    intervals): else refused."""
    nz = {}
    colind, rows = hess.colind(), hess.row()
    for col in range(hess.size2()):
        for q in range(colind[col], colind[col + 1]):
            nz[(rows[q], col)] = q
    table, covered = [], set()
    for k in range(n + 1):
        base, size = 3 * k, 3 if k < n else 2
        for i in range(3):
            for j in range(3):
                inside = i < size and j < size
                key = (base + i, base + j)
                table.append(nz.get(key, -1) if inside else -1)
                if inside:
                    covered.add(key)
    if not set(nz) <= covered:
        raise SolverError("condensed QP: the Hessian couples two intervals (the Riccati "
                          "factorisation needs it block-diagonal by interval)")
    return table


def _c_array(kind: str, name: str, values) -> str:
    body = ", ".join(str(int(v)) for v in values) or "0"
    return f"static const {kind} {name}[] = {{{body}}};"


def build_condensed_hard_step(ocp: Ocp, settings, name: str, *,
                              max_iter: int) -> list[ca.Function | CSource]:
    """``kneeaan.mpc.sqp.build_hard_step`` with the condensed QP, as the parts of one
    library: the generated linearisation and outputs, and the C step ``name`` (same
    inputs and outputs as the sparse step) that calls them and DAQP."""
    lin = hard_linearisation(ocp)
    n = ocp.structure.intervals
    _check_continuity_structure(lin, n)
    w, p = ocp.w, ocp.p
    w_red = w[lin.idx.reduced.tolist()]
    ab = ca.vertcat(*[ca.vec(ca.densify(lin.jac_g[[2 * k, 2 * k + 1],
                                                  [3 * k, 3 * k + 1, 3 * k + 2]]))
                      for k in range(n)])
    linearise = ca.Function(f"{name}_lin", [w, p], [
        lin.hess, lin.grad, ab, lin.g_dyn, lin.lbx - w_red, lin.ubx - w_red])
    n_red = lin.idx.n_reduced
    w_in, p_in = ca.MX.sym("w", ocp.structure.n_w), ca.MX.sym("p", ocp.p.shape[0])
    step, lam_x, lam_a, qp_violation = (
        ca.MX.sym("step", n_red), ca.MX.sym("lam_x", n_red), ca.MX.sym("lam_a", 2 * n),
        ca.MX.sym("qp_violation"))
    finish = ca.Function(f"{name}_finish", [w_in, p_in, step, lam_x, lam_a, qp_violation],
                         hard_outputs(ocp, lin, w_in, p_in, step, lam_x, lam_a,
                                      qp_violation),
                         ["w", "p", "step", "lam_x", "lam_a", "qp_violation"],
                         list(OUTPUT_NAMES))
    hess = lin.hess.sparsity()
    u_warm = [STAGE * k + 2 for k in range(n)]
    colind, rows = hess.colind(), hess.row()
    rinv_rows = [a * n - a * (a - 1) // 2 for a in range(n)]  # DAQP's packed Rinv rows
    lower_rows = [G_STAGE * (j - 1) + 2 + 2 * i for j in range(1, n + 1) for i in (0, 1)]
    constant = param_layout(n).constants.start + np.array([CONSTANTS.index(c) for c in (
        "slack_penalty", "tau_min", "tau_max")])
    prelude = "\n".join([
        f"#define KN_FN {name}",
        f"#define KN_LIN {name}_lin",
        f"#define KN_FIN {name}_finish",
        f"#define KN_N {n}",
        f"#define KN_NR {n_red}",
        f"#define KN_NNZ_H {max(hess.nnz(), 1)}",
        f"#define KN_NW {ocp.structure.n_w}",
        # what kn_feedback reads and writes: θ_0 and u_0 in w, constants in p, info
        "#define KN_W_X0 0",
        "#define KN_W_U0 2",
        f"#define KN_P_RHO {constant[0]}",
        f"#define KN_P_TAU_MIN {constant[1]}",
        f"#define KN_P_TAU_MAX {constant[2]}",
        f"#define KN_INFO_PROBE {INFO_PROBE}",
        f"#define KN_INFO_QP_VIOLATION {INFO_QP_VIOLATION}",
        f"#define KN_INFO_DUAL_RATIO {INFO_DUAL_RATIO}",
        # DAQP counts the iteration that finds the working set optimal: max_iter changes
        f"#define KN_ITER_LIMIT {int(max_iter) + 1}",
        f"#define KN_PRIMAL_TOL {DAQP_PRIMAL_TOL!r}",
        f"#define KN_SZ_ARG {max(linearise.sz_arg(), finish.sz_arg())}",
        f"#define KN_SZ_RES {max(linearise.sz_res(), finish.sz_res())}",
        f"#define KN_SZ_IW {max(linearise.sz_iw(), finish.sz_iw())}",
        f"#define KN_SZ_W {max(linearise.sz_w(), finish.sz_w())}",
        _c_array("int", "KN_H_COLIND", colind),
        _c_array("int", "KN_H_ROW", rows),
        _c_array("int", "KN_HB", _stage_blocks(hess, n)),
        _c_array("int", "KN_RINV_ROW", rinv_rows),
        _c_array("int", "KN_WS_U", u_warm),
        _c_array("int", "KN_WS_XLO", lower_rows),
        _c_array("int", "KN_WS_XUP", [r + 1 for r in lower_rows]),
    ])
    glue = resources.files("kneeaan.mpc").joinpath(GLUE).read_text()
    return [linearise, finish, CSource(name, f"{prelude}\n{glue}")]
