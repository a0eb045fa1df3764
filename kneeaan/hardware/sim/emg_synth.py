"""Synthetic raw surface EMG, usable on its own (``kneeaan emg-stream``) or in the backend.

Per channel: a band-limited Gaussian carrier (Butterworth band-pass, unit RMS) scaled by
the wanted envelope, plus white electrode noise, a slow baseline wander, a motion artefact
proportional to the joint velocity, and mains hum; clipped at the amplifier range. Noise
is drawn and shaped in fixed blocks with the filter state carried (``sosfilt`` with
``zi``), so the signal depends only on the seed and the sample index, never on how the
caller slices it into chunks.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from kneeaan.hardware.sim.settings import EmgSettings

#: Mean of |x| over the RMS of x for Gaussian noise: ``sqrt(2/π)``.
RECTIFIED_MEAN_PER_RMS = math.sqrt(2.0 / math.pi)


def _unit_noise_gain(sos: np.ndarray, n: int = 1 << 15) -> float:
    """RMS of the filter's output for unit-variance white input (from its impulse response)."""
    impulse = np.zeros(n)
    impulse[0] = 1.0
    h = signal.sosfilt(sos, impulse)
    return float(np.sqrt(np.sum(h * h)))


class EmgSynthesizer:
    """Generate raw EMG (mV) sample by sample at ``fs_hz``.

    Parameters
    ----------
    fs_hz : float
        Sampling rate, Hz.
    n_channels : int
        Number of channels.
    settings : EmgSettings
        Carrier band, noise levels, amplifier range.
    seed : int or numpy.random.SeedSequence
        Seed of the noise; the same seed gives the same samples.

    Examples
    --------
    >>> synth = EmgSynthesizer(2048.0, 2, EmgSettings(), seed=1)
    >>> raw = synth.synthesize(np.full((2048, 2), 0.05))   # 1 s at a 0.05 mV envelope
    """

    def __init__(
        self,
        fs_hz: float,
        n_channels: int,
        settings: EmgSettings = EmgSettings(),
        seed: int | np.random.SeedSequence = 0,
    ) -> None:
        if fs_hz <= 2 * settings.carrier_band_hz[1]:
            raise ValueError(
                f"fs_hz must exceed twice the carrier's upper corner "
                f"({2 * settings.carrier_band_hz[1]:g} Hz), got {fs_hz:g}"
            )
        self.fs_hz = float(fs_hz)
        self.n_channels = int(n_channels)
        self.settings = settings
        self._rng = np.random.default_rng(seed)
        self._carrier_sos = signal.butter(
            settings.carrier_order, settings.carrier_band_hz, btype="bandpass",
            fs=fs_hz, output="sos",
        )
        self._carrier_scale = 1.0 / _unit_noise_gain(self._carrier_sos)
        self._wander_sos = signal.butter(2, settings.baseline_wander_hz, fs=fs_hz, output="sos")
        self._wander_scale = settings.baseline_wander_mv / _unit_noise_gain(self._wander_sos)
        self._carrier_zi = np.zeros((self._carrier_sos.shape[0], 2, n_channels))
        self._wander_zi = np.zeros((self._wander_sos.shape[0], 2, n_channels))
        self._mains_phase = self._rng.uniform(0.0, 2 * math.pi, n_channels)
        self._block = np.empty((0, 3, n_channels))
        self._pos = 0
        #: Index of the next sample to be produced (sample n is at t = n / fs_hz).
        self.next_index = 0

    def _refill(self) -> None:
        n = self.settings.block_samples
        white = self._rng.standard_normal((n, 3, self.n_channels))
        carrier, self._carrier_zi = signal.sosfilt(
            self._carrier_sos, white[:, 0], axis=0, zi=self._carrier_zi
        )
        wander, self._wander_zi = signal.sosfilt(
            self._wander_sos, white[:, 1], axis=0, zi=self._wander_zi
        )
        block = np.empty_like(white)
        block[:, 0] = carrier * self._carrier_scale
        block[:, 1] = wander * self._wander_scale
        block[:, 2] = white[:, 2] * self.settings.electrode_noise_mv
        self._block = block
        self._pos = 0

    def _take(self, k: int) -> np.ndarray:
        out = np.empty((k, 3, self.n_channels))
        filled = 0
        while filled < k:
            if self._pos >= len(self._block):
                self._refill()
            n = min(k - filled, len(self._block) - self._pos)
            out[filled:filled + n] = self._block[self._pos:self._pos + n]
            self._pos += n
            filled += n
        return out

    def synthesize(
        self,
        envelope_mv: np.ndarray,
        velocity_rad_s: np.ndarray | None = None,
        disturbance_mv: np.ndarray | None = None,
    ) -> np.ndarray:
        """Produce the next ``k`` raw samples.

        Parameters
        ----------
        envelope_mv : ndarray, shape (k, n_channels)
            Wanted muscle envelope (mean rectified amplitude of the carrier), mV, ≥ 0.
        velocity_rad_s : ndarray, shape (k,), optional
            Joint velocity at each sample, rad/s (drives the motion artefact).
        disturbance_mv : ndarray, shape (k, n_channels), optional
            Extra signal added before the amplifier clips (fault injection), mV.

        Returns
        -------
        ndarray, shape (k, n_channels)
            Raw EMG, mV, clipped at ±``amplifier_range_mv``.
        """
        envelope_mv = np.asarray(envelope_mv, dtype=float)
        k = envelope_mv.shape[0]
        s = self.settings
        parts = self._take(k)
        raw = parts[:, 0] * (envelope_mv / RECTIFIED_MEAN_PER_RMS)
        raw += parts[:, 1]
        raw += parts[:, 2]
        n = np.arange(self.next_index, self.next_index + k)
        omega = 2 * math.pi * s.mains_hz / self.fs_hz
        raw += s.mains_amplitude_mv * np.sin(omega * n[:, None] + self._mains_phase)
        if velocity_rad_s is not None:
            raw += s.motion_artefact_mv_per_rad_s * np.asarray(velocity_rad_s)[:, None]
        if disturbance_mv is not None:
            raw += disturbance_mv
        self.next_index += k
        return np.clip(raw, -s.amplifier_range_mv, s.amplifier_range_mv)

    def sample_times(self, k: int) -> np.ndarray:
        """Times (s) of the next ``k`` samples, ``n / fs_hz``, without producing them."""
        return np.arange(self.next_index, self.next_index + k) / self.fs_hz
