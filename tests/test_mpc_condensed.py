"""The condensed QP solved by DAQP (``qp_solver="daqp"``) against IPOPT and the sparse QP.

Random instances with active torque and state bounds and human torques up to ±20 N·m
(``tests/test_mpc_solver.random_instance``): the converged solver is within 1e-6 of
IPOPT's objective — at N = 20 and on a long horizon (N = 60), where the Riccati
factorisation of the condensed Hessian replaces an O(N³) one — and one SQP iteration
(the compiled glue: Riccati factors, DAQP's C API, expansion) gives the sparse qrqp
iteration's step, multipliers and diagnostics, or a better step where qrqp stops short;
the warm start of DAQP's working set does not change the solution.
"""


import casadi as ca
import numpy as np
import pytest
from test_mpc_solver import check_bounds, random_instance

from kneeaan.errors import SolverError
from kneeaan.model import KneeParams
from kneeaan.mpc import MpcSettings, MpcStatus, ReferenceSolver
from kneeaan.mpc.condensed import build_condensed_hard_step
from kneeaan.mpc.ocp import OcpStructure, build_ocp, constants_vector, initial_guess, param_layout
from kneeaan.mpc.sqp import (
    INFO_DUAL_RATIO,
    INFO_QP_VIOLATION,
    hard_linearisation,
)

S1 = KneeParams(0.0377, 0.0207, 1.7536) + KneeParams(0.4315, 0.1676, 14.256)
N = 20
CONVERGED = MpcSettings(intervals=N, max_iterations=60, qp_solver="daqp")


def _check_against_ipopt(solver, settings, seed: int, instances: int) -> None:
    """Converged solves of random instances within 1e-6 of IPOPT's objective, with torque
    and state bounds active in at least 3 of them each."""
    reference = ReferenceSolver(settings, S1)
    rng = np.random.default_rng(seed)
    active_tau = active_state = 0
    for _ in range(instances):
        inst = random_instance(rng, settings)
        solver.reset()
        mine = solver.step(*inst)
        truth = reference.solve(*inst)
        assert truth.success
        assert mine.status is MpcStatus.OK, mine.status
        check_bounds(mine, settings)
        objective = reference.objective_of_plan(mine.u_plan, *inst)
        assert (objective - truth.objective) / abs(truth.objective) <= 1e-6
        active_tau += np.any(np.abs(np.abs(truth.u_plan) - 25.0) < 1e-6)
        lo, hi = settings.theta_bounds
        dlo, dhi = settings.theta_dot_bounds
        th, thd = truth.predicted_theta[1:], truth.predicted_theta_dot[1:]
        active_state += max(np.max(lo - th), np.max(th - hi), np.max(dlo - thd),
                            np.max(thd - dhi)) > -1e-6
    assert active_tau >= 3 and active_state >= 3, (active_tau, active_state)


def test_converged_condensed_solver_is_within_1e6_of_ipopt(mpc_solver):
    _check_against_ipopt(mpc_solver(CONVERGED, S1), CONVERGED, 16, 30)


def test_long_horizon_condensed_solver_is_within_1e6_of_ipopt(mpc_solver):
    """N = 60 over 0.3 s: the horizon where the condensed Hessian's O(N³) factorisation
    was slower than the sparse QP, now factored by the Riccati recursion."""
    settings = MpcSettings(intervals=60, horizon_s=0.3, max_iterations=60, qp_solver="daqp")
    _check_against_ipopt(mpc_solver(settings, S1), settings, 61, 15)


@pytest.fixture(scope="module")
def steps(mpc_cache_dir):
    """The compiled hard steps of both solvers (the condensed one exists only compiled),
    each called as ``step(w, lam_w, lam_g, p) -> (status, outputs)``."""
    from kneeaan.mpc.solver import HARD_COLD, MpcSolver

    settings = MpcSettings(intervals=N)
    structure = OcpStructure.from_settings(settings)
    built = {}
    for qp in ("qrqp", "daqp"):
        solver = MpcSolver.build(settings.model_copy(update={"qp_solver": qp}), S1,
                                 cache_dir=mpc_cache_dir)
        assert solver.backend == "compiled"
        function = solver._engine._functions[HARD_COLD]

        def call(w, lam_w, lam_g, p, function=function):
            outs = [np.zeros(structure.n_w), np.zeros(structure.n_w),
                    np.zeros(structure.n_g), np.zeros(structure.n_w), np.zeros(6)]
            ins = [np.ascontiguousarray(v, dtype=float) for v in (w, lam_w, lam_g, p)]
            return function.bind(ins, outs)(), outs

        built[qp] = call
    return settings, built["qrqp"], built["daqp"]


