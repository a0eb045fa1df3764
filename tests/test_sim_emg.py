"""Synthetic EMG: spectrum, amplitude, chunking, and how it relates to muscles and torque."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from kneeaan.hardware.sim import (
    EmgSettings,
    EmgSynthesizer,
    SimBackend,
    SimulatorSettings,
    load_virtual_subject,
)
from kneeaan.hte import fit_hte
from kneeaan.workflows.simulate import PdGains, simulate_records

FS = 2048.0
RATE = 500.0


def paper_envelope(raw: np.ndarray) -> np.ndarray:
    """Band-pass 10–500 Hz, rectify, 2 Hz low-pass; zero-phase (offline)."""
    band = signal.butter(2, [10.0, 500.0], btype="bandpass", fs=FS, output="sos")
    low = signal.butter(2, 2.0, fs=FS, output="sos")
    return signal.sosfiltfilt(low, np.abs(signal.sosfiltfilt(band, raw, axis=0)), axis=0)


def median_frequency(x: np.ndarray) -> float:
    f, p = signal.welch(x, fs=FS, nperseg=2048)
    c = np.cumsum(p)
    return float(f[np.searchsorted(c, c[-1] / 2)])


def test_carrier_spectrum_and_amplitude():
    synth = EmgSynthesizer(FS, 2, EmgSettings(), seed=3)
    raw = synth.synthesize(np.full((8 * 2048, 2), [0.05, 0.1]))
    for ch in range(2):
        assert 50.0 <= median_frequency(raw[:, ch]) <= 150.0
        f, p = signal.welch(raw[:, ch], fs=FS, nperseg=2048)
        assert p[(f >= 20) & (f <= 250)].sum() / p.sum() > 0.85
    env = paper_envelope(raw)[2048:-2048]
    assert env[:, 0].mean() == pytest.approx(0.05, rel=0.08)
    assert env[:, 1].mean() == pytest.approx(0.1, rel=0.08)


def test_noise_floor_hum_and_artefact_without_muscle():
    settings = EmgSettings()
    synth = EmgSynthesizer(FS, 1, settings, seed=1)
    n = 16 * 2048
    velocity = np.sin(2 * np.pi * 0.5 * np.arange(n) / FS)
    raw = synth.synthesize(np.zeros((n, 1)), velocity)[:, 0]
    f, p = signal.welch(raw, fs=FS, nperseg=4096)
    hum = p[np.argmin(np.abs(f - 50.0))]
    assert hum > 50 * np.median(p[(f > 60) & (f < 500)]), "50 Hz mains hum is present"
    low = signal.sosfiltfilt(signal.butter(2, 10.0, fs=FS, output="sos"), raw)
    expected = settings.motion_artefact_mv_per_rad_s * velocity
    assert np.corrcoef(low, expected)[0, 1] > 0.8, "motion artefact below 10 Hz follows θ̇"
    high = signal.sosfiltfilt(signal.butter(4, [100, 500], btype="band", fs=FS,
                                            output="sos"), raw)
    white_fraction = 400.0 / (FS / 2)
    assert np.std(high) == pytest.approx(settings.electrode_noise_mv * np.sqrt(white_fraction),
                                         rel=0.15)


def test_signal_does_not_depend_on_chunking():
    envelope = np.abs(np.sin(np.arange(5000) / 300.0))[:, None] * [0.05, 0.02]
    whole = EmgSynthesizer(FS, 2, seed=7).synthesize(envelope)
    chunked = EmgSynthesizer(FS, 2, seed=7)
    rng = np.random.default_rng(0)
    parts, i = [], 0
    while i < len(envelope):
        k = int(rng.integers(0, 9))
        parts.append(chunked.synthesize(envelope[i:i + k]))
        i += k
    assert np.array_equal(np.concatenate(parts), whole)
    assert not np.array_equal(EmgSynthesizer(FS, 2, seed=8).synthesize(envelope), whole)


def test_float_path_gives_the_array_path_samples():
    """``synthesize_flat`` (the backend's per-tick path) gives ``synthesize``'s numbers bit
    for bit: chunks across block boundaries, motion artefact, disturbance, clipping, NaN."""
    settings = EmgSettings(block_samples=64, amplifier_range_mv=0.2)
    rng = np.random.default_rng(1)
    arrays = EmgSynthesizer(FS, 2, settings, seed=4)
    floats = EmgSynthesizer(FS, 2, settings, seed=4)
    for k in [0, 5, 4, 64, 1, 130, 4, 3, 0, 60, 5]:
        envelope = rng.uniform(0.0, 0.3, (k, 2))
        velocity = rng.normal(0.0, 3.0, k) if k % 2 else None
        velocity_list = None if velocity is None else velocity.tolist()
        disturbance = [0.5, -0.1] if k == 3 else None
        if k == 60:
            envelope[7, 1] = np.nan
        expected = arrays.synthesize(
            envelope, velocity, None if disturbance is None else np.tile(disturbance, (k, 1)))
        got = floats.synthesize_flat(envelope.ravel().tolist(), velocity_list, disturbance)
        assert np.array(got).reshape(k, 2).tobytes() == expected.tobytes()
        assert floats.next_index == arrays.next_index
        if k == 60:
            assert np.isnan(expected[7, 1])
            assert np.nanmax(np.abs(expected)) == 0.2  # clipped


def test_amplifier_clips_at_its_range():
    synth = EmgSynthesizer(FS, 1, EmgSettings(amplifier_range_mv=0.1), seed=0)
    raw = synth.synthesize(np.full((4096, 1), 0.2))
    assert raw.max() == pytest.approx(0.1) and raw.min() == pytest.approx(-0.1)


def _run(condition, seconds, seed=0, subject="paper-S1"):
    backend = SimBackend(SimulatorSettings(), load_virtual_subject(subject), condition, seed)
    backend.open()
    recs = simulate_records(backend, seconds, gains=PdGains(kp_nm_per_rad=300.0,
                                                            kd_nm_s_per_rad=6.0))
    valid = np.arange(recs["emg_t"].shape[1]) < recs["emg_count"][:, None]
    return backend, recs, recs["emg_t"][valid], recs["emg_raw"][valid].astype(float)


def test_chunks_carry_every_sample_once_at_its_exact_time():
    _, recs, emg_t, _ = _run("R", 2.0)
    counts = recs["emg_count"]
    assert set(np.unique(counts[1:])) == {4, 5}
    assert counts[0] == 0
    n_ticks = len(recs)
    assert len(emg_t) == int(np.ceil((n_ticks - 1) * FS / RATE))
    assert np.array_equal(emg_t, np.arange(len(emg_t)) / FS)
    # Each tick delivers the samples of the period before it.
    for i in (1, 17, 500, 999):
        t = recs["emg_t"][i, :counts[i]]
        assert np.all((t >= recs["t"][i] - 1 / RATE) & (t < recs["t"][i]))


def test_envelope_tracks_activation_and_emg_leads_torque():
    backend, recs, emg_t, raw = _run("EA", 12.0, seed=2)
    env = paper_envelope(raw)
    env_ticks = np.interp(recs["t"], emg_t, env[:, 0])
    expected = recs["sim_activation"][:, 0] * backend.emg_gains_mv[0]
    keep = recs["t"] > 1.0
    assert np.corrcoef(env_ticks[keep], expected[keep])[0, 1] > 0.95
    assert env_ticks[keep].mean() == pytest.approx(expected[keep].mean(), rel=0.25)
    assert median_frequency(raw[:, 0]) == pytest.approx(92.0, abs=25.0)
    # Activation (what the EMG shows) leads the torque by the electromechanical delay.
    a = recs["sim_activation"][:, 0] - recs["sim_activation"][:, 0].mean()
    tau = recs["sim_tau_h"] - recs["sim_tau_h"].mean()
    lags = np.arange(0, 60)
    xc = [np.dot(a[: len(a) - lag], tau[lag:]) for lag in lags]
    lead_s = lags[int(np.argmax(xc))] / RATE
    emd = backend.subject.muscles.electromechanical_delay_s
    assert lead_s == pytest.approx(emd, abs=0.012)


def test_linear_hte_fit_recovers_the_paper_gains_approximately():
    subject = load_virtual_subject("paper-S2")
    envs, taus = [], []
    for i, cond in enumerate(("R", "EA", "ER", "FA", "FR")):
        _, recs, emg_t, raw = _run(cond, 8.0, seed=20 + i, subject="paper-S2")
        env = paper_envelope(raw)
        envs.append(np.column_stack([np.interp(recs["t"], emg_t, env[:, c]) for c in (0, 1)]))
        taus.append(recs["sim_tau_h"])
    trials = np.concatenate([np.full(len(tau), i) for i, tau in enumerate(taus)])
    fitted = fit_hte(np.concatenate(envs), np.concatenate(taus), RATE, max_lead_s=60 / RATE,
                     trial_ids=trials)
    assert fitted.a1 == pytest.approx(subject.hte.a1, rel=0.15)
    assert fitted.a2 == pytest.approx(subject.hte.a2, rel=0.15)
    assert abs(fitted.b0) < 1.0
    assert 0.0 < fitted.lead_s < 0.1, "zero-phase envelope leads the torque"
    # Only approximately linear: a real residual, but far below the torque's size.
    assert 0.5 < fitted.rmse_nm < 0.2 * np.ptp(np.concatenate(taus))
