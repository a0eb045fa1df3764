"""The compliance dial (issue 13): the tracking-weight mapping, the torque references, the work
metrics, the virtual person who assists like a person (item 6) and, in closed loop on
paper-S1, pS as a dial, passive staying passive and the leg never dropping."""

import math

import casadi as ca
import numpy as np
import pytest

from kneeaan.control.law import LawConfig
from kneeaan.hardware.sim import load_virtual_subject
from kneeaan.mpc.ocp import (
    CONSTANTS,
    OcpStructure,
    build_ocp,
    human_torque_factor,
    param_layout,
    tracking_factor,
)
from kneeaan.report.metrics import work_terms
from kneeaan.report.sweep import distinguishable_levels
from kneeaan.workflows.dial import YIELD_SIGN, measure, transparent_run

S1 = load_virtual_subject("paper-S1")


def test_tracking_factor_is_the_papers_m_at_zero_decades_and_spans_decades_otherwise():
    m = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(tracking_factor(m, 0.0), m)
    f = tracking_factor(m, 3.0)
    assert f[0] == 0.0 and f[-1] == 1.0
    assert np.all(np.diff(f) > 0)  # monotonic: more m, stiffer
    assert f[5] == pytest.approx(0.5 * 10 ** -1.5)


def _ocp_parameters(ocp, n: int, tau_h: float, decades: float, m: float,
                    exponent: float = 0.0) -> np.ndarray:
    layout = param_layout(n)
    p = np.zeros(ocp.p.shape[0])
    consts = dict.fromkeys(CONSTANTS, 0.0)
    consts.update(inertia=1.0, gravity_torque=10.0, dt_s=0.01, w_theta=1e4, w_tau=0.1,
                  theta_max=1.4, theta_dot_min=-2, theta_dot_max=2, tau_min=-25,
                  tau_max=25, tracking_decades=decades, human_torque_exponent=exponent)
    p[layout.constants] = [consts[k] for k in CONSTANTS]
    p[layout.tau_h_hat] = tau_h
    p[layout.mode_weight] = m
    return p


def _ocp_terms(torque_reference: str, tau_h: float, theta: float, decades: float, m: float):
    """The OCP's torque residual of stage 0 and its tracking weight, at u_0 = 0."""
    n = 2
    ocp = build_ocp(OcpStructure(n, 1, torque_reference, True))
    p = _ocp_parameters(ocp, n, tau_h, decades, m)
    w = np.zeros(ocp.w.shape[0])
    w[0] = theta
    f = ca.Function("terms", [ocp.w, ocp.p], [ocp.residuals, ocp.residual_weights])
    residuals, weights = (np.asarray(x).ravel() for x in f(w, p))
    return residuals[1], weights[0]


def _predicted_velocity_gain(tau_h: float, m: float, decades: float, exponent: float,
                             reference_step: float = 0.01) -> float:
    """θ̇ at the end of the first interval from rest at θ = 0, u = 0 (rad/s): what the
    OCP's dynamics make of the person's torque, with the reference moving by
    ``reference_step`` rad over the interval."""
    n = 2
    ocp = build_ocp(OcpStructure(n, 1, "zero", True))
    p = _ocp_parameters(ocp, n, tau_h, decades, m, exponent)
    p[param_layout(n).theta_ref] = reference_step * np.arange(n + 1)
    f = ca.Function("g", [ocp.w, ocp.p], [ocp.g])
    w = np.zeros(ocp.w.shape[0])
    return float(np.asarray(f(w, p)).ravel()[1])  # F(x0, u0)[θ̇] − θ̇_1 with θ̇_1 = 0


