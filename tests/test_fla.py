"""FLA: the paper's equations value by value, and the properties the paper states."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from kneeaan.errors import ConfigError
from kneeaan.fla import (
    Gaussian,
    MembershipSettings,
    ModeDetector,
    Sigmoid,
    assistance_mode,
)


def paper_fla(tau, vel, p_a=0.5, p_s=1.0):
    """The paper's equations written out independently (Table of membership functions)."""
    def sig(x, a, c):
        return 1.0 / (1.0 + math.exp(-a * (x - c)))

    fn_t, fp_t = sig(tau, -4, -1), sig(tau, 4, 1)
    fn_v, fp_v = sig(vel, -20, -0.1), sig(vel, 20, 0.1)
    fz_v = math.exp(-(vel - 0) ** 2 / (2 * 0.1 ** 2))
    mu_a = fn_t * fn_v + fp_t * fp_v
    mu_s = fn_t * (fz_v + fp_v) + fp_t * (fz_v + fn_v)
    mu_a, mu_s = min(max(mu_a, 0), 1), min(max(mu_s, 0), 1)
    m = min(max(1 - (p_a * mu_a + p_s * mu_s), 0), 1)
    return mu_a, mu_s, m


GRID_T = np.linspace(-8, 8, 33)
GRID_V = np.linspace(-1.2, 1.2, 25)


def test_vectorised_matches_equations_on_grid():
    tt, vv = np.meshgrid(GRID_T, GRID_V)
    got = assistance_mode(tt, vv)
    expected = np.vectorize(paper_fla)(tt, vv)
    for g, e in zip((got.mu_a, got.mu_s, got.mode_weight), expected, strict=True):
        np.testing.assert_allclose(g, e, rtol=0, atol=1e-12)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_scalar_and_horizon_paths_match_equations_at_random_points(compiled, mpc_cache_dir):
    rng = np.random.default_rng(0)
    tau = rng.uniform(-20, 20, 400)
    vel = rng.uniform(-2, 2, 400)
    for p_a, p_s in ((0.5, 1.0), (0.2, 0.7), (1.0, 0.0)):
        det = ModeDetector(p_a, p_s, horizon_steps=400, compiled=compiled,
                           cache_dir=mpc_cache_dir)
        assert det.backend == ("compiled" if compiled else "numpy")
        det.evaluate_horizon(tau, vel)
        for i in range(400):
            e = paper_fla(tau[i], vel[i], p_a, p_s)
            assert det.evaluate(tau[i], vel[i]) == pytest.approx(e, abs=1e-12)
            assert (det.mu_a[i], det.mu_s[i], det.mode_weight[i]) == pytest.approx(e, abs=1e-12)


def test_known_values():
    # relaxed, no reference motion: μA ≈ 0, μS small (the paper: both "set to zero")
    r = assistance_mode(0.0, 0.0)
    e = 1 / (1 + math.exp(4))  # f^N(0) = f^P(0)
    assert float(r.mu_a) == pytest.approx(e * 2 / (1 + math.exp(2)), abs=1e-12)
    assert float(r.mu_s) == pytest.approx(2 * e * (1 + 1 / (1 + math.exp(2))), abs=1e-12)
    # strong cooperation: μA → 1, m → 1 − pA
    r = assistance_mode(8.0, 0.6)
    assert float(r.mu_a) == pytest.approx(1.0, abs=1e-3)
    assert float(r.mode_weight) == pytest.approx(0.5, abs=1e-3)
    # strong resistance: μS → 1, m → 0
    r = assistance_mode(-8.0, 0.6)
    assert float(r.mu_s) == pytest.approx(1.0, abs=1e-3)
    assert float(r.mode_weight) == pytest.approx(0.0, abs=1e-3)
    # DESIGN §1.2: at θ̇r = 0.1 the velocity memberships sum above 1 → μS clipped
    raw_mu_s = 1 / (1 + math.exp(-4 * 9)) * (math.exp(-0.5) + 0.5)
    assert raw_mu_s > 1
    assert float(assistance_mode(10.0, -0.1 + 0.0).mu_s) <= 1.0
    assert float(assistance_mode(-10.0, 0.1).mu_s) == 1.0


def test_membership_callables_are_the_formulas():
    x = np.linspace(-3, 3, 11)
    np.testing.assert_allclose(Sigmoid(a=2.0, c=0.5)(x), 1 / (1 + np.exp(-2 * (x - 0.5))))
    np.testing.assert_allclose(Gaussian(sigma=0.3, c=0.2)(x),
                               np.exp(-(x - 0.2) ** 2 / (2 * 0.09)))


def test_membership_validation():
    with pytest.raises(ValidationError, match="sigma"):
        Gaussian(sigma=0.0)
    with pytest.raises(ValidationError):
        Sigmoid(a=0.0, c=1.0)
    with pytest.raises(ValidationError, match="torque_negative.a must be negative"):
        MembershipSettings(torque_negative=Sigmoid(a=4, c=-1))
    with pytest.raises(ValidationError, match="velocity_positive.a must be positive"):
        MembershipSettings(velocity_positive=Sigmoid(a=-20, c=0.1))
    with pytest.raises(ValidationError, match="must not exceed"):
        MembershipSettings(torque_negative=Sigmoid(a=-4, c=2), torque_positive=Sigmoid(a=4, c=1))
    with pytest.raises(ValidationError, match="extra"):
        MembershipSettings.model_validate({"torque_zero": {"sigma": 1}})
    with pytest.raises(ConfigError, match="p_a"):
        assistance_mode(0.0, 0.0, p_a=1.5)
    with pytest.raises(ConfigError, match="p_s"):
        ModeDetector(0.5, -0.1)