def _instances(settings, seed):
    """(w, p) along the sparse solver's first iterates from a cold guess on random
    instances (active torque and state bounds, τh to ±20 N·m)."""
    structure = OcpStructure.from_settings(settings)
    layout = param_layout(N)
    rng = np.random.default_rng(seed)
    for _ in range(30):
        theta, theta_dot, theta_ref, tau_h, m = random_instance(rng, settings)
        p = np.zeros(structure.n_p)
        p[0], p[1] = theta, theta_dot
        p[layout.theta_ref], p[layout.tau_h_hat], p[layout.mode_weight] = theta_ref, tau_h, m
        p[layout.constants] = constants_vector(settings, S1)
        yield initial_guess(structure, theta, theta_dot, S1, settings), p


def test_one_iteration_solves_the_sparse_qp_at_least_as_well(steps):
    """Along the sparse solver's iterates the condensed QP's step is feasible, its QP
    objective is never above the sparse one's (qrqp stops short at times: then DAQP's is
    lower) and on most steps the two are the same step, multipliers included."""
    settings, sparse, condensed = steps
    structure = OcpStructure.from_settings(settings)
    ocp = build_ocp(structure)
    lin = hard_linearisation(ocp)
    w_red = ocp.w[lin.idx.reduced.tolist()]
    qp = ca.Function("qp", [ocp.w, ocp.p],
                     [lin.hess, lin.grad, lin.g_dyn, lin.jac_g, lin.lbx - w_red,
                      lin.ubx - w_red])
    compared = same = with_state_bound = 0
    zeros_w, zeros_g = np.zeros(structure.n_w), np.zeros(structure.n_g)
    for w, p in _instances(settings, 3):
        for _ in range(3):  # along the sparse solver's own iterates
            rc, ours = sparse(w, zeros_w, zeros_g, p)
            if rc != 0:  # the hard QP is infeasible here: no comparison
                assert condensed(w, zeros_w, zeros_g, p)[0] != 0
                break
            rc, theirs = condensed(w, zeros_w, zeros_g, p)
            assert rc == 0
            hess, grad, c, jac, lb, ub = (ca.DM(v).full() for v in qp(w, p))
            values = []
            for out in (ours, theirs):
                step = (out[0] - w)[lin.idx.reduced]
                assert np.max(np.abs(jac @ step + c.ravel())) <= 1e-9
                assert np.all(step >= lb.ravel() - 1e-9) and np.all(step <= ub.ravel() + 1e-9)
                values.append(0.5 * step @ hess @ step + grad.ravel() @ step)
            assert values[1] <= values[0] + 1e-9 * max(1.0, abs(values[0]))
            assert theirs[4][INFO_QP_VIOLATION] <= 1e-9
            compared += 1
            if np.max(np.abs(ours[0] - theirs[0])) <= 1e-7:
                same += 1
                # the same solution has the same multipliers (the soft layout's, from
                # DAQP's bound multipliers and the recursion of the stationarity)
                scale = 1.0 + np.max(np.abs(ours[2]))
                assert np.max(np.abs(ours[2] - theirs[2])) <= 1e-5 * scale
                assert abs(ours[4][INFO_DUAL_RATIO] - theirs[4][INFO_DUAL_RATIO]) <= 1e-6
            with_state_bound += theirs[4][INFO_DUAL_RATIO] > 0
            w = ours[0]
    assert compared >= 30 and same >= 0.8 * compared, (compared, same)
    assert with_state_bound >= 5, with_state_bound