def test_the_mpcs_prediction_carries_the_persons_torque_as_far_as_it_tracks():
    # k = 0: the paper's model, the whole τ̂h at every m
    full = _predicted_velocity_gain(5.0, 1.0, 3.0, 0.0)
    assert full == pytest.approx(5.0 * 0.01, rel=0.02)  # τ̂h/J·dt with J = 1, B = 0
    assert _predicted_velocity_gain(5.0, 0.3, 3.0, 0.0) == pytest.approx(full)
    # k > 0, a torque with the reference's motion (assisting): φ(m)^k of it, all of it
    # at m = 1, less as m falls
    for m in (1.0, 0.5, 0.2):
        share = tracking_factor(m, 3.0) ** 0.25
        assert _predicted_velocity_gain(5.0, m, 3.0, 0.25) == pytest.approx(share * full)
    # a torque against the reference's motion (a resisting person) stays whole
    assert _predicted_velocity_gain(5.0, 0.2, 3.0, 0.25, -0.01) == pytest.approx(full)
    assert _predicted_velocity_gain(-5.0, 0.2, 3.0, 0.25, 0.01) == pytest.approx(-full)
    assert human_torque_factor(1.0, 0.25) == 1.0
    assert human_torque_factor(0.0, 0.0) == 1.0 and human_torque_factor(0.0, 0.25) < 1e-2


def test_torque_references_in_the_ocp():
    theta = 0.5
    gravity = 10.0 * math.sin(theta)
    assert _ocp_terms("zero", 5.0, theta, 0.0, 1.0)[0] == pytest.approx(0.0)
    assert _ocp_terms("gravity", 5.0, theta, 0.0, 1.0)[0] == pytest.approx(-gravity)
    # need = τg sin θ − τ̂h, limited to the torque bounds
    assert _ocp_terms("need", 5.0, theta, 0.0, 1.0)[0] == pytest.approx(-(gravity - 5.0))
    assert _ocp_terms("need", -40.0, theta, 0.0, 1.0)[0] == pytest.approx(-25.0)
    # the tracking weight is the mapped m
    assert _ocp_terms("zero", 0.0, theta, 3.0, 0.5)[1] == pytest.approx(0.5 * 10 ** -1.5)


@pytest.mark.parametrize("name, safe_value", [("tracking_weight_decades", 3.0),
                                              ("human_torque_tracking_exponent", 0.25)])
def test_presets_set_the_dial_settings_and_the_mpc_copy_follows(name, safe_value):
    assert getattr(LawConfig(preset="paper").mpc, name) == 0.0  # the paper's equations
    safe = LawConfig()
    assert getattr(safe, name) == getattr(safe.mpc, name) == safe_value
    assert getattr(LawConfig(**{name: 1.5}).mpc, name) == 1.5
    with pytest.raises(ValueError, match=name):
        LawConfig(**{name: 1.0}, mpc={name: 2.0})


def test_work_terms_count_braking_and_the_persons_positive_work():
    t = np.arange(5) * 0.5
    control = {"t": t, "theta_dot": np.array([1.0, 1.0, -1.0, -1.0, 2.0]),
               "tau_e": np.array([-2.0, 3.0, 4.0, -1.0, 0.0]),
               "tau_h_hat": np.zeros(5), "sim_tau_h": np.array([5.0, 5.0, -1.0, 1.0, 0.0])}
    braking, human = work_terms(control, np.ones(5, bool), 0.5)
    assert braking == pytest.approx((-2.0 - 4.0) * 0.5)
    assert human == pytest.approx((5.0 + 5.0 + 1.0) * 0.5)
    # without the truth, τ̂h
    control["sim_tau_h"] = np.full(5, np.nan)
    control["tau_h_hat"] = np.ones(5)
    assert work_terms(control, np.ones(5, bool), 0.5)[1] == pytest.approx(4.0 * 0.5)


def test_distinguishable_levels_need_separated_ranges():
    assert distinguishable_levels([[0.0, 0.01], [0.02, 0.03], [0.025, 0.05], [0.06]]) == 3
    assert distinguishable_levels([[0.0], [0.0]]) == 1
    assert distinguishable_levels([]) == 0


# ---------------------------------------------------------------- closed loop (paper-S1)
DURATION_S, SKIP_S = 8.0, 2.0


@pytest.fixture(scope="module")
def ps_dial():
    """ER and FR at pS = 0, 0.5, 1 under `safe` (seed 1)."""
    return {(cond, p_s): measure(S1, cond, p_s=p_s, seed=1, duration_s=DURATION_S,
                                 skip_s=SKIP_S)
            for cond in ("ER", "FR") for p_s in (0.0, 0.5, 1.0)}


