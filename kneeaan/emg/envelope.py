"""EMG envelope: band-pass, full-wave rectification, low-pass (paper §"EMG Measurement").

Two forms of the same chain:

- :func:`envelope` processes a whole recording, zero-phase (forward-backward) by default or
  causal (``causal=True``, exactly what the control loop computes);
- :class:`EnvelopeFilter` is the streaming, causal form for the control loop: it carries the
  second-order-section state across chunks of any size, so a signal fed in chunks gives the
  one-shot causal result.

The filters are Butterworth designs in SOS form from :mod:`scipy.signal`. A causal filter
has its −3 dB points at the settings; the zero-phase filter applies a single pass twice, so
its edges are pre-shifted (by the Butterworth order) to keep the −3 dB points of the
forward-backward result at the settings too.

Units: raw EMG and envelope in mV, frequencies in Hz, delays in s.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from pydantic import Field, model_validator
from scipy import signal

# scipy's own SOS kernel, the one ``scipy.signal.sosfilt`` calls after validating its
# arguments. ``sosfilt`` spends ~30 µs per call on checks and copies, more than the whole
# per-tick budget; the loop calls the kernel on preallocated, validated buffers (state
# layout (n_channels, n_sections, 2), data (n_channels, k) C-contiguous, both in place).
# The tests compare every streaming result with the public ``sosfilt``.
from scipy.signal._sosfilt import _sosfilt as _sos_kernel

from kneeaan.config import FrozenModel
from kneeaan.errors import DataError

#: Highest usable band-pass edge as a fraction of the Nyquist frequency.
NYQUIST_FRACTION = 0.9


class EnvelopeWarning(UserWarning):
    """A requested envelope setting could not be honoured exactly (e.g. clipped edge)."""


class EnvelopeSettings(FrozenModel):
    """Settings of the envelope chain (band-pass → rectify → low-pass).

    Attributes
    ----------
    bandpass_low_hz, bandpass_high_hz : float
        −3 dB edges of the Butterworth band-pass, Hz (paper: 10 and 500 Hz). The upper edge
        is clipped to ``0.9·fs/2`` with an :class:`EnvelopeWarning` when ``fs`` is too low.
    bandpass_order : int
        Order of the Butterworth prototype; the band-pass has twice this order.
    lowpass_hz : float
        −3 dB cut-off of the envelope low-pass, Hz (paper: 2 Hz). A higher cut-off (4–6 Hz)
        shortens the envelope's delay at the cost of ripple (DESIGN §1.3).
    lowpass_order : int
        Order of the Butterworth low-pass (2 delays the envelope by ≈ √2/(2π·fc) s).
    notch_hz : float or None
        Optional mains notch (IIR notch at 50 or 60 Hz) applied with the band-pass.
    notch_quality : float
        Quality factor of the notch (centre / −3 dB bandwidth).
    """

    bandpass_low_hz: float = Field(10.0, gt=0, description="band-pass lower edge, Hz")
    bandpass_high_hz: float = Field(500.0, gt=0, description="band-pass upper edge, Hz")
    bandpass_order: int = Field(4, ge=1, le=8, description="band-pass prototype order")
    lowpass_hz: float = Field(2.0, gt=0, description="envelope low-pass cut-off, Hz")
    lowpass_order: int = Field(2, ge=1, le=8, description="envelope low-pass order")
    notch_hz: float | None = Field(None, gt=0, description="mains notch centre, Hz")
    notch_quality: float = Field(30.0, gt=0, description="notch quality factor")

    @model_validator(mode="after")
    def _edges_ordered(self):
        if self.bandpass_high_hz <= self.bandpass_low_hz:
            raise ValueError(
                f"bandpass_high_hz ({self.bandpass_high_hz}) must exceed bandpass_low_hz "
                f"({self.bandpass_low_hz})"
            )
        return self


@dataclass(frozen=True)
class EnvelopeDesign:
    """The designed filters of one envelope chain at one sampling rate.

    Attributes
    ----------
    fs_hz : float
        Sampling rate, Hz.
    bandpass_sos : ndarray, shape (n_sections, 6)
        Band-pass (and notch) sections.
    lowpass_sos : ndarray, shape (n_sections, 6)
        Envelope low-pass sections.
    bandpass_edges_hz : tuple of float
        Edges actually designed, Hz (after Nyquist clipping and zero-phase pre-shift).
    lowpass_hz : float
        Low-pass cut-off actually designed, Hz.
    zero_phase : bool
        Whether this design is meant to be applied forward-backward.
    """

    fs_hz: float
    bandpass_sos: np.ndarray
    lowpass_sos: np.ndarray
    bandpass_edges_hz: tuple[float, float]
    lowpass_hz: float
    zero_phase: bool


@dataclass(frozen=True)
class EnvelopeDelay:
    """Group delay the causal chain adds to the envelope, s.

    Attributes
    ----------
    bandpass_s : float
        Band-pass group delay at the band's geometric centre, s.
    lowpass_s : float
        Low-pass group delay near DC (at a tenth of the cut-off), s; the dominant part.
    total_s : float
        Sum: how far the causal envelope lags the muscle activity, s.
    """

    bandpass_s: float
    lowpass_s: float
    total_s: float


def _forward_backward_factor(order: int) -> float:
    """Ratio f₋₃dB(forward-backward) / f₋₃dB(single pass) of a Butterworth of ``order``."""
    return (math.sqrt(2.0) - 1.0) ** (1.0 / (2 * order))


def design_envelope(
    settings: EnvelopeSettings, fs_hz: float, *, zero_phase: bool = False
) -> EnvelopeDesign:
    """Design the band-pass and low-pass of the envelope chain.

    Parameters
    ----------
    settings : EnvelopeSettings
        Edges, cut-off and orders.
    fs_hz : float
        Sampling rate of the raw EMG, Hz.
    zero_phase : bool
        Design for forward-backward use: the edges are moved outwards so that the squared
        magnitude is −3 dB at the settings.

    Returns
    -------
    EnvelopeDesign

    Warns
    -----
    EnvelopeWarning
        When the upper band edge is clipped below the Nyquist frequency.
    """
    if not (math.isfinite(fs_hz) and fs_hz > 0):
        raise DataError(f"EMG sampling rate must be a positive number of Hz, got {fs_hz!r}")
    nyquist = fs_hz / 2.0
    k_bp = _forward_backward_factor(settings.bandpass_order) if zero_phase else 1.0
    k_lp = _forward_backward_factor(settings.lowpass_order) if zero_phase else 1.0
    low = settings.bandpass_low_hz * k_bp
    high = settings.bandpass_high_hz / k_bp
    limit = NYQUIST_FRACTION * nyquist
    if high > limit:
        warnings.warn(
            f"EMG band-pass upper edge {settings.bandpass_high_hz} Hz is too close to the "
            f"Nyquist frequency {nyquist} Hz at fs = {fs_hz} Hz; clipped to {limit:.1f} Hz",
            EnvelopeWarning,
            stacklevel=2,
        )
        high = limit
    if low >= high:
        raise DataError(
            f"EMG band-pass lower edge {settings.bandpass_low_hz} Hz leaves no band below "
            f"{high:.1f} Hz at fs = {fs_hz} Hz"
        )
    lp = settings.lowpass_hz / k_lp
    if lp >= limit:
        raise DataError(
            f"EMG low-pass cut-off {settings.lowpass_hz} Hz must lie below {limit:.1f} Hz "
            f"at fs = {fs_hz} Hz"
        )
    bandpass = signal.butter(
        settings.bandpass_order, [low, high], btype="bandpass", fs=fs_hz, output="sos"
    )
    if settings.notch_hz is not None:
        if settings.notch_hz >= nyquist:
            raise DataError(
                f"EMG notch {settings.notch_hz} Hz must lie below the Nyquist frequency "
                f"{nyquist} Hz"
            )
        b, a = signal.iirnotch(settings.notch_hz, settings.notch_quality, fs=fs_hz)
        bandpass = np.vstack([bandpass, signal.tf2sos(b, a)])
    lowpass = signal.butter(settings.lowpass_order, lp, btype="lowpass", fs=fs_hz, output="sos")
    return EnvelopeDesign(
        fs_hz=float(fs_hz),
        bandpass_sos=np.ascontiguousarray(bandpass, dtype=float),
        lowpass_sos=np.ascontiguousarray(lowpass, dtype=float),
        bandpass_edges_hz=(float(low), float(high)),
        lowpass_hz=float(lp),
        zero_phase=zero_phase,
    )


def _sos_group_delay_s(sos: np.ndarray, freq_hz: float, fs_hz: float) -> float:
    """Group delay (s) of a cascade of sections at one frequency: sum over the sections."""
    total = 0.0
    for section in sos:
        _, gd = signal.group_delay((section[:3], section[3:]), w=[freq_hz], fs=fs_hz)
        total += float(gd[0])
    return total / fs_hz


def causal_delay(settings: EnvelopeSettings, fs_hz: float) -> EnvelopeDelay:
    """Group delay the causal envelope chain adds (DESIGN §1.3; it matters for the lead k1).

    Parameters
    ----------
    settings : EnvelopeSettings
    fs_hz : float
        Sampling rate of the raw EMG, Hz.

    Returns
    -------
    EnvelopeDelay
        Band-pass delay at the band's geometric centre (the carrier the envelope rides on),
        low-pass delay at a tenth of its cut-off (≈ the DC value, what the slow envelope
        sees), and their sum, s. For the paper's 2 Hz 2nd-order low-pass ≈ 0.11 s.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EnvelopeWarning)
        design = design_envelope(settings, fs_hz)
    low, high = design.bandpass_edges_hz
    bandpass = _sos_group_delay_s(design.bandpass_sos, math.sqrt(low * high), fs_hz)
    lowpass = _sos_group_delay_s(design.lowpass_sos, 0.1 * design.lowpass_hz, fs_hz)
    return EnvelopeDelay(bandpass_s=bandpass, lowpass_s=lowpass, total_s=bandpass + lowpass)


