"""EMG envelope and signal checks: against scipy, measured responses and real recordings."""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from kneeaan.emg import (
    HTE_BLOCKING,
    EnvelopeFilter,
    EnvelopeSettings,
    EnvelopeWarning,
    SignalCheckSettings,
    SignalFault,
    SignalMonitor,
    causal_delay,
    check_window,
    control_rate_envelope,
    design_envelope,
    envelope,
    hold_at,
)
from kneeaan.errors import DataError

FS = 2048.0
REAL = Path(__file__).parent / "data" / "elderly-emg" / "knee_extension_S02_S14_S18_S19.npz"


def _emg_like(n, rng, fs=FS):
    """Band-limited noise with a slowly varying amplitude, mV."""
    carrier = signal.sosfilt(signal.butter(4, [20, 250], "bandpass", fs=fs, output="sos"),
                             rng.standard_normal((n, 2)), axis=0)
    t = np.arange(n) / fs
    amp = 0.2 + 0.15 * np.column_stack([np.sin(2 * np.pi * 0.25 * t),
                                        np.cos(2 * np.pi * 0.4 * t)])
    return amp * carrier


# ---------------------------------------------------------------- envelope, streaming


def test_causal_envelope_is_scipy_chain_written_out():
    rng = np.random.default_rng(0)
    raw = _emg_like(6000, rng)
    bp = signal.butter(4, [10, 500], btype="bandpass", fs=FS, output="sos")
    lp = signal.butter(2, 2.0, btype="lowpass", fs=FS, output="sos")
    expected = signal.sosfilt(lp, np.abs(signal.sosfilt(bp, raw, axis=0)), axis=0)
    np.testing.assert_allclose(envelope(raw, FS, causal=True), expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_streaming_equals_one_shot_for_random_chunkings(seed):
    rng = np.random.default_rng(seed)
    raw = _emg_like(8000, rng)
    settings = EnvelopeSettings(lowpass_hz=4.0, lowpass_order=3, notch_hz=50.0)
    expected = envelope(raw, FS, causal=True, settings=settings)
    filt = EnvelopeFilter(FS, 2, settings)
    pieces, i = [], 0
    while i < raw.shape[0]:
        k = int(rng.choice([0, 0, 1, 3, 4, 5, 17, 200]))
        pieces.append(filt.process(raw[i:i + k]))
        if k:
            np.testing.assert_array_equal(filt.latest, pieces[-1][-1])
        i += k
    got = np.vstack(pieces)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_update_gives_the_control_rate_envelope():
    """Tick by tick, update() returns what control_rate_envelope computes offline."""
    rng = np.random.default_rng(4)
    raw = _emg_like(4096, rng)
    t_ctrl, env_ctrl = control_rate_envelope(raw, FS, 500.0)
    filt = EnvelopeFilter(FS, 2)
    sent = 0
    for j, t in enumerate(t_ctrl):
        upto = int(math.floor(t * FS + 1e-9)) + 1  # samples at or before the tick
        latest = filt.update(raw[sent:upto])
        sent = upto
        np.testing.assert_allclose(latest, env_ctrl[j], rtol=0, atol=1e-12)
    # ~4.1 samples per tick at 2048 Hz / 500 Hz
    assert env_ctrl.shape == (t_ctrl.size, 2) and abs(raw.shape[0] / t_ctrl.size - 4.096) < 0.01


def test_update_is_read_only_and_empty_chunk_keeps_value():
    filt = EnvelopeFilter(FS, 2)
    out = filt.update(np.ones((5, 2)))
    before = out.copy()
    filt.update(np.empty((0, 2)))
    np.testing.assert_array_equal(out, before)
    with pytest.raises(ValueError):
        out[0] = 1.0
    with pytest.raises(DataError, match="shape"):
        filt.update(np.ones((4, 3)))


def test_non_finite_chunk_gives_non_finite_value_then_recovers():
    rng = np.random.default_rng(5)
    raw = _emg_like(3000, rng)
    filt = EnvelopeFilter(FS, 2)
    filt.update(raw[:1000])
    bad = raw[1000:1004].copy()
    bad[2, 0] = np.nan
    assert not np.isfinite(filt.update(bad)).all()
    fresh = EnvelopeFilter(FS, 2)
    np.testing.assert_allclose(filt.process(raw[1004:]), fresh.process(raw[1004:]), atol=1e-15)


def test_hold_at_is_zero_order_hold():
    t = np.array([0.0, 1.0, 2.0])
    v = np.array([[1.0], [2.0], [3.0]])
    np.testing.assert_array_equal(hold_at(t, v, [-0.5, 0.0, 0.5, 1.0, 5.0])[:, 0],
                                  [0.0, 1.0, 1.0, 2.0, 3.0])


# ---------------------------------------------------------------- measured responses


def _gain(sos_apply, f_hz, fs, cycles=40):
    """Steady-state amplitude ratio of a sinusoid at f_hz through ``sos_apply``."""
    n_settle = int(fs * 0.5)
    n = n_settle + int(round(cycles / f_hz * fs))
    t = np.arange(n) / fs
    y = sos_apply(np.sin(2 * np.pi * f_hz * t))[n_settle:]
    tt = t[n_settle:]
    c, s = np.cos(2 * np.pi * f_hz * tt), np.sin(2 * np.pi * f_hz * tt)
    return 2 * math.hypot(y @ c, y @ s) / tt.size


def _crossing(freqs, gains, level=1 / math.sqrt(2)):
    """Frequency where ``gains`` crosses ``level`` (log-linear interpolation)."""
    g = np.asarray(gains) - level
    i = int(np.nonzero(np.sign(g[:-1]) != np.sign(g[1:]))[0][0])
    f0, f1 = math.log(freqs[i]), math.log(freqs[i + 1])
    return math.exp(f0 + (f1 - f0) * g[i] / (g[i] - g[i + 1]))


@pytest.mark.parametrize("zero_phase", [False, True])
def test_bandpass_minus_3db_points_within_5_percent(zero_phase):
    settings = EnvelopeSettings()
    design = design_envelope(settings, FS, zero_phase=zero_phase)
    run = ((lambda x: signal.sosfiltfilt(design.bandpass_sos, x)) if zero_phase
           else (lambda x: signal.sosfilt(design.bandpass_sos, x)))
    low_f = np.geomspace(6, 16, 14)
    high_f = np.geomspace(380, 700, 14)
    f_low = _crossing(low_f, [_gain(run, f, FS) for f in low_f])
    f_high = _crossing(high_f, [_gain(run, f, FS) for f in high_f])
    assert abs(f_low / settings.bandpass_low_hz - 1) < 0.05, f_low
    assert abs(f_high / settings.bandpass_high_hz - 1) < 0.05, f_high


def _modulation_gain(env_of, fm, fs=FS, carrier_hz=120.0, depth=0.5):
    """Gain of the envelope chain for amplitude modulation at fm (end to end)."""
    cycles = max(6, int(math.ceil(3 * fm)))
    n_settle = int(2.0 * fs)
    n = n_settle + int(round(cycles / fm * fs))
    t = np.arange(n) / fs
    raw = (1 + depth * np.sin(2 * np.pi * fm * t)) * np.sin(2 * np.pi * carrier_hz * t)
    y = env_of(raw)[n_settle:]
    tt = t[n_settle:]
    c, s = np.cos(2 * np.pi * fm * tt), np.sin(2 * np.pi * fm * tt)
    ripple = 2 * math.hypot(y @ c, y @ s) / tt.size
    return ripple / (depth * 2 / math.pi)  # rectified carrier mean is 2/π of its amplitude


@pytest.mark.parametrize("causal", [True, False])
@pytest.mark.parametrize("cutoff", [2.0, 5.0])
def test_envelope_lowpass_minus_3db_within_5_percent(causal, cutoff):
    settings = EnvelopeSettings(lowpass_hz=cutoff)

    def env_of(x):
        if causal:  # through the streaming filter, as the loop runs it
            filt = EnvelopeFilter(FS, 1, settings)
            return np.vstack([filt.process(x[i:i + 4, None]) for i in range(0, x.size, 4)])[:, 0]
        return envelope(x, FS, settings=settings)

    freqs = cutoff * np.geomspace(0.7, 1.4, 10)
    f3 = _crossing(freqs, [_modulation_gain(env_of, f) for f in freqs])
    assert abs(f3 / cutoff - 1) < 0.05, f3


def test_upper_edge_clipped_below_nyquist_with_warning():
    with pytest.warns(EnvelopeWarning, match="clipped"):
        design = design_envelope(EnvelopeSettings(), 900.0)
    assert design.bandpass_edges_hz[1] == pytest.approx(0.9 * 450.0)
    with pytest.warns(EnvelopeWarning):
        env = envelope(np.random.default_rng(0).standard_normal(2000), 900.0)
    assert np.isfinite(env).all()


def test_bad_settings_rejected():
    with pytest.raises(ValueError, match="bandpass_high_hz"):
        EnvelopeSettings(bandpass_low_hz=100, bandpass_high_hz=50)
    with pytest.raises(ValueError):
        EnvelopeSettings(lowpass_hz=-1)
    with pytest.raises(DataError, match="no band"):
        with pytest.warns(EnvelopeWarning):
            design_envelope(EnvelopeSettings(bandpass_low_hz=300), 500.0)


def test_group_delay_matches_theory_and_measurement():
    delay = causal_delay(EnvelopeSettings(), FS)
    # 2nd-order Butterworth low-pass: DC group delay √2/(2π·fc)
    assert delay.lowpass_s == pytest.approx(math.sqrt(2) / (2 * math.pi * 2.0), rel=0.02)
    assert 0 < delay.bandpass_s < 0.005
    assert delay.total_s == pytest.approx(delay.bandpass_s + delay.lowpass_s)
    assert causal_delay(EnvelopeSettings(lowpass_order=4), FS).lowpass_s == pytest.approx(
        0.21, abs=0.01)  # DESIGN §1.3: ~0.21 s for 4th order
    # measured: causal vs zero-phase envelope of slowly modulated noise
    rng = np.random.default_rng(7)
    n = int(40 * FS)
    t = np.arange(n) / FS
    amp = 1 + 0.8 * np.sin(2 * np.pi * 0.3 * t) * np.sin(2 * np.pi * 0.07 * t)
    raw = amp * rng.standard_normal(n)
    causal = envelope(raw, FS, causal=True)[int(5 * FS):]
    zero = envelope(raw, FS)[int(5 * FS):]
    lags = np.arange(0, int(0.3 * FS))
    err = [np.mean((causal[lag:] - zero[:zero.size - lag]) ** 2) for lag in lags[::4]]
    measured = lags[::4][int(np.argmin(err))] / FS
    assert measured == pytest.approx(delay.total_s, abs=0.01)


# ---------------------------------------------------------------- signal checks


def test_check_window_verdicts():
    rng = np.random.default_rng(8)
    clean = _emg_like(512, rng)
    verdict = check_window(clean, FS)
    assert verdict.faults == SignalFault.NONE and verdict.hte_usable
    assert all(v.ok for v in verdict.channels)

    flat = clean.copy()
    flat[:, 1] = 0.013
    v = check_window(flat, FS)
    assert v.channels[0].faults == SignalFault.NONE
    assert v.channels[1].faults == SignalFault.FLAT and not v.hte_usable

    clipped = clean.copy()
    clipped[:, 0] *= 20.0  # a strong contraction, several mV
    level = 0.4 * np.abs(clipped[:, 0]).max()
    clipped[:, 0] = np.clip(clipped[:, 0], -level, level)
    assert level > 0.5
    v = check_window(clipped, FS)
    assert v.channels[0].faults == SignalFault.SATURATED and v.channels[0].saturated_fraction > 0.01
    # with the amplifier range known
    rail = 0.5 * np.abs(clean).max()
    known = SignalCheckSettings(saturation_mv=rail)
    v = check_window(np.clip(clean, -rail, rail), FS, known)
    assert all(ch.faults == SignalFault.SATURATED for ch in v.channels)
    assert check_window(clean, FS, SignalCheckSettings(saturation_mv=10 * rail)).hte_usable
    stuck = np.full_like(clean, rail)  # electrode overload: every sample at the range
    assert check_window(stuck, FS, known).channels[0].faults == SignalFault.SATURATED
    assert check_window(stuck, FS).channels[0].faults == SignalFault.FLAT
    # a small signal quantised to a few levels hits its maximum often: not clipping
    lsb = 0.4 * clean.std()
    quantised = np.round(clean / lsb) * lsb
    assert len(np.unique(quantised[:, 0])) < 15
    assert check_window(quantised, FS).hte_usable

    nan = clean.copy()
    nan[100, 0] = np.inf
    v = check_window(nan, FS)
    assert v.channels[0].faults == SignalFault.NONFINITE and v.channels[1].ok

    t = np.arange(512) / FS
    hum = clean + 1.0 * np.sin(2 * np.pi * 50 * t + 0.3)[:, None]
    v = check_window(hum, FS)
    assert all(ch.faults == SignalFault.MAINS for ch in v.channels)
    assert v.hte_usable  # mains is a quality warning, not an HTE stop
    assert all(ch.mains_fraction > 0.9 for ch in v.channels)
    assert all(ch.mains_fraction < 0.1 for ch in check_window(clean, FS).channels)


def test_monitor_streams_the_same_verdicts_and_reacts_in_time():
    rng = np.random.default_rng(9)
    settings = SignalCheckSettings()
    mon = SignalMonitor(FS, 2, settings)
    raw = _emg_like(int(3 * FS), rng)
    raw[int(2 * FS):, 1] = 0.0  # lead off on the flexor at 2 s
    first_flat = None
    for tick in range(1500):
        t = tick * 0.002
        a, b = int(math.floor(t * FS)), int(math.floor((t + 0.002) * FS))
        status = mon.update(raw[a:b], t)
        if tick < 990:
            assert status == 0, (tick, SignalFault(status))
        if status & SignalFault.FLAT and first_flat is None:
            first_flat = t
    # flat detected within window + check interval after the dropout
    assert first_flat is not None
    assert 2.0 < first_flat <= 2.0 + settings.window_s + settings.check_interval_s + 0.004
    verdict = mon.verdict()
    assert verdict.channels[1].faults == SignalFault.FLAT and verdict.channels[0].ok
    offline = check_window(raw[b - mon._n:b], FS, settings)  # the same window, offline
    assert offline.channels[1].ptp_mv == pytest.approx(verdict.channels[1].ptp_mv, abs=1e-3)


def test_monitor_nonfinite_immediately_and_stale_after_limit():
    rng = np.random.default_rng(10)
    mon = SignalMonitor(FS, 2)
    raw = _emg_like(4096, rng)
    for i in range(0, 2048, 4):
        assert mon.update(raw[i:i + 4], i / FS) == 0
    bad = raw[2048:2052].copy()
    bad[1, 0] = np.nan
    status = mon.update(bad, 1.0)
    assert status & SignalFault.NONFINITE and mon.channel_faults(1) == SignalFault.NONE
    assert SignalFault(status) & HTE_BLOCKING
    # no samples: stale after 50 ms, not before
    assert not mon.update(np.empty((0, 2)), 1.04) & SignalFault.STALE
    assert mon.update(np.empty((0, 2)), 1.06) & SignalFault.STALE
    assert mon.update(np.empty((0, 2)), 1.061, stale=True) & SignalFault.STALE
    # the non-finite sample leaves the window after window_s of clean samples
    t = 1.062
    for i in range(2052, 4096, 4):
        status = mon.update(raw[i:i + 4], t)
        t += 4 / FS
    assert status == 0


# ---------------------------------------------------------------- real recordings


def test_real_emg_envelope_behaves():
    """Envelope of real EMG (2000 Hz): clean by the checks, follows the force's steps."""
    data = np.load(REAL)
    for subject in ("S02", "S14", "S18", "S19"):
        raw = data[f"{subject}_emg_vl_bf"].astype(float) * 1e-3  # µV as recorded → mV
        force = data[f"{subject}_force_vl"].astype(float)
        for start in range(0, raw.shape[0] - 500, 500):  # no false alarm on real EMG
            assert check_window(raw[start:start + 500], 2000.0).hte_usable, (subject, start)
        env = envelope(raw, 2000.0, causal=True)
        assert np.isfinite(env).all()
        assert env.min() > -0.05 * env.max()  # rectified: (almost) never negative
        # the agonist's envelope follows the force (r = 0.85..0.96 on these subjects)
        assert np.corrcoef(env[:, 0], force)[0, 1] > 0.8, subject
        hi = force > np.percentile(force, 75)
        lo = force < np.percentile(force, 10)
        assert env[hi, 0].mean() > 1.5 * env[lo, 0].mean(), subject


# ---------------------------------------------------------------- monitor == check_window


def _reference_stats(window, fs, settings):
    """ptp, clipped fraction and mains fraction of a finite (n, n_ch) window, by definition."""
    n = window.shape[0]
    phasor = np.exp(2j * np.pi * settings.mains_hz / fs * np.arange(n))
    out = []
    for x in window.T:
        peak = np.abs(x).max()
        if settings.saturation_mv is not None:
            clipped = np.mean(np.abs(x) >= 0.999 * settings.saturation_mv)
        elif peak < settings.saturation_crest * np.sqrt(np.mean(x * x)) \
                and peak >= settings.saturation_min_mv:
            clipped = np.mean(np.abs(x) >= 0.999 * peak)
        else:
            clipped = 0.0
        var = np.var(x)
        amp2 = (2 / n) ** 2 * abs(np.sum((x - x.mean()) * phasor)) ** 2
        mains = 0.5 * amp2 / var if var > 1e-10 * np.mean(x * x) else 0.0
        out.append((np.ptp(x), clipped, mains))
    return out


def _scenario(name, rng):
    """(raw (n, 2) mV, settings, fault bits the scenario must produce) of one scenario."""
    n = int(1.2 * FS)
    raw = _emg_like(n, rng)
    t = np.arange(n) / FS
    late = t >= 0.5
    settings = SignalCheckSettings(check_interval_s=1 / FS)  # a pass on every update
    if name == "mains":
        raw[late, 0] += 1.0 * np.sin(2 * np.pi * 50 * t[late] + 0.3)
        expect = SignalFault.MAINS
    elif name == "flat":
        raw[late, 1] = 0.013
        expect = SignalFault.FLAT
    elif name == "clip-unknown-range":
        raw[:, 0] *= 20.0
        level = 0.4 * np.abs(raw[:, 0]).max()
        raw[late, 0] = np.clip(raw[late, 0], -level, level)
        expect = SignalFault.SATURATED
    elif name == "clip-known-range":
        rail = 0.5 * np.abs(raw).max()
        settings = SignalCheckSettings(check_interval_s=1 / FS, saturation_mv=rail)
        raw[late, 0] = np.clip(raw[late, 0], -rail, rail)
        raw[t >= 0.8, 1] = rail  # stuck at the range: saturated, not flat
        expect = SignalFault.SATURATED
    else:  # non-finite
        raw[int(0.6 * FS), 0] = np.nan
        raw[int(0.7 * FS), 1] = -np.inf
        expect = SignalFault.NONFINITE
    return raw, settings, expect


@pytest.mark.parametrize("seed, name", list(enumerate(["mains", "flat", "clip-unknown-range",
                                                 "clip-known-range", "nonfinite"], start=20)))
def test_monitor_statistics_equal_check_window_for_random_chunkings(seed, name):
    rng = np.random.default_rng(seed)
    raw, settings, expect = _scenario(name, rng)
    mon = SignalMonitor(FS, 2, settings)
    n = mon._n
    seen = SignalFault.NONE
    b = 0
    compared = 0
    while b < raw.shape[0]:
        a, b = b, min(raw.shape[0], b + int(rng.integers(0, 10)))
        status = mon.update(raw[a:b], b / FS)
        if b < n or a == b:
            continue
        seen |= SignalFault(status)
        window = raw[b - n:b]
        offline = check_window(window, FS, settings)
        zeroed = check_window(np.where(np.isfinite(window), window, 0.0), FS, settings)
        reference = _reference_stats(np.where(np.isfinite(window), window, 0.0), FS, settings)
        verdict = mon.verdict()
        assert verdict.faults == SignalFault(status)
        for ch in range(2):
            got, off, zero = verdict.channels[ch], offline.channels[ch], zeroed.channels[ch]
            if off.faults & SignalFault.NONFINITE:  # latched, over the window's other bits
                assert got.faults == SignalFault.NONFINITE | zero.faults, (b, ch)
            else:
                assert got.faults == off.faults, (b, ch)
            # the statistics are those of the window with non-finite samples set to 0
            values = (got.ptp_mv, got.saturated_fraction, got.mains_fraction)
            assert values == pytest.approx((zero.ptp_mv, zero.saturated_fraction,
                                            zero.mains_fraction), rel=1e-9, abs=1e-12)
            assert values == pytest.approx(reference[ch], rel=1e-9, abs=1e-12), (b, ch)
        compared += 1
    assert compared > 100
    assert seen & expect, (name, seen)


def test_screen_then_observe_is_update_with_the_window_verdict_one_step_later():
    """The loop's split: screen (non-finite, stale) before the command, observe (window
    pass) after it. Screening sees non-finite samples and staleness at once; the window
    bits reach it from the next screen; after observe the status equals update's."""
    rng = np.random.default_rng(31)
    raw, settings, _ = _scenario("flat", rng)
    raw[int(0.9 * FS), 0] = np.nan
    whole, split = SignalMonitor(FS, 2, settings), SignalMonitor(FS, 2, settings)
    previous = 0
    b = 0
    while b < raw.shape[0]:
        a, b = b, min(raw.shape[0], b + int(rng.integers(0, 10)))
        expected = whole.update(raw[a:b], b / FS)
        screened = split.screen(raw[a:b], b / FS)
        chunk_nonfinite = not np.isfinite(raw[a:b]).all()
        # window bits as of the previous update; this chunk's non-finite samples at once
        assert screened & ~int(SignalFault.NONFINITE) == previous & ~int(SignalFault.NONFINITE)
        if chunk_nonfinite:
            assert screened & SignalFault.NONFINITE
        split.observe()
        assert split.status == expected
        assert split.verdict() == whole.verdict()
        previous = expected
    assert SignalFault(previous) & SignalFault.FLAT
    # a chunk screened twice without observe is not lost: the second screen observes it
    a_mon, b_mon = SignalMonitor(FS, 2, settings), SignalMonitor(FS, 2, settings)
    for i in range(0, 1200, 6):
        a_mon.update(raw[i:i + 6], (i + 6) / FS)
        b_mon.screen(raw[i:i + 6], (i + 6) / FS)
    b_mon.observe()
    assert a_mon.verdict() == b_mon.verdict()