def test_custom_membership_changes_result():
    wide = MembershipSettings(velocity_zero=Gaussian(sigma=0.5))
    a = assistance_mode(3.0, 0.3, membership=wide)
    b = assistance_mode(3.0, 0.3)
    assert float(a.mu_s) > float(b.mu_s)


finite_tau = st.floats(-50, 50, allow_nan=False)
finite_vel = st.floats(-5, 5, allow_nan=False)
unit = st.floats(0, 1)


@settings(max_examples=300, deadline=None)
@given(finite_tau, finite_vel, unit, unit)
def test_outputs_in_unit_interval(tau, vel, p_a, p_s):
    r = assistance_mode(tau, vel, p_a=p_a, p_s=p_s)
    for v in (r.mu_a, r.mu_s, r.mode_weight):
        assert 0.0 <= float(v) <= 1.0
    assert float(r.mode_weight) == pytest.approx(
        min(max(1 - p_a * float(r.mu_a) - p_s * float(r.mu_s), 0), 1), abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(2.5, 50), st.floats(0.3, 5))
def test_equal_signs_raise_mu_a_opposite_raise_mu_s(tau_mag, vel_mag):
    for sign in (1, -1):
        same = assistance_mode(sign * tau_mag, sign * vel_mag)
        opposite = assistance_mode(-sign * tau_mag, sign * vel_mag)
        relaxed = assistance_mode(0.0, sign * vel_mag)
        assert float(same.mu_a) > 0.9 and float(same.mu_s) < 0.1
        assert float(opposite.mu_s) > 0.9 and float(opposite.mu_a) < 0.1
        assert float(same.mu_a) > float(relaxed.mu_a)
        assert float(opposite.mu_s) > float(relaxed.mu_s)
        assert float(opposite.mode_weight) < float(same.mode_weight) < 1.0


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.3, 0.3), finite_vel)
def test_relaxed_human_is_passive(tau, vel):
    r = assistance_mode(tau, vel)
    # f^P(0.3) = 1/(1 + e^2.8) ≈ 0.057; the θ̇r memberships sum to at most ≈ 1.11
    assert float(r.mu_a) < 0.06 and float(r.mu_s) < 0.08 and float(r.mode_weight) > 0.9


@settings(max_examples=200, deadline=None)
@given(finite_vel, st.floats(0, 40), st.floats(0, 40))
def test_mu_a_monotone_in_cooperating_torque(vel, t1, t2):
    lo, hi = sorted((t1, t2))
    sign = 1.0 if vel >= 0 else -1.0
    assert float(assistance_mode(sign * hi, vel).mu_a) >= \
        float(assistance_mode(sign * lo, vel).mu_a) - 1e-12


def test_compiled_kernel_bound_to_loop_buffers(mpc_cache_dir):
    """The loop's path: a kernel bound once to persistent buffers follows their contents,
    run-time penalty changes and NaN (kept, as numpy's clip keeps it)."""
    n = 20
    det = ModeDetector(0.5, 1.0, horizon_steps=n, compiled=True, cache_dir=mpc_cache_dir)
    tau, vel, m_out = np.zeros(n), np.zeros(n), np.full(n, -1.0)
    call = det.bind(tau, vel, m_out)
    rng = np.random.default_rng(3)
    for p_a, p_s in ((0.5, 1.0), (0.9, 0.3)):
        det.set_penalties(p_a, p_s)
        tau[:] = rng.uniform(-15, 15, n)
        vel[:] = rng.uniform(-1.5, 1.5, n)
        tau[5] = np.nan
        call()
        ref = assistance_mode(tau, vel, p_a=p_a, p_s=p_s)
        np.testing.assert_allclose(det.mu_a, ref.mu_a, rtol=0, atol=1e-12)
        np.testing.assert_allclose(det.mu_s, ref.mu_s, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m_out, ref.mode_weight, rtol=0, atol=1e-12)
        assert np.isnan(m_out[5]) and np.isnan(det.mu_a[5])
    with pytest.raises(ConfigError, match="contiguous float64"):
        det.bind(np.zeros(n + 1), vel)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_rate_limited_mode_weight(compiled, mpc_cache_dir):
    """rise_offsets: m may fall at once but rise at most r_j by step j, and not above
    m_cap now: m_j = min(m_fla_j, min(m_fla_0, m_cap) + r_j)."""
    n = 20
    rise = 0.1 * np.arange(n) * 0.01  # 0.1 per second over 10 ms steps
    det = ModeDetector(0.5, 1.0, horizon_steps=n, rise_offsets=rise, compiled=compiled,
                       cache_dir=mpc_cache_dir)
    rng = np.random.default_rng(8)
    tau, vel, m_out = np.zeros(n), np.zeros(n), np.zeros(n)
    call = det.bind(tau, vel, m_out)
    limited = 0
    for _ in range(50):
        tau[:] = rng.uniform(-10, 10) + rng.normal(0, 3, n)
        vel[:] = rng.uniform(-1, 1) + rng.normal(0, 0.2, n)
        cap = rng.uniform(0.0, 1.2)
        det.m_cap[0] = cap
        call()
        free = assistance_mode(tau, vel).mode_weight
        expected = np.minimum(free, min(free[0], cap) + rise)
        np.testing.assert_allclose(m_out, expected, rtol=0, atol=1e-12)
        limited += int((expected < free - 1e-9).any())
    assert limited > 10  # the limit acted in many of the draws
    with pytest.raises(ConfigError, match="rise_offsets"):
        ModeDetector(horizon_steps=n, rise_offsets=rise[:-1])