def test_warm_start_of_the_working_set_changes_nothing_but_the_work(steps):
    """The working set comes from the multipliers given: started from the solution's own
    multipliers, from zero ones or from wrong ones (every bound marked active), DAQP
    ends at the same QP solution."""
    settings, _, condensed = steps
    structure = OcpStructure.from_settings(settings)
    zeros_w, zeros_g = np.zeros(structure.n_w), np.zeros(structure.n_g)
    checked = 0
    for w, p in _instances(settings, 7):
        rc, cold = condensed(w, zeros_w, zeros_g, p)
        if rc != 0:
            continue
        warm_rc, warm = condensed(w, cold[1], cold[2], p)
        wrong_rc, wrong = condensed(w, np.ones(structure.n_w), -np.ones(structure.n_g), p)
        assert warm_rc == 0 and wrong_rc == 0
        for out in (warm, wrong):
            assert np.max(np.abs(out[0] - cold[0])) <= 1e-8
            assert out[4][INFO_QP_VIOLATION] <= 1e-9
        checked += 1
    assert checked >= 20, checked


def test_condensed_step_without_compiler_falls_back_to_the_sparse_step(monkeypatch,
                                                                      tmp_path):
    """The condensed step is C: without a compiler the solver interprets the sparse one
    (same QP) and still solves."""
    from kneeaan.compiled import codegen
    from kneeaan.mpc.solver import MpcSolver

    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    settings = MpcSettings(intervals=5, horizon_s=0.05, qp_solver="daqp")
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        solver = MpcSolver.build(settings, S1, cache_dir=tmp_path)
    assert solver.backend == "interpreted"
    n = settings.intervals
    result = solver.step(0.5, 0.0, np.full(n + 1, 0.6), np.zeros(n), np.ones(n))
    assert result.status is MpcStatus.OK


def test_glue_refuses_a_problem_it_does_not_condense():
    """The glue's recursion assumes rows F(x_k, u_k) − x_{k+1}: anything else is refused
    when the code is generated, not miscomputed."""
    settings = MpcSettings(intervals=4, horizon_s=0.04)
    ocp = build_ocp(OcpStructure.from_settings(settings))
    broken = ocp.__class__(**{**ocp.__dict__, "g": ocp.g * 2})
    with pytest.raises(SolverError, match="continuity row"):
        build_condensed_hard_step(broken, settings, "broken", max_iter=10)


def test_glue_refuses_a_hessian_that_couples_two_intervals():
    """The Riccati factorisation needs the Hessian block-diagonal by interval: a cost term
    coupling θ_1 and θ_2 is refused when the code is generated."""
    settings = MpcSettings(intervals=4, horizon_s=0.04)
    ocp = build_ocp(OcpStructure.from_settings(settings))
    coupled = ca.vertcat(ocp.residuals, ocp.w[5] - ocp.w[10])
    broken = ocp.__class__(**{**ocp.__dict__, "residuals": coupled,
                              "residual_weights": ca.vertcat(ocp.residual_weights, 1.0)})
    with pytest.raises(SolverError, match="couples two intervals"):
        build_condensed_hard_step(broken, settings, "broken", max_iter=10)


def test_auto_takes_the_condensed_qp_at_every_horizon():
    """``qp_solver = "auto"`` (the default): DAQP at every N (with the Riccati factors it
    is faster than the sparse qrqp QP at N = 20, 100 and 200, docs/performance.md);
    explicit choices stand."""
    assert MpcSettings().qp_solver == "auto"
    for n in (2, 20, 100, 400):
        assert MpcSettings(intervals=n).hard_qp_solver == "daqp"
    assert MpcSettings(intervals=20, qp_solver="qrqp").hard_qp_solver == "qrqp"
    assert MpcSettings(intervals=100, qp_solver="qrqp").hard_qp_solver == "qrqp"


def test_only_the_daqp_the_glue_is_written_against_counts(tmp_path, monkeypatch):
    """The glue fills DAQP's workspace itself: a casadi whose DAQP headers differ from the
    ones it was written against (DAQP 0.5.0) counts as shipping no DAQP."""
    import shutil

    import casadi

    import kneeaan.mpc.settings as mpc_settings

    include, archive = mpc_settings.casadi_daqp_files()
    fake = tmp_path / "casadi"
    shutil.copytree(include / "daqp", fake / "include" / "daqp")
    shutil.copy(archive, fake / "libdaqpstat.a")
    monkeypatch.setattr(casadi, "__file__", str(fake / "__init__.py"))
    probe = mpc_settings.casadi_daqp_files.__wrapped__  # not the cached answer
    assert probe() == (fake / "include", fake / "libdaqpstat.a")
    types_h = fake / "include" / "daqp" / "types.h"
    types_h.write_text(types_h.read_text() + "\n/* another DAQP */\n")
    assert probe() is None
    (fake / "include" / "daqp" / "types.h").unlink()
    assert probe() is None


