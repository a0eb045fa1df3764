"""Reference trajectory: the paper's sinusoid, horizon sampling and halting (Appendix, §1.7)."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from kneeaan.errors import DataError
from kneeaan.trajectory import HaltingReference, HaltingSettings, SinusoidReference

DT = 0.002


def test_sinusoid_is_the_papers_equation():
    ref = SinusoidReference()
    t = np.linspace(0, 8, 801)
    np.testing.assert_allclose(ref.theta(t), 0.5 * np.cos(2 * np.pi * 0.25 * t - np.pi) + 0.7)
    assert ref.theta(0.0) == pytest.approx(0.2) and ref.theta(2.0) == pytest.approx(1.2)
    assert (ref.theta_dot(t[(t > 0) & (t < 2)]) > 0).all()  # first half: extension
    h = 1e-5
    np.testing.assert_allclose(ref.theta_dot(t), (ref.theta(t + h) - ref.theta(t - h)) / (2 * h),
                               atol=1e-8)
    np.testing.assert_allclose(ref.theta_ddot(t),
                               (ref.theta_dot(t + h) - ref.theta_dot(t - h)) / (2 * h), atol=1e-7)
    assert ref.period_s == 4.0 and ref.phase(5.0) == pytest.approx(0.25)


def test_horizon_samples_the_reference():
    ref = SinusoidReference(offset_rad=0.6, amplitude_rad=0.3, frequency_hz=0.5)
    theta, theta_dot = ref.horizon(1.3, 21, 0.01)
    t = 1.3 + 0.01 * np.arange(21)
    np.testing.assert_allclose(theta, ref.theta(t))
    np.testing.assert_allclose(theta_dot, ref.theta_dot(t))


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_unhalted_reference_follows_its_clock(compiled, mpc_cache_dir):
    ref = SinusoidReference()
    gen = HaltingReference(ref, 21, 0.01, HaltingSettings(enabled=True, r_th=0.5),
                           compiled=compiled, cache_dir=mpc_cache_dir)
    for _ in range(700):
        assert not gen.advance(DT, 0.2)
    t = gen.clock_s + 0.01 * np.arange(21)
    assert gen.clock_s == pytest.approx(1.4)
    np.testing.assert_allclose(gen.theta_ref, ref.theta(t), atol=1e-12)
    np.testing.assert_allclose(gen.theta_dot_ref, ref.theta_dot(t), atol=1e-12)
    np.testing.assert_allclose(gen.theta_dot_fla, gen.theta_dot_ref)
    assert gen.phase == pytest.approx(0.35)


def _mu_s_schedule(k):
    """μS: low for 1 s, above R_th from 1 s to 1.6 s, low again."""
    return 0.9 if 500 <= k < 800 else 0.1


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_halting_freezes_and_resumes_without_a_jump(compiled, mpc_cache_dir):
    ref = SinusoidReference()
    gen = HaltingReference(ref, 21, 0.01, HaltingSettings(enabled=True, r_th=0.5),
                           compiled=compiled, cache_dir=mpc_cache_dir)
    thetas, halted = [], []
    for k in range(1500):
        halted.append(gen.advance(DT, _mu_s_schedule(k)))
        thetas.append(gen.theta_ref[0])
        if halted[-1]:
            frozen = ref.theta(gen.clock_s)
            np.testing.assert_allclose(gen.theta_ref, frozen)  # flat over the horizon
            np.testing.assert_array_equal(gen.theta_dot_ref, 0.0)
            # the FLA sees the velocity the reference would have had on resuming
            np.testing.assert_allclose(gen.theta_dot_fla,
                                       ref.theta_dot(gen.clock_s + 0.01 * np.arange(21)))
            assert gen.theta_dot_fla[0] > 0.1
    thetas = np.array(thetas)
    halted = np.array(halted)
    assert halted.sum() == 300 and halted[500:800].all()
    # the clock lost exactly the halted time
    assert gen.clock_s == pytest.approx((1500 - 300) * DT)
    # no step larger than the reference's own motion in one tick
    max_step = 0.5 * 2 * math.pi * 0.25 * DT
    assert np.abs(np.diff(thetas)).max() <= max_step + 1e-12
    # after the release: the reference delayed by the halt
    t_after = np.arange(800, 1500) * DT + DT
    np.testing.assert_allclose(thetas[800:], ref.theta(t_after - 300 * DT), atol=1e-12)


def test_wall_clock_formula_would_jump():
    """The Appendix's formula with wall-clock time jumps on release (DESIGN §1.7)."""
    ref = SinusoidReference()
    theta_prev = 0.0
    jumps = []
    for k in range(1500):
        t = (k + 1) * DT
        theta = theta_prev if _mu_s_schedule(k) > 0.5 else ref.theta(t)
        jumps.append(abs(theta - theta_prev) if k else 0.0)
        theta_prev = theta
    assert max(jumps) > 0.2  # ours: ≤ 0.0016 rad per tick (test above)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_threshold_is_strict_and_disabled_never_halts(compiled, mpc_cache_dir):
    ref = SinusoidReference()
    gen = HaltingReference(ref, 5, 0.01, HaltingSettings(enabled=True, r_th=0.5),
                           compiled=compiled, cache_dir=mpc_cache_dir)
    assert not gen.advance(DT, 0.5)  # μS ≤ R_th continues (the Appendix)
    assert gen.advance(DT, 0.5000001)
    off = HaltingReference(ref, 5, 0.01, compiled=compiled, cache_dir=mpc_cache_dir)
    for _ in range(10):
        assert not off.advance(DT, 1.0)
    assert off.clock_s == pytest.approx(10 * DT)
    off.reset(2.0)
    assert off.clock_s == 2.0 and off.theta_ref[0] == pytest.approx(1.2)


def test_settings_validated():
    with pytest.raises(ValidationError):
        HaltingSettings(r_th=1.5)
    with pytest.raises(ValidationError):
        SinusoidReference(frequency_hz=0)
    with pytest.raises(ValidationError):
        HaltingSettings(enabled=True, rth=0.4)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_reference_fills_a_callers_theta_buffer(compiled, mpc_cache_dir):
    ref = SinusoidReference()
    settings = HaltingSettings(enabled=True, r_th=0.5)
    own = HaltingReference(ref, 21, 0.01, settings)
    buffer = np.zeros(21)
    theirs = HaltingReference(ref, 21, 0.01, settings, theta_ref_out=buffer,
                              compiled=compiled, cache_dir=mpc_cache_dir)
    assert theirs.theta_ref is buffer
    for k in range(900):
        mu_s = _mu_s_schedule(k)
        assert theirs.advance(DT, mu_s) == own.advance(DT, mu_s)
        np.testing.assert_allclose(buffer, own.theta_ref, rtol=0, atol=1e-12)
    with pytest.raises(DataError, match="theta_ref_out"):
        HaltingReference(ref, 21, 0.01, theta_ref_out=np.zeros(20))
