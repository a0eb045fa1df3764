"""The compiled MPC against a converged IPOPT solve of the same problem (issue 4)."""

import math
from dataclasses import asdict

import numpy as np
import pytest

from kneeaan.compiled import codegen
from kneeaan.errors import ConfigError, SolverError
from kneeaan.model import KneeParams
from kneeaan.mpc import MpcSettings, MpcSolver, MpcStatus, ReferenceSolver
from kneeaan.mpc.ocp import CONSTANTS, OcpStructure, build_ocp, param_layout
from kneeaan.trajectory import SinusoidReference

S1 = KneeParams(0.0377, 0.0207, 1.7536) + KneeParams(0.4315, 0.1676, 14.256)
N = 20
CONVERGED = MpcSettings(intervals=N, max_iterations=60)
RTI = MpcSettings(intervals=N)


@pytest.fixture(scope="module")
def converged(mpc_solver):
    return mpc_solver(CONVERGED, S1)


@pytest.fixture(scope="module")
def reference():
    return ReferenceSolver(CONVERGED, S1)


def random_instance(rng, settings):
    """A random instance: state inside (or, at times, at) the bounds, a random smooth
    reference, human torque up to ±20 N·m, m in [0, 1]."""
    n = settings.intervals
    theta = rng.uniform(0.05, 1.35)
    theta_dot = rng.uniform(-1.9, 1.9)
    t = np.arange(n + 1) * settings.dt_s
    theta_ref = rng.uniform(0.0, 1.4) + rng.uniform(-0.5, 0.5) * np.sin(
        2 * np.pi * rng.uniform(0.1, 2.0) * t + rng.uniform(0, 2 * np.pi))
    tau_h = rng.uniform(-20, 20) + rng.uniform(-5, 5) * np.cos(2 * np.pi * t[:-1])
    mode_weight = np.clip(rng.uniform(-0.2, 1.2) + rng.normal(0, 0.2, n), 0.0, 1.0)
    return theta, theta_dot, theta_ref, tau_h, mode_weight


def check_bounds(result, settings):
    lo, hi = settings.tau_bounds
    assert np.all(result.u_plan >= lo) and np.all(result.u_plan <= hi)
    assert lo <= result.tau_e <= hi


def test_converged_first_move_matches_ipopt_on_random_instances(converged, reference):
    rng = np.random.default_rng(4)
    active_tau = active_state = failures = 0
    for _ in range(25):
        inst = random_instance(rng, CONVERGED)
        converged.reset()
        mine = converged.step(*inst)
        truth = reference.solve(*inst)
        assert truth.success
        if not mine.ok:
            # Known limitation (docs/mpc.md): qrqp can cycle on a degenerate active set of
            # the exact-penalty problem. It must then say so, never hand out a torque.
            failures += 1
            assert math.isnan(mine.tau_e)
            continue
        assert mine.status is MpcStatus.OK, mine.status
        assert abs(mine.tau_e - truth.tau_e) <= 1e-3, (mine.tau_e, truth.tau_e)
        assert mine.cost == pytest.approx(truth.cost, rel=1e-6, abs=1e-6)
        check_bounds(mine, CONVERGED)
        active_tau += np.any(np.abs(np.abs(truth.u_plan) - 25.0) < 1e-6)
        # state bounds hold to 1e-6 wherever the hard-bounded problem is feasible, which
        # the exact penalty reveals: the reference needs no slack there.
        lo, hi = CONVERGED.theta_bounds
        dlo, dhi = CONVERGED.theta_dot_bounds
        th, thd = mine.predicted_theta[1:], mine.predicted_theta_dot[1:]
        viol = max(np.max(lo - th), np.max(th - hi), np.max(dlo - thd), np.max(thd - dhi))
        truth_viol = max(np.max(lo - truth.predicted_theta[1:]),
                         np.max(truth.predicted_theta[1:] - hi),
                         np.max(dlo - truth.predicted_theta_dot[1:]),
                         np.max(truth.predicted_theta_dot[1:] - dhi))
        if truth_viol < 1e-9:
            assert viol <= 1e-6
        active_state += viol > -1e-6
    # the random set really exercises active torque and state bounds
    assert active_tau >= 3 and active_state >= 3, (active_tau, active_state)
    assert failures <= 1