def test_auto_takes_the_sparse_qp_when_casadi_ships_no_daqp(monkeypatch):
    """A casadi build without DAQP's headers or library: ``auto`` runs qrqp rather than
    failing to build; an explicit ``daqp`` still says what is missing when built."""
    import kneeaan.mpc.settings as mpc_settings

    assert mpc_settings.casadi_daqp_files() is not None  # this machine's casadi carries it
    monkeypatch.setattr(mpc_settings, "casadi_daqp_files", lambda: None)
    assert MpcSettings(intervals=20).hard_qp_solver == "qrqp"
    assert MpcSettings(intervals=20, qp_solver="daqp").hard_qp_solver == "daqp"


def test_a_prepared_step_is_the_whole_step_bit_for_bit(mpc_solver):
    """Real-time iteration's split (``MpcSolver.prepare`` before the measurement, the
    feedback in ``solve``, ``complete`` after) gives the whole step's first move, plan,
    cost and status bit for bit, warm-started along random instances (active torque and
    state bounds, τh to ±20 N·m, the measured state jumping). A horizon passed as copies,
    or constants changed after the preparation, make ``solve`` run the whole step."""
    settings = MpcSettings(intervals=N, qp_solver="daqp")
    whole, split = mpc_solver(settings, S1), mpc_solver(settings, S1)
    rng = np.random.default_rng(11)
    fed_back = 0
    for i in range(120):
        theta, theta_dot, theta_ref, tau_h, m = random_instance(rng, settings)
        for solver in (whole, split):
            for buffer, value in zip(solver.parameter_buffers, (theta_ref, tau_h, m),
                                     strict=True):
                buffer[:] = value
        split.prepare()
        copies = i % 10 == 9  # the horizon as arrays of the caller's: not the buffers
        horizon = (theta_ref, tau_h, m) if copies else split.parameter_buffers
        tau_whole = whole.solve(theta, theta_dot, *whole.parameter_buffers)
        tau_split = split.solve(theta, theta_dot, *horizon, prepared=True)
        fed_back += split._unfinished is not None
        if copies:
            assert split._unfinished is None
        a, b = whole.result(), split.result()
        assert a.status == b.status
        np.testing.assert_array_equal([tau_whole, a.cost, a.qp_violation],
                                      [tau_split, b.cost, b.qp_violation])
        for name in ("u_plan", "predicted_theta", "predicted_theta_dot"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert fed_back >= 70, fed_back  # the others: the copies, the plan using slacks
    split.prepare()
    split.set_params(S1)  # the constants may have changed: the preparation is stale
    split.solve(theta, theta_dot, *split.parameter_buffers, prepared=True)
    assert split._unfinished is None


def test_prepare_is_a_no_op_for_the_sparse_qp(mpc_solver):
    solver = mpc_solver(MpcSettings(intervals=N, qp_solver="qrqp"), S1)
    rng = np.random.default_rng(2)
    for _ in range(3):
        inst = random_instance(rng, solver.settings)
        solver.prepare()
        assert solver._prepared is None
        solver.solve(*inst, prepared=True)  # the whole step (qrqp may fail on one: no matter)
        assert solver._unfinished is None and solver.last_solve_time_s > 0


def test_the_phases_refuse_to_run_out_of_order(mpc_solver):
    """The C entry points guard their own order: a preparation serves one feedback, a
    successful feedback one finish (``complete``); out of order they return 1."""
    solver = mpc_solver(MpcSettings(intervals=N, qp_solver="daqp"), S1)
    inst = random_instance(np.random.default_rng(5), solver.settings)
    solver.step(*inst)  # a whole step: the three phases in a row
    source = solver._current
    prepare, feedback, complete = solver._phases[source]
    assert feedback() == 1 and complete() == 1  # nothing prepared, nothing fed back
    assert prepare() == 0 and feedback() == 0
    assert feedback() == 1  # the preparation is used up
    assert complete() == 0 and complete() == 1
