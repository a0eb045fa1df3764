"""Synthetic raw surface EMG, usable on its own (``kneeaan emg-stream``) or in the backend.

Per channel: a band-limited Gaussian carrier (Butterworth band-pass, unit RMS) scaled by
the wanted envelope, plus white electrode noise, a slow baseline wander, a motion artefact
proportional to the joint velocity, and mains hum; clipped at the amplifier range. Noise
is drawn and shaped in fixed blocks with the filter state carried (``sosfilt`` with
``zi``), so the signal depends only on the seed and the sample index, never on how the
caller slices it into chunks; ``synthesize`` (numpy arrays) and ``synthesize_flat`` (Python
floats, for the backend's few samples per tick) give the same numbers.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from kneeaan.hardware.sim.settings import EmgSettings

#: Mean of |x| over the RMS of x for Gaussian noise: ``sqrt(2/π)``.
RECTIFIED_MEAN_PER_RMS = math.sqrt(2.0 / math.pi)


def _electrode_signal_mv(carrier, envelope_mv, wander, electrode_noise, mains):
    """The electrode's signal without the motion artefact, mV (floats or arrays alike): the
    unit-RMS carrier scaled to the wanted envelope, plus baseline wander, electrode noise and
    mains hum."""
    return carrier * (envelope_mv / RECTIFIED_MEAN_PER_RMS) + wander + electrode_noise + mains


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
        self._mains_omega = 2 * math.pi * settings.mains_hz / self.fs_hz  # rad per sample
        self._motion_mv_per_rad_s = settings.motion_artefact_mv_per_rad_s
        self._range_mv = settings.amplifier_range_mv
        #: The current block's parts, (block_samples, n_channels) each: carrier (unit RMS),
        #: baseline wander, electrode noise and mains hum (mV).
        self._block = (np.empty((0, n_channels)),) * 4
        #: The same parts as flat lists of Python floats (sample-major; flat, because a
        #: list per sample would make the garbage collector run).
        self._block_floats: tuple[list[float], ...] = ([],) * 4
        self._block_start = 0  # sample index of the current block's first sample
        self._pos = 0
        #: Index of the next sample to be produced (sample n is at t = n / fs_hz).
        self.next_index = 0

    def _refill(self) -> None:
        """Draw and shape the next block; everything in it depends only on the sample index."""
        n = self.settings.block_samples
        self._block_start += len(self._block[0])
        white = self._rng.standard_normal((n, 3, self.n_channels))
        carrier, self._carrier_zi = signal.sosfilt(
            self._carrier_sos, white[:, 0], axis=0, zi=self._carrier_zi
        )
        wander, self._wander_zi = signal.sosfilt(
            self._wander_sos, white[:, 1], axis=0, zi=self._wander_zi
        )
        index = np.arange(self._block_start, self._block_start + n)
        mains = self.settings.mains_amplitude_mv * np.sin(
            self._mains_omega * index[:, None] + self._mains_phase
        )
        self._block = (carrier * self._carrier_scale, wander * self._wander_scale,
                       white[:, 2] * self.settings.electrode_noise_mv, mains)
        self._block_floats = tuple(part.ravel().tolist() for part in self._block)
        self._pos = 0

    def _take(self, k: int) -> tuple[np.ndarray, ...]:
        """The next ``k`` samples of each part of the block (see ``_block``)."""
        pos = self._pos
        if pos + k <= len(self._block[0]):  # the usual case: within the current block
            self._pos = pos + k
            return tuple(part[pos:pos + k] for part in self._block)
        pieces = []
        while k > 0:
            if self._pos == len(self._block[0]):
                self._refill()
            n = min(k, len(self._block[0]) - self._pos)
            pieces.append(self._take(n))
            k -= n
        return tuple(np.concatenate(part) for part in zip(*pieces, strict=True))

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
        carrier, wander, electrode_noise, mains = self._take(k)
        raw = _electrode_signal_mv(carrier, envelope_mv, wander, electrode_noise, mains)
        if velocity_rad_s is not None:
            raw += self._motion_mv_per_rad_s * np.asarray(velocity_rad_s)[:, None]
        if disturbance_mv is not None:
            raw += disturbance_mv
        self.next_index += k
        return np.clip(raw, -self._range_mv, self._range_mv)

    def synthesize_flat(
        self,
        envelope_mv: list[float],
        velocity_rad_s: list[float] | None = None,
        disturbance_mv: list[float] | None = None,
    ) -> list[float]:
        """``synthesize`` in Python floats, for a few samples: the same numbers, without
        numpy's cost per call (the backend's four or five samples per tick).

        Parameters
        ----------
        envelope_mv : list of float, length k × n_channels
            Wanted muscle envelope, mV, ≥ 0: ``synthesize``'s (k, n_channels) array,
            flattened (sample by sample, each channel by channel).
        velocity_rad_s : list of float, length k, optional
            Joint velocity at each sample, rad/s (drives the motion artefact).
        disturbance_mv : list of float, length n_channels, optional
            Extra signal added to every sample before the amplifier clips (fault
            injection), mV.

        Returns
        -------
        list of float, length k × n_channels
            Raw EMG, mV, clipped at ±``amplifier_range_mv`` (NaN stays NaN, as in
            ``synthesize``), flattened as ``envelope_mv``.
        """
        n_ch = self.n_channels
        k = len(envelope_mv) // n_ch
        if self._pos == len(self._block[0]):
            self._refill()
        if self._pos + k > len(self._block[0]):  # across two blocks: sample by sample
            return [x for i in range(k) for x in self.synthesize_flat(
                envelope_mv[i * n_ch:(i + 1) * n_ch],
                None if velocity_rad_s is None else velocity_rad_s[i:i + 1], disturbance_mv)]
        first, end = self._pos * n_ch, (self._pos + k) * n_ch
        self._pos += k
        self.next_index += k
        carrier, wander, electrode_noise, mains = self._block_floats
        # _electrode_signal_mv, written out (a call per value costs more than the sum)
        raw = [c * (e / RECTIFIED_MEAN_PER_RMS) + w + n + h for c, e, w, n, h in
               zip(carrier[first:end], envelope_mv, wander[first:end],
                   electrode_noise[first:end], mains[first:end], strict=True)]
        if velocity_rad_s is not None:
            motion = [self._motion_mv_per_rad_s * v for v in velocity_rad_s]
            raw = [x + motion[i // n_ch] for i, x in enumerate(raw)]
        if disturbance_mv is not None:
            raw = [x + disturbance_mv[i % n_ch] for i, x in enumerate(raw)]
        limit = self._range_mv
        return [-limit if x < -limit else limit if x > limit else x for x in raw]

    def sample_times(self, k: int) -> np.ndarray:
        """Times (s) of the next ``k`` samples, ``n / fs_hz``, without producing them."""
        return np.arange(self.next_index, self.next_index + k) / self.fs_hz