def _as_samples(raw, name: str = "raw") -> tuple[np.ndarray, bool]:
    """``raw`` as float (n, n_channels); flag whether it was 1-D."""
    arr = np.asarray(raw, dtype=float)
    if arr.ndim == 1:
        return arr[:, None], True
    if arr.ndim != 2:
        raise DataError(f"{name} must be (n_samples,) or (n_samples, n_channels), "
                        f"got shape {arr.shape}")
    return arr, False


def envelope(raw, fs_hz: float, *, causal: bool = False,
             settings: EnvelopeSettings | None = None) -> np.ndarray:
    """Envelope of raw EMG: band-pass, full-wave rectification, low-pass.

    Parameters
    ----------
    raw : array_like, shape (n_samples,) or (n_samples, n_channels)
        Raw EMG, mV; channel 0 the extensor, channel 1 the flexor.
    fs_hz : float
        Sampling rate, Hz.
    causal : bool
        False (default): zero-phase (forward-backward, no delay) for offline analysis.
        True: the causal chain from rest, identical to :class:`EnvelopeFilter`'s output.
    settings : EnvelopeSettings, optional
        Defaults to the paper's 10–500 Hz band-pass and 2 Hz low-pass.

    Returns
    -------
    ndarray
        Envelope in mV, same shape as ``raw``.
    """
    settings = settings or EnvelopeSettings()
    x, was_1d = _as_samples(raw)
    if not np.all(np.isfinite(x)):
        raise DataError("raw EMG holds non-finite samples; check the recording first")
    design = design_envelope(settings, fs_hz, zero_phase=not causal)
    if causal:
        band = signal.sosfilt(design.bandpass_sos, x, axis=0)
        env = signal.sosfilt(design.lowpass_sos, np.abs(band), axis=0)
    else:
        need = 3 * (2 * max(len(design.bandpass_sos), len(design.lowpass_sos)) + 1)
        if x.shape[0] <= need:
            raise DataError(f"zero-phase envelope needs more than {need} samples, "
                            f"got {x.shape[0]}")
        band = signal.sosfiltfilt(design.bandpass_sos, x, axis=0)
        env = signal.sosfiltfilt(design.lowpass_sos, np.abs(band), axis=0)
    return env[:, 0] if was_1d else env