def test_rti_cost_within_1e4_after_a_few_warm_started_ticks(mpc_solver, reference):
    rti = mpc_solver(RTI, S1)
    rng = np.random.default_rng(7)
    for _ in range(10):
        inst = random_instance(rng, RTI)
        rti.reset()
        # converge a nearby instance first (as before the loop), then warm-start on this one
        theta, theta_dot, theta_ref, tau_h, m = inst
        rti.step(theta + 0.01, theta_dot, theta_ref, tau_h * 0.9, m)
        for _ in range(4):
            result = rti.step(*inst, shift=False)
        assert result.status is MpcStatus.OK
        truth = reference.solve(*inst)
        mine = reference.objective_of_plan(result.u_plan, *inst)
        assert (mine - truth.objective) / truth.objective <= 1e-4
        check_bounds(result, RTI)


def test_human_torque_in_model_and_gravity_reference_change_the_answer(mpc_solver):
    n = N
    theta_ref = np.full(n + 1, 0.7)
    args = (0.7, 0.0, theta_ref, np.full(n, 8.0), np.ones(n))
    paper = mpc_solver(CONVERGED, S1).step(*args)
    blind = mpc_solver(CONVERGED.model_copy(update={"human_torque_in_model": False}),
                       S1).step(*args)
    # holding 0.7 rad needs τg·sin(0.7) in total; with τ̂h in the model the MPC gives 8 N·m less
    assert blind.tau_e - paper.tau_e == pytest.approx(8.0, abs=0.5)
    zero_m = np.zeros(n)
    # wide state bounds: the leg may fall freely (the θ̇ bound would otherwise brake it)
    wide = dict(theta_bounds=(-3.0, 3.0), theta_dot_bounds=(-50.0, 50.0))
    gravity = CONVERGED.model_copy(update={"torque_reference": "gravity", **wide})
    carried = mpc_solver(gravity, S1).step(0.7, 0.0, theta_ref, np.zeros(n), zero_m)
    dropped = mpc_solver(CONVERGED.model_copy(update=wide), S1).step(
        0.7, 0.0, theta_ref, np.zeros(n), zero_m)
    braked = mpc_solver(CONVERGED, S1).step(0.7, 0.0, theta_ref, np.zeros(n), zero_m)
    # m = 0: the paper's cost lets go of the leg, the gravity reference carries it, and
    # with the default θ̇ bound the MPC brakes the fall (torque > 0 though m = 0)
    assert abs(dropped.tau_e) < 1e-6
    assert braked.tau_e > 0.5 and braked.max_state_slack < 1e-6
    assert carried.tau_e == pytest.approx(S1.gravity_torque * math.sin(0.7), rel=1e-3)


def test_nonfinite_measurement_is_reported_with_last_good_plan(mpc_solver):
    solver = mpc_solver(RTI, S1)
    ref = SinusoidReference()
    offsets = np.arange(N + 1) * RTI.dt_s
    good = solver.step(0.2, 0.0, ref.theta(offsets), np.zeros(N), np.ones(N))
    assert good.ok
    bad = solver.step(math.nan, 0.0, ref.theta(0.002 + offsets), np.zeros(N), np.ones(N))
    assert bad.status is MpcStatus.NONFINITE and not bad.ok and math.isnan(bad.tau_e)
    assert bad.plan_age_s == pytest.approx(RTI.tick_s)
    np.testing.assert_array_equal(bad.u_plan, good.u_plan)
    assert bad.planned_torque(bad.plan_age_s) == good.u_plan[0]
    # the warm start survives the failure
    again = solver.step(0.2, 0.0, ref.theta(0.004 + offsets), np.zeros(N), np.ones(N))
    assert again.ok


def test_second_build_loads_the_cached_library(mpc_solver, mpc_cache_dir):
    """Other model parameters are runtime constants: the second build compiles nothing
    (no compile notice) and loads the first one's library."""
    first = mpc_solver(RTI, S1)
    compiled = []
    second = MpcSolver.build(RTI, KneeParams(0.05, 0.03, 2.0), cache_dir=mpc_cache_dir,
                             on_compile=compiled.append)
    assert compiled == []
    assert second.library == first.library and second.backend == "compiled"
    # a different structure has a different key
    other = codegen.cache_key("x", asdict(OcpStructure.from_settings(RTI.model_copy(
        update={"intervals": 10}))), "cc", ("-O2",))
    assert other != codegen.cache_key("x", asdict(OcpStructure.from_settings(RTI)), "cc",
                                      ("-O2",))


def test_interpreted_fallback_warns_and_agrees(monkeypatch, converged):
    small = MpcSettings(intervals=N, max_iterations=60)
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        interpreted = MpcSolver.build(small, S1)
    assert interpreted.backend == "interpreted"
    inst = random_instance(np.random.default_rng(1), small)
    converged.reset()
    a, b = interpreted.step(*inst), converged.step(*inst)
    assert a.status is MpcStatus.OK
    assert a.tau_e == pytest.approx(b.tau_e, abs=1e-9)


