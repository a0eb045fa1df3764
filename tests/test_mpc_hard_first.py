"""The tick's hard-bounded QP and its fallback to the exact-penalty QP (docs/mpc.md)."""

import math

import numpy as np
import pytest

from kneeaan.compiled import codegen
from kneeaan.model import KneeParams
from kneeaan.mpc import MpcSettings, MpcSolver, MpcStatus, ReferenceSolver
from kneeaan.mpc.ocp import OcpStructure, build_ocp, constants_vector, initial_guess, param_layout
from kneeaan.mpc.sqp import (
    INFO_DUAL_RATIO,
    INFO_MAX_SLACK,
    OUTPUT_INFO,
    build_hard_step,
    build_soft_step,
)
from kneeaan.trajectory import SinusoidReference

S1 = KneeParams(0.0377, 0.0207, 1.7536) + KneeParams(0.4315, 0.1676, 14.256)
N = 20
RTI = MpcSettings(intervals=N)
CONVERGED = MpcSettings(intervals=N, max_iterations=60)


def sinusoid_ticks(solver, ticks, *, t0=0.0):
    """``ticks`` warm-started steps on the paper's sinusoid, state on the reference."""
    ref = SinusoidReference()
    offsets = np.arange(N + 1) * RTI.dt_s
    results = []
    for i in range(ticks):
        t = t0 + i * RTI.tick_s
        results.append(solver.step(float(ref.theta(t)), float(ref.theta_dot(t)),
                                   ref.theta(t + offsets), np.zeros(N), np.ones(N)))
    return results


def test_hard_qp_step_is_the_soft_qp_step_whenever_accepted():
    """Same outputs (primal, multipliers in the soft layout) when |λ| ≤ ρ; rejected or
    failed when the step needs a slack."""
    settings = MpcSettings(intervals=10)
    structure = OcpStructure.from_settings(settings)
    ocp = build_ocp(structure)
    soft = build_soft_step(ocp, settings, "soft", max_iter=1000)
    hard = build_hard_step(ocp, settings, "hard", max_iter=1000)
    layout = param_layout(10)
    rng = np.random.default_rng(11)
    accepted = rejected = 0
    failed_soft = []
    # random instances, then one whose human pushes beyond what 25 N·m can hold
    instances = [(rng.uniform(0.05, 1.35), rng.uniform(-1.9, 1.9), rng.uniform(0.0, 1.4),
                  rng.uniform(-20, 20), rng.uniform(0, 1)) for _ in range(10)]
    instances.append((0.7, 1.95, 0.7, 40.0, 1.0))
    for theta, theta_dot, theta_ref, tau_h, mode_weight in instances:
        p = np.zeros(structure.n_p)
        p[0], p[1] = theta, theta_dot
        p[layout.theta_ref] = theta_ref
        p[layout.tau_h_hat] = tau_h
        p[layout.mode_weight] = mode_weight
        p[layout.constants] = constants_vector(settings, S1)
        w = initial_guess(structure, theta, theta_dot, S1, settings)
        lam_w, lam_g = np.zeros(structure.n_w), np.zeros(structure.n_g)
        try:
            for _ in range(30):
                w, lam_w, lam_g = (np.asarray(v).ravel() for v in soft(w, lam_w, lam_g, p)[:3])
        except RuntimeError:
            continue  # a cycling cold soft QP: not this test's subject
        p[0] += 0.003  # the next tick's measurement
        soft_out = [np.asarray(v).ravel() for v in soft(w, lam_w, lam_g, p)]
        try:
            hard_out = [np.asarray(v).ravel() for v in hard(w, lam_w, lam_g, p)]
        except RuntimeError:
            rejected += 1  # infeasible without slacks
            if soft_out[OUTPUT_INFO][INFO_MAX_SLACK] <= 1e-9:
                failed_soft.append(theta)
            continue
        if hard_out[OUTPUT_INFO][INFO_DUAL_RATIO] > 1.0:
            rejected += 1
            continue
        accepted += 1
        for a, b in zip(hard_out[:3], soft_out[:3], strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-8)
    assert accepted >= 6 and rejected >= 1, (accepted, rejected)
    assert not failed_soft, failed_soft


def test_compiled_warm_ticks_agree_with_interpreted(monkeypatch, mpc_solver):
    """The hot path's generated C against casadi's interpreter (a product with a 0/1
    matrix once generated wrong C in casadi 3.8)."""
    compiled = mpc_solver(RTI, S1)
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        interpreted = MpcSolver.build(RTI, S1)
    a = sinusoid_ticks(compiled, 6, t0=0.3)
    b = sinusoid_ticks(interpreted, 6, t0=0.3)
    assert compiled.soft_solves == interpreted.soft_solves == 0  # all hard
    for x, y in zip(a, b, strict=True):
        assert x.status is MpcStatus.OK and y.status is MpcStatus.OK
        np.testing.assert_allclose(x.u_plan, y.u_plan, rtol=0, atol=1e-9)
        np.testing.assert_allclose(x.predicted_theta_dot, y.predicted_theta_dot, rtol=0,
                                   atol=1e-9)


