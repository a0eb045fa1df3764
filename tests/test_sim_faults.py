"""Fault injection in the simulator (the simulator side of DESIGN §6's table)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kneeaan.control.flags import Flag
from kneeaan.errors import ConfigError
from kneeaan.hardware.sim import (
    SIM_FAULT_KINDS,
    SimBackend,
    SimulatorSettings,
    load_virtual_subject,
    parse_fault_spec,
)
from kneeaan.hardware.sim.faults import ScheduledFault
from kneeaan.workflows.simulate import PdGains, simulate_records

RATE = 500.0


def _backend(fault=None, at_s=1.0, duration_s=None, subject="paper-S1", condition="R"):
    backend = SimBackend(SimulatorSettings(), load_virtual_subject(subject), condition, seed=0)
    if fault is not None:
        backend.schedule_fault(fault, at_s, duration_s)
    backend.open()
    return backend


def _run(backend, seconds):
    return simulate_records(backend, seconds, gains=PdGains(kp_nm_per_rad=300.0,
                                                            kd_nm_s_per_rad=6.0))


def test_a_scheduled_fault_changes_nothing_before_it_starts():
    """The backend skips the fault checks when none is scheduled: with one scheduled, every
    record and EMG sample before it starts is the same, bit for bit."""
    records = {}
    for fault in (None, "emg-saturation"):
        backend = _backend(fault, at_s=0.5, duration_s=0.1, condition="EA")
        records[fault] = _run(backend, 0.6)
    before = records[None]["t"] < 0.5
    for name in records[None].dtype.names:
        if name not in ("compute_time",):
            assert records[None][name][before].tobytes() == \
                records["emg-saturation"][name][before].tobytes(), name
    after = ~before & (records[None]["emg_count"] > 0)
    assert not np.array_equal(records[None]["emg_raw"][after],
                              records["emg-saturation"]["emg_raw"][after])


def test_emg_dropout_goes_stale_after_the_timeout_and_can_resume():
    backend = _backend("emg-dropout", 1.0, duration_s=0.5)
    timeout = backend.settings.emg_stale_timeout_s
    counts, stale, times = [], [], []
    for i in range(1000):
        chunk = backend.emg.read()
        counts.append(len(chunk.t_s))
        stale.append(chunk.stale)
        times.append(i / RATE)
        backend.advance(1 / RATE)
    counts, stale, times = map(np.asarray, (counts, stale, times))
    during = (times > 1.0 + 1 / RATE) & (times <= 1.5)
    assert np.all(counts[during] == 0)
    assert not stale[times <= 1.0 + timeout - 2 / RATE].any()
    first_stale = times[np.argmax(stale)]
    assert first_stale == pytest.approx(1.0 + timeout, abs=2 / RATE)
    assert np.all(stale[(times > 1.0 + timeout + 1 / RATE) & (times <= 1.5)])
    after = times > 1.5 + 2 / RATE
    assert np.all(counts[after] >= 4) and not stale[after].any()


def test_emg_saturation_pins_samples_at_the_amplifier_range():
    backend = _backend("emg-saturation", 1.0, condition="EA")
    recs = _run(backend, 2.0)
    valid = np.arange(recs["emg_t"].shape[1]) < recs["emg_count"][:, None]
    t, raw = recs["emg_t"][valid], recs["emg_raw"][valid]
    limit = backend.settings.emg.amplifier_range_mv
    assert np.all(np.abs(raw[t < 1.0]) < limit)
    assert np.all(raw[t >= 1.0 + 1 / RATE] == np.float32(limit))


def test_encoder_nan():
    backend = _backend("encoder-nan", 0.5)
    recs = _run(backend, 1.0)
    before, after = recs["t"] < 0.5, recs["t"] >= 0.5
    assert np.all(np.isfinite(recs["theta"][before]))
    assert np.all(np.isnan(recs["theta"][after])) and np.all(np.isnan(recs["theta_dot"][after]))
    assert np.all(np.isfinite(recs["tau_e_measured"]))
    # The PD's command becomes NaN: flagged, and the actuator does not apply it.
    flags = recs["flags"][after]
    assert np.all(flags & Flag.ENCODER_FAULT) and np.all(flags & Flag.NONFINITE_TORQUE)
    assert np.all(np.abs(recs["tau_e_measured"][recs["t"] >= 0.51]) < 0.3)


def test_joint_limit_push_drives_the_leg_past_the_limit_despite_full_torque():
    backend = _backend("joint-limit", 1.0)
    recs = _run(backend, 4.0)
    settings = backend.settings
    during = (recs["t"] > 1.0) & (recs["t"] < 1.0 + settings.joint_limit_push_s)
    assert recs["theta"][during].max() > 1.45, "past the controller's 1.4 rad bound + margin"
    assert recs["theta"].max() < settings.theta_max_rad + 0.1, "stopped by the end stop"
    assert np.all(np.abs(recs["tau_e_measured"]) < settings.torque_limit_nm + 0.5)
    late = recs["t"] > 3.0
    assert np.max(np.abs(recs["theta"][late] - recs["theta_ref"][late])) < 0.2, "push ended"


def test_fault_kinds_and_specs_are_validated():
    assert SIM_FAULT_KINDS == ("emg-dropout", "emg-saturation", "encoder-nan", "joint-limit")
    backend = _backend()
    with pytest.raises(ConfigError, match="'emg-dropout', 'emg-saturation'"):
        backend.schedule_fault("solver-failure", 1.0)
    with pytest.raises(ConfigError, match=">= 0"):
        backend.schedule_fault("encoder-nan", -1.0)
    with pytest.raises(ConfigError, match="duration"):
        backend.schedule_fault("encoder-nan", 1.0, 0.0)
    assert parse_fault_spec("emg-dropout@3.5") == ScheduledFault("emg-dropout", 3.5)
    assert parse_fault_spec("EMG-Dropout@2+1") == ScheduledFault("emg-dropout", 2.0, 1.0)
    for bad in ("emg-dropout", "emg-dropout@x", "emg-dropout@-1", "foo@1", "encoder-nan@inf",
                "emg-dropout@2+0", "emg-dropout@2+x", "emg-dropout@2+inf"):
        with pytest.raises(ConfigError):
            parse_fault_spec(bad)
    assert math.isinf(_backend("encoder-nan", 2.0)._faults[0].duration_s)