class EnvelopeFilter:
    """Streaming causal envelope for the control loop.

    Parameters
    ----------
    fs_hz : float
        EMG sampling rate, Hz.
    n_channels : int
        Number of EMG channels.
    settings : EnvelopeSettings, optional
        Defaults to the paper's chain.

    Notes
    -----
    The filter starts at rest (zero state), as ``envelope(..., causal=True)`` does. A chunk
    holding non-finite samples leaves a non-finite :attr:`latest` for that call and resets
    the state, so the filter recovers once the signal is clean again (the signal checks of
    :mod:`kneeaan.emg.checks` report the fault). Working buffers are allocated once per
    distinct chunk length and reused: the loop's steady state allocates nothing when it
    calls :meth:`update`.
    """

    def __init__(self, fs_hz: float, n_channels: int = 2,
                 settings: EnvelopeSettings | None = None):
        if int(n_channels) != n_channels or n_channels < 1:
            raise DataError(f"n_channels must be a positive integer, got {n_channels!r}")
        self.settings = settings or EnvelopeSettings()
        self.fs_hz = float(fs_hz)
        self.n_channels = int(n_channels)
        self.design = design_envelope(self.settings, self.fs_hz)
        self._bp = self.design.bandpass_sos
        self._lp = self.design.lowpass_sos
        # kernel layout: state (n_channels, n_sections, 2)
        self._zi_bp = np.zeros((self.n_channels, len(self._bp), 2))
        self._zi_lp = np.zeros((self.n_channels, len(self._lp), 2))
        self._buffers: dict[int, np.ndarray] = {}
        #: Newest envelope value per channel, mV (zero before the first sample).
        self.latest = np.zeros(self.n_channels)
        self._latest_view = self.latest.view()
        self._latest_view.flags.writeable = False

    @property
    def delay(self) -> EnvelopeDelay:
        """Group delay this causal chain adds to the envelope, s."""
        return causal_delay(self.settings, self.fs_hz)

    def reset(self) -> None:
        """Return to rest: zero filter state and zero :attr:`latest`."""
        self._zi_bp.fill(0.0)
        self._zi_lp.fill(0.0)
        self.latest.fill(0.0)

    def _buffer(self, k: int) -> np.ndarray:
        buf = self._buffers.get(k)
        if buf is None:
            buf = np.empty((self.n_channels, k))
            self._buffers[k] = buf
        return buf

    def _run(self, chunk) -> np.ndarray | None:
        """Filter ``chunk`` (k, n_channels) into the working buffer (n_channels, k)."""
        x = chunk if isinstance(chunk, np.ndarray) else np.asarray(chunk, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.n_channels:
            raise DataError(f"EMG chunk must have shape (k, {self.n_channels}), "
                            f"got {x.shape}")
        k = x.shape[0]
        if k == 0:
            return None
        buf = self._buffer(k)
        buf[...] = x.T
        _sos_kernel(self._bp, buf, self._zi_bp)
        np.abs(buf, out=buf)
        _sos_kernel(self._lp, buf, self._zi_lp)
        latest = self.latest
        finite = True
        for ch in range(self.n_channels):
            value = float(buf[ch, k - 1])
            latest[ch] = value
            if not math.isfinite(value):
                finite = False
        if not finite:
            self._zi_bp.fill(0.0)
            self._zi_lp.fill(0.0)
        return buf

    def update(self, chunk) -> np.ndarray:
        """Feed one chunk; return the newest envelope value per channel (no allocation).

        Parameters
        ----------
        chunk : ndarray, shape (k, n_channels)
            New raw samples, mV; ``k`` may be 0 (the previous value is kept).

        Returns
        -------
        ndarray, shape (n_channels,)
            Read-only view of :attr:`latest`, mV: the envelope at the control tick
            (zero-order hold of the newest EMG sample, as the loop resamples it).
        """
        self._run(chunk)
        return self._latest_view

    def process(self, chunk) -> np.ndarray:
        """Feed one chunk; return the envelope of every sample in it.

        Parameters
        ----------
        chunk : array_like, shape (k, n_channels)
            New raw samples, mV; ``k`` may be 0.

        Returns
        -------
        ndarray, shape (k, n_channels)
            Envelope, mV (a new array).
        """
        buf = self._run(chunk)
        if buf is None:
            return np.empty((0, self.n_channels))
        return buf.T.copy()


def hold_at(t_samples, values, t_query, *, initial: float = 0.0) -> np.ndarray:
    """Zero-order hold: the newest value at or before each query time.

    This is how the control loop resamples the envelope: each tick uses the envelope of the
    newest EMG sample it has received.

    Parameters
    ----------
    t_samples : array_like, shape (n,)
        Increasing sample times, s.
    values : array_like, shape (n, ...)
        Values at ``t_samples``.
    t_query : array_like, shape (m,)
        Query times, s.
    initial : float
        Value before the first sample (the filter's rest value).

    Returns
    -------
    ndarray, shape (m, ...)
    """
    t_samples = np.asarray(t_samples, dtype=float)
    values = np.asarray(values, dtype=float)
    if values.shape[0] != t_samples.shape[0]:
        raise DataError(f"values ({values.shape[0]}) and t_samples ({t_samples.shape[0]}) "
                        "differ in length")
    idx = np.searchsorted(t_samples, np.asarray(t_query, dtype=float), side="right") - 1
    out = np.full((idx.shape[0],) + values.shape[1:], float(initial))
    have = idx >= 0
    out[have] = values[idx[have]]
    return out


def control_rate_envelope(raw, fs_hz: float, control_rate_hz: float, *,
                          settings: EnvelopeSettings | None = None,
                          causal: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Envelope at the control rate, as the loop sees it (offline, e.g. for HTE calibration).

    Sample ``i`` of the raw EMG is taken at ``i/fs_hz``; tick ``j`` at ``j/control_rate_hz``
    uses the newest sample at or before its time.

    Parameters
    ----------
    raw : array_like, shape (n_samples, n_channels)
        Raw EMG, mV.
    fs_hz, control_rate_hz : float
        EMG and control rates, Hz.
    settings : EnvelopeSettings, optional
    causal : bool
        True (default) for the loop's causal envelope, False for zero-phase.

    Returns
    -------
    t_s : ndarray, shape (n_ticks,)
        Tick times, s.
    env : ndarray, shape (n_ticks, n_channels)
        Envelope at the ticks, mV.
    """
    env = envelope(raw, fs_hz, causal=causal, settings=settings)
    n = env.shape[0]
    t_emg = np.arange(n) / fs_hz
    n_ticks = int(math.floor((n - 1) / fs_hz * control_rate_hz + 1e-9)) + 1
    t_ctrl = np.arange(n_ticks) / control_rate_hz
    return t_ctrl, hold_at(t_emg - 1e-9 / fs_hz, env, t_ctrl)