def test_resisting_human_beyond_the_torque_limit_uses_slacks_then_returns_to_hard(
        mpc_solver):
    """τ̂h = 40 N·m pushing past θ̇max against a 25 N·m actuator: the hard-bounded problem
    is infeasible, the exact-penalty one is solved (matching IPOPT), and once the bounds can
    be held again the ticks go back to the hard QP."""
    theta_ref = np.full(N + 1, 0.7)
    pushing = (0.7, 1.95, theta_ref, np.full(N, 40.0), np.ones(N))
    converged = mpc_solver(CONVERGED, S1)
    mine = converged.step(*pushing)
    truth = ReferenceSolver(CONVERGED, S1).solve(*pushing)
    assert truth.success and mine.status is MpcStatus.OK
    assert mine.max_state_slack > 1e-3  # θ̇ bound violated: the soft bound at work
    assert mine.tau_e == pytest.approx(-25.0, abs=1e-9)  # braking as hard as allowed
    assert abs(mine.tau_e - truth.tau_e) <= 1e-3
    assert np.max(mine.predicted_theta_dot) > RTI.theta_dot_bounds[1]

    rti = mpc_solver(RTI, S1)
    rti.step(*pushing)
    before = rti.soft_solves
    for _ in range(3):
        result = rti.step(*pushing, shift=False)
        assert result.ok and result.max_state_slack > 1e-3
    assert rti.soft_solves == before + 3  # while slacks are in use: straight to soft
    relaxed = (0.7, 1.95, theta_ref, np.full(N, 35.0), np.ones(N))  # the push eases
    result = rti.step(*relaxed, shift=False)
    assert result.ok and result.max_state_slack == 0.0
    settled = rti.soft_solves
    for _ in range(3):
        assert rti.step(*relaxed, shift=False).ok
    assert rti.soft_solves == settled  # back on the hard QP


def test_tick_qp_iteration_cap_fails_visibly_with_the_last_plan(monkeypatch):
    """A tick whose QP needs more active-set changes than ``qp_max_iter_tick`` is a
    reported failure (NaN torque, last good plan), not a long or silent solve."""
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    capped = RTI.model_copy(update={"qp_max_iter_tick": 1})
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        solver = MpcSolver.build(capped, S1)
    theta_ref = np.full(N + 1, 0.7)
    good = solver.step(0.7, 0.0, theta_ref, np.zeros(N), np.ones(N))  # cold: qp_max_iter
    assert good.ok
    # far away: torque bounds become active all over the plan
    bad = solver.step(0.1, -1.5, np.full(N + 1, 1.3), np.full(N, -20.0), np.ones(N))
    assert bad.status is MpcStatus.QP_FAILURE and not bad.ok and math.isnan(bad.tau_e)
    np.testing.assert_array_equal(bad.u_plan, good.u_plan)
    assert bad.planned_torque(bad.plan_age_s) == good.u_plan[0]


@pytest.fixture(scope="module")
def capped_interpreted():
    """An interpreted solver whose tick QPs may make one active-set change: a far-away
    instance fails genuinely (qrqp's iteration limit), a nearby one does not."""
    capped = RTI.model_copy(update={"qp_max_iter_tick": 1})
    mp = pytest.MonkeyPatch()
    mp.setattr(codegen, "find_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        solver = MpcSolver.build(capped, S1)
    mp.undo()
    return solver


NEAR = (0.7, 0.0, np.full(N + 1, 0.7), np.zeros(N), np.ones(N))
FAR = (0.1, -1.5, np.full(N + 1, 1.3), np.full(N, -20.0), np.ones(N))


@pytest.mark.parametrize("extra_ticks", [0, 1])  # the good solution in either buffer set
def test_a_failed_tick_leaves_the_last_good_solution_as_warm_start(capped_interpreted,
                                                                   extra_ticks):
    """After a failed tick (soft QP and its retry with cold multipliers failing too) the
    next tick warm-starts from the last good solution, intact: on the converged instance
    it is the same solution again, in one warm iteration (no cold solve)."""
    solver = capped_interpreted
    solver.reset()
    good = solver.step(*NEAR)  # cold, converged
    for _ in range(extra_ticks):
        good = solver.step(*NEAR, shift=False)
    assert good.ok
    bad = solver.step(*FAR)
    assert bad.status is MpcStatus.QP_FAILURE
    again = solver.step(*NEAR, shift=False)
    assert again.status is MpcStatus.OK and again.iterations == 1
    np.testing.assert_allclose(again.u_plan, good.u_plan, rtol=0, atol=1e-9)
    np.testing.assert_allclose(again.predicted_theta, good.predicted_theta, rtol=0, atol=1e-9)


def test_a_warm_start_that_keeps_failing_is_left_for_a_cold_solve(capped_interpreted):
    """``cold_restart_after`` failed ticks in a row, then the next step is converged from a
    cold start (the iteration limit of cold solves applies) and succeeds; the failed ticks
    report the last good plan at its age."""
    solver = capped_interpreted
    solver.reset()
    good = solver.step(*NEAR)
    limit = solver.settings.cold_restart_after
    failed = [solver.step(*FAR) for _ in range(limit)]
    assert all(r.status is MpcStatus.QP_FAILURE for r in failed)
    assert [r.plan_age_s for r in failed] == pytest.approx(
        [(i + 1) * RTI.tick_s for i in range(limit)])
    assert all(np.array_equal(r.u_plan, good.u_plan) for r in failed)
    restarted = solver.step(*FAR)
    assert restarted.status is MpcStatus.OK and restarted.iterations > 1
    check = solver.step(*FAR, shift=False)  # warm again, on the converged solution
    assert check.status is MpcStatus.OK and check.iterations == 1
    np.testing.assert_allclose(check.u_plan, restarted.u_plan, rtol=0, atol=1e-8)