@pytest.mark.parametrize("cond", ["ER", "FR"])
def test_raising_ps_lowers_the_torque_the_resisting_person_meets(ps_dial, cond):
    points = [ps_dial[cond, p_s] for p_s in (0.0, 0.5, 1.0)]
    # the torque the robot adds to gravity support against the person: ER pushes the leg up
    # against the person (τe above the support), FR pushes it down (τe below it)
    met = [-YIELD_SIGN[cond] * p.mean_tau_e_nm for p in points]
    assert met[0] > met[1] > met[2], met
    # and the leg yields more, level by level
    yielding = [[YIELD_SIGN[cond] * p.median_error_rad] for p in points]
    assert distinguishable_levels(yielding) == 3, yielding


@pytest.mark.parametrize("cond", ["ER", "FR"])
def test_the_leg_never_drops_under_safe_for_any_ps(ps_dial, cond):
    for p_s in (0.0, 0.5, 1.0):
        p = ps_dial[cond, p_s]
        assert 0.0 < p.theta_min and p.theta_max < 1.4, (p_s, p.theta_min, p.theta_max)
        assert p.max_abs_theta_dot <= 2.0, (p_s, p.max_abs_theta_dot)
        assert "safe-stop" not in p.events


@pytest.fixture(scope="module")
def pa_dial():
    """EA and FA at pA = 0, 0.25, 0.5 under `safe` (pS = 1, seed 1), as long as the
    benchmark's runs (the first extensions, while the person learns their effort, left out)."""
    return {(cond, p_a): measure(S1, cond, p_a=p_a, p_s=1.0, seed=1, duration_s=12.0,
                                 skip_s=4.0)
            for cond in ("EA", "FA") for p_a in (0.0, 0.25, 0.5)}


@pytest.mark.parametrize("cond", ["EA", "FA"])
def test_the_robot_yields_to_an_assisting_person_as_pa_rises_to_the_papers_point(pa_dial,
                                                                                 cond):
    """Issue 13 (items 1 and 4 in part): at pA = 0 the robot holds the reference against the
    person who assists; raising pA to the paper's 0.5 lets them take the leg ahead, step by
    step, and in extension the robot then brakes little of their work. (The regulating
    person eases off once the robot carries the leg, so above 0.5 the error does not keep
    rising: docs/control.md.)"""
    ahead = [YIELD_SIGN[cond] * pa_dial[cond, p_a].median_error_rad for p_a in (0, 0.25, 0.5)]
    assert abs(ahead[0]) <= 0.02, ahead
    assert ahead[0] < ahead[1] < ahead[2] and ahead[2] >= 0.025, ahead
    point = pa_dial[cond, 0.5]
    assert point.max_abs_theta_dot <= 2.0 and "safe-stop" not in point.events, point
    if cond == "EA":
        assert point.braking_share <= 0.1, point


@pytest.mark.parametrize("preset", ["paper", "safe"])
def test_passive_stays_passive_for_every_pa_and_ps(preset):
    for p_a, p_s in ((0.0, 0.0), (1.0, 1.0)):
        p = measure(S1, "R", preset=preset, p_a=p_a, p_s=p_s, seed=2,
                    duration_s=DURATION_S, skip_s=SKIP_S)
        assert p.median_abs_error_rad <= 0.03 and p.rms_error_rad <= 0.05, (p_a, p_s, p)


@pytest.mark.parametrize("name", ["paper-S1", "paper-S2"])
@pytest.mark.parametrize("cond", ["EA", "FA"])
def test_an_assisting_person_moves_a_yielding_robots_leg_ahead_at_a_human_speed(name, cond):
    """Item 6: with the robot transparent in the assisted phase the person takes the leg
    ahead of the reference, regulating their own movement: no run into the end stops (the
    person who only pushed reached them at 4.7–6.6 rad/s)."""
    run = transparent_run(load_virtual_subject(name), cond, seed=3)
    ahead = YIELD_SIGN[cond] * run["median_error_rad"]
    assert 0.01 < ahead < 0.15, run
    assert run["max_abs_theta_dot"] < 3.0, run
    assert 0.0 < run["theta_min"] and run["theta_max"] < 1.5, run