def test_settings_reject_bad_values():
    from kneeaan.config import validate
    with pytest.raises(ConfigError, match="theta_bounds"):
        validate(MpcSettings, {"theta_bounds": [1.0, 0.5]}, "mpc")
    with pytest.raises(ConfigError, match="torque_reference"):
        validate(MpcSettings, {"torque_reference": "weight"}, "mpc")
    with pytest.raises(ConfigError, match="w_thetaa"):
        validate(MpcSettings, {"w_thetaa": 1.0}, "mpc")


def test_model_equation_sign_in_the_ocp():
    """θ̈ = (τe + τh − Bθ̇ − τg sin θ)/J (DESIGN §1.1), not the paper's printed constraint."""
    import casadi as ca
    ocp = build_ocp(OcpStructure(2, 1, "zero", True))
    g = ca.Function("g", [ocp.w, ocp.p], [ocp.g])
    w = np.zeros(12)
    w[2] = 5.0  # u_0
    p = np.zeros(ocp.p.shape[0])
    p[0] = 0.3
    w[0] = 0.3
    consts = dict(inertia=1.0, damping=0.0, gravity_torque=0.0, dt_s=0.01, w_theta=1e4,
                  w_tau=0.1, terminal_weight=0.0, slack_penalty=1e3, theta_min=0.0,
                  theta_max=1.4, theta_dot_min=-2.0, theta_dot_max=2.0, tau_min=-25.0,
                  tau_max=25.0, shift_fraction=0.2, tracking_decades=0.0,
                  human_torque_exponent=0.0)
    p[param_layout(2).constants] = [consts[name] for name in CONSTANTS]
    residual = np.asarray(g(w, p)).ravel()
    # x_1 = 0 in w, so the continuity residual is F(x_0, u_0): θ̇ grows by u·dt/J = +0.05
    assert residual[1] == pytest.approx(0.05, rel=1e-9)


def test_parameter_buffers_filled_in_place_give_the_same_steps(mpc_solver):
    """The control law fills the solver's parameter views and passes them back (no copy):
    the same plans as passing separate arrays, tick after tick."""
    rng = np.random.default_rng(12)
    by_copy, in_place = mpc_solver(RTI, S1), mpc_solver(RTI, S1)
    theta_ref_v, tau_h_v, m_v = in_place.parameter_buffers
    assert theta_ref_v.shape == (N + 1,) and tau_h_v.shape == m_v.shape == (N,)
    for _ in range(30):
        theta, theta_dot, theta_ref, tau_h, m = random_instance(rng, RTI)
        a = by_copy.step(theta, theta_dot, theta_ref, tau_h, m)
        theta_ref_v[:], tau_h_v[:], m_v[:] = theta_ref, tau_h, m
        b = in_place.step(theta, theta_dot, theta_ref_v, tau_h_v, m_v)
        assert a.status == b.status
        if a.ok:
            assert a.tau_e == b.tau_e and np.array_equal(a.u_plan, b.u_plan)


def test_solve_then_result_is_step_and_a_failure_keeps_the_unbuilt_good_plan(mpc_solver):
    """``solve`` (the tick's critical part) + ``result`` (after the command) = ``step``;
    a failure after good solves whose results were never built still reports the last
    good plan, as ``step`` does."""
    ref = SinusoidReference()
    offsets = np.arange(N + 1) * RTI.dt_s
    one, two = mpc_solver(RTI, S1), mpc_solver(RTI, S1)
    with pytest.raises(SolverError, match="no MPC step"):
        two.result()
    plans = []
    for k in range(6):
        args = (0.2 + 0.01 * k, 0.1, ref.theta(0.002 * k + offsets), np.zeros(N), np.ones(N))
        a = one.step(*args)
        tau = two.solve(*args)
        assert tau == a.tau_e and two.last_status is a.status
        if k % 2:  # every other result is never asked for
            b = two.result()
            assert b is two.result()  # built once
            assert np.array_equal(b.u_plan, a.u_plan) and b.cost == a.cost
        plans.append(a.u_plan)
    bad_args = (math.nan, 0.0, ref.theta(0.02 + offsets), np.zeros(N), np.ones(N))
    bad_a = one.step(*bad_args)
    assert math.isnan(two.solve(*bad_args)) and two.last_status is MpcStatus.NONFINITE
    bad_b = two.result()
    assert bad_b.status is bad_a.status and np.array_equal(bad_b.u_plan, plans[-1])
    assert np.array_equal(bad_a.u_plan, plans[-1])
    # three more failures: a cold restart reuses a set, the last good plan survives it
    for _ in range(4):
        two.solve(*bad_args)
    assert np.array_equal(two.result().u_plan, plans[-1])
