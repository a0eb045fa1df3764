"""Report metrics checked value by value on signals with known answers."""

import math

import numpy as np
import pytest

from kneeaan.errors import DataError
from kneeaan.report.metrics import (
    Percentiles,
    cycle_index,
    human_torque_ratio,
    mode_occupancy,
    phase_masks,
    rms,
    session_metrics,
)


def _control(n_cycles=3, rate=500.0, f=0.25):
    t = np.arange(int(n_cycles * rate / f)) / rate
    phase = np.mod(t * f, 1.0)
    theta_ref = 0.7 + 0.5 * np.cos(2 * np.pi * f * t - np.pi)
    ext = phase < 0.5
    err = np.where(ext, -0.03, 0.02)  # the paper's R medians
    tau_e = np.where(ext, 10.0, -4.0)
    tau_h_hat = np.where(ext, 1.0, 3.0)
    return {
        "t": t, "theta": theta_ref + err, "theta_ref": theta_ref, "tau_e": tau_e,
        "tau_h_hat": tau_h_hat, "mu_a": np.where(ext, 0.8, 0.1), "mu_s": np.where(ext, 0.0, 0.6),
        "mode_weight": np.ones_like(t), "cost": np.full_like(t, 2.0), "ref_phase": phase,
        "lateness": np.where(np.arange(t.size) % 1000 == 0, 2e-3, 1e-5),
    }


def test_rms_and_ratio_value_by_value():
    assert rms([3.0, -4.0]) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(rms([]))
    # RMS(τ̂h)=2, RMS(τe)=6 → 2/8
    assert human_torque_ratio([2.0, -2.0], [6.0, 6.0]) == pytest.approx(0.25)
    assert math.isnan(human_torque_ratio([0.0], [0.0]))


def test_percentiles():
    p = Percentiles.of(np.arange(101.0))
    assert (p.median, p.q1, p.q3, p.p5, p.p95, p.n) == (50.0, 25.0, 75.0, 5.0, 95.0, 101)
    assert Percentiles.of([np.nan]).n == 0


def test_phase_masks_and_cycles():
    phase = np.array([0.0, 0.49, 0.5, 0.99, 0.0, 0.3, np.nan])
    m = phase_masks(phase)
    assert m["extension"].tolist() == [True, True, False, False, True, True, False]
    assert m["flexion"].tolist() == [False, False, True, True, False, False, False]
    assert cycle_index(phase[:6]).tolist() == [0, 0, 0, 0, 1, 1]


def test_mode_occupancy():
    occ = mode_occupancy([0.9, 0.0, 0.0, 0.2], [0.0, 0.8, 0.0, 0.1])
    assert occ == {"passive": 0.5, "active_assist": 0.25, "safety": 0.25}


def test_session_metrics_per_phase():
    m = session_metrics(_control())
    ext, flex = m.phases["extension"], m.phases["flexion"]
    assert ext.tracking_error.median == pytest.approx(-0.03)
    assert flex.tracking_error.median == pytest.approx(0.02)
    assert ext.r_h == pytest.approx(1.0 / 11.0)
    assert flex.r_h == pytest.approx(3.0 / 7.0)
    assert ext.rms_mu_a == pytest.approx(0.8)
    assert flex.rms_mu_s == pytest.approx(0.6)
    assert len(m.cycles) == 3
    assert m.deadline_misses == 6
    assert m.mode_occupancy["active_assist"] == pytest.approx(0.5, abs=1e-3)


def test_session_metrics_rejects_incomplete_logs():
    ctl = _control()
    del ctl["mu_s"]
    with pytest.raises(DataError, match="mu_s"):
        session_metrics(ctl)


def test_cycle_profile_mean_and_sd():
    from kneeaan.report.cycles import cycle_profile

    rate, f = 500.0, 0.25
    t = np.arange(int(3.5 * rate / f)) / rate  # 3.5 cycles: the half cycle is left out
    phase = np.mod(t * f, 1.0)
    cycle = np.floor(t * f)
    values = np.sin(2 * np.pi * phase) + cycle  # cycles offset by 0, 1, 2
    prof = cycle_profile(values, phase, n_bins=50)
    assert prof.n_cycles == 3
    np.testing.assert_allclose(prof.mean, np.sin(2 * np.pi * prof.phase) + 1.0, atol=0.07)
    np.testing.assert_allclose(prof.sd, np.std([0, 1, 2]), atol=5e-3)
