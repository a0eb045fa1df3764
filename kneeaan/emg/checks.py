"""Signal checks on raw EMG: flat line, clipping, non-finite samples, mains, staleness.

Each check gives a typed verdict per channel (:class:`ChannelVerdict`, with the
:class:`SignalFault` bits it found) so the safety supervisor can act on it (DESIGN §6:
stale, flat, saturated or non-finite EMG switches the HTE off; mains contamination is a
quality warning). :func:`check_window` checks one window offline; :class:`SignalMonitor`
runs the same checks on a sliding window in the control loop, cheaply: non-finite samples
and staleness on every call, the window statistics every ``check_interval_s``.

Units: EMG in mV, times in s, frequencies in Hz.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from kneeaan.config import FrozenModel
from kneeaan.errors import DataError


class SignalFault(enum.IntFlag):
    """What is wrong with an EMG channel (several bits may be set)."""

    NONE = 0
    NONFINITE = 1 << 0  # NaN or ±inf samples
    FLAT = 1 << 1  # peak-to-peak below the flat threshold (lead off, dropout)
    SATURATED = 1 << 2  # samples stuck at the amplifier's range (clipping)
    MAINS = 1 << 3  # most of the power at the mains frequency
    STALE = 1 << 4  # no new samples for longer than allowed


#: Faults that make the EMG unusable for the HTE (DESIGN §6: τ̂h = 0, passive mode).
HTE_BLOCKING = SignalFault.NONFINITE | SignalFault.FLAT | SignalFault.SATURATED | SignalFault.STALE


class SignalCheckSettings(FrozenModel):
    """Thresholds of the EMG signal checks.

    Attributes
    ----------
    window_s : float
        Length of the analysed window, s.
    check_interval_s : float
        How often :class:`SignalMonitor` re-evaluates the window statistics, s.
    flat_ptp_mv : float
        A channel whose peak-to-peak amplitude in the window is below this is flat, mV.
    saturation_mv : float or None
        Amplifier range, mV: samples with ``|x| ≥ 0.999·saturation_mv`` count as clipped,
        and a flat line at the range is saturated, not flat. None: samples within 0.1 % of
        the window's own largest ``|x|`` count (a clipped signal sits on a plateau; a
        natural one reaches its maximum once or, quantised, a few times), and the window's
        crest factor must also be below ``saturation_crest``.
    saturation_fraction : float
        Fraction of clipped samples above which the channel is saturated.
    saturation_crest : float
        Without a known range: largest ``max|x| / RMS`` of a saturated window. Clipping
        flattens the peaks (crest ≈ 1–2); unclipped EMG has 3–5 over a 0.25 s window.
    saturation_min_mv : float
        Without a known range: a plateau below this amplitude is not clipping, mV. A
        converter quantises a near-silent channel to a few levels, which then recur at the
        window's maximum with a crest factor near 2.5 (seen on real 12-bit recordings);
        amplifier rails lie at millivolts.
    mains_hz : float or None
        Mains frequency (50 or 60 Hz); None disables the mains check.
    mains_fraction : float
        Fraction of the window's variance at the mains frequency above which the channel is
        contaminated.
    stale_after_s : float
        No new sample for longer than this is a stale stream, s.
    """

    window_s: float = Field(0.25, gt=0, description="analysis window, s")
    check_interval_s: float = Field(0.02, gt=0, description="re-check period, s")
    flat_ptp_mv: float = Field(1e-3, ge=0, description="flat-line peak-to-peak, mV")
    saturation_mv: float | None = Field(None, gt=0, description="amplifier range, mV")
    saturation_fraction: float = Field(0.01, gt=0, le=1, description="clipped fraction")
    saturation_crest: float = Field(2.5, gt=1, description="crest factor of clipped EMG")
    saturation_min_mv: float = Field(0.5, ge=0, description="smallest clipping level, mV")
    mains_hz: float | None = Field(50.0, gt=0, description="mains frequency, Hz")
    mains_fraction: float = Field(0.5, gt=0, le=1, description="mains variance fraction")
    stale_after_s: float = Field(0.05, gt=0, description="staleness limit, s")


@dataclass(frozen=True)
class ChannelVerdict:
    """Result of the checks on one channel.

    Attributes
    ----------
    channel : int
    faults : SignalFault
        Bits found (``SignalFault.NONE`` when clean).
    ptp_mv : float
        Peak-to-peak amplitude of the window, mV (NaN with non-finite samples).
    saturated_fraction : float
        Fraction of samples counted as clipped.
    mains_fraction : float
        Fraction of the variance at the mains frequency (NaN when the check is off).
    """

    channel: int
    faults: SignalFault
    ptp_mv: float
    saturated_fraction: float
    mains_fraction: float

    @property
    def ok(self) -> bool:
        """True when no fault bit is set."""
        return self.faults == SignalFault.NONE


@dataclass(frozen=True)
class SignalVerdict:
    """Verdicts of all channels of one window."""

    channels: tuple[ChannelVerdict, ...]

    @property
    def faults(self) -> SignalFault:
        """Union of every channel's fault bits."""
        out = SignalFault.NONE
        for ch in self.channels:
            out |= ch.faults
        return out

    @property
    def hte_usable(self) -> bool:
        """False when any channel has a fault that must switch the HTE off."""
        return not (self.faults & HTE_BLOCKING)


def _window_stats(x: np.ndarray, settings: SignalCheckSettings,
                  basis: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, ...]:
    """Per-channel peak-to-peak, clipped fraction and mains fraction of a finite window.

    ``x`` is channel-major, shape (n_channels, n_samples): each channel's samples are
    contiguous, so every reduction runs along a contiguous row (a reduction over axis 0 of
    a time-major (n, 2) window costs ~8x more).
    """
    n, n_ch = x.shape[1], x.shape[0]
    x_max = x.max(axis=1)
    x_min = x.min(axis=1)
    ptp = x_max - x_min
    sum_sq_ch = np.einsum("ij,ij->i", x, x).tolist()  # Python floats for the scalar tail
    sat_mv = settings.saturation_mv
    if sat_mv is not None:
        clipped = np.count_nonzero(np.abs(x) >= 0.999 * sat_mv, axis=1) / n
    else:
        clipped_ch = [0.0] * n_ch
        for ch, (hi, lo, sq) in enumerate(zip(x_max.tolist(), x_min.tolist(), sum_sq_ch,
                                              strict=True)):
            peak = max(hi, -lo)  # max |x|
            rms = math.sqrt(sq / n)
            # a natural crest factor means the plateau is quantisation, not clipping: the
            # clipped count is only taken on a channel with a real plateau
            if peak < settings.saturation_crest * rms and peak >= settings.saturation_min_mv:
                clipped_ch[ch] = np.count_nonzero(np.abs(x[ch]) >= 0.999 * peak) / n
        clipped = np.array(clipped_ch)
    if basis is None:
        mains = np.full(n_ch, np.nan)
    else:
        rows, sums = basis
        sum_c, sum_s = sums.tolist()
        mains_ch = []
        projections = (x @ rows.T).tolist()  # per channel: cos and sin projection
        for sx, sq, (proj_c, proj_s) in zip(x.sum(axis=1).tolist(), sum_sq_ch, projections,
                                             strict=True):
            mean = sx / n
            var = sq / n - mean * mean
            if var > 0:
                pc = proj_c - sum_c * mean
                ps = proj_s - sum_s * mean
                amp2 = (2.0 / n) ** 2 * (pc * pc + ps * ps)  # squared mains amplitude, mV²
                mains_ch.append(0.5 * amp2 / var)
            else:
                mains_ch.append(0.0)
        mains = np.array(mains_ch)
    return ptp, clipped, mains


def _mains_basis(n: int, fs_hz: float, mains_hz: float | None
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """Rows cos, sin at the mains frequency over ``n`` samples, and their sums."""
    if mains_hz is None or mains_hz >= fs_hz / 2:
        return None
    phase = 2 * math.pi * mains_hz / fs_hz * np.arange(n)
    rows = np.vstack([np.cos(phase), np.sin(phase)])
    return rows, rows.sum(axis=1)


_NONFINITE, _FLAT, _SATURATED, _MAINS, _STALE = (
    int(SignalFault.NONFINITE), int(SignalFault.FLAT), int(SignalFault.SATURATED),
    int(SignalFault.MAINS), int(SignalFault.STALE))


def _faults(ptp, clipped, mains, settings: SignalCheckSettings) -> list[int]:
    """Fault bits (int) per channel from the window statistics."""
    flat_mv, range_known = settings.flat_ptp_mv, settings.saturation_mv is not None
    saturated, mains_limit = settings.saturation_fraction, settings.mains_fraction
    out = []
    # Python floats: comparing numpy scalars costs several µs per window in the loop
    for p, c, m in zip(np.asarray(ptp).tolist(), np.asarray(clipped).tolist(),
                       np.asarray(mains).tolist(), strict=True):
        f = 0
        if p < flat_mv:
            # stuck at the amplifier's range (all samples clipped) is saturation
            f |= _SATURATED if range_known and c >= 1.0 else _FLAT
        elif c >= saturated:
            f |= _SATURATED
        if m > mains_limit:
            f |= _MAINS
        out.append(f)
    return out


def check_window(raw, fs_hz: float, settings: SignalCheckSettings | None = None
                 ) -> SignalVerdict:
    """Check one window of raw EMG.

    Parameters
    ----------
    raw : array_like, shape (n_samples, n_channels)
        Raw EMG, mV.
    fs_hz : float
        Sampling rate, Hz.
    settings : SignalCheckSettings, optional

    Returns
    -------
    SignalVerdict
        One :class:`ChannelVerdict` per channel. A flat channel is not also reported as
        saturated. Staleness needs timing and is judged by :class:`SignalMonitor`.
    """
    settings = settings or SignalCheckSettings()
    x = np.asarray(raw, dtype=float)
    if x.ndim != 2 or x.shape[0] < 2:
        raise DataError(f"EMG window must be (n_samples >= 2, n_channels), got {x.shape}")
    finite = np.isfinite(x).all(axis=0)
    clean = np.where(np.isfinite(x), x, 0.0)
    ptp, clipped, mains = _window_stats(clean.T.copy(), settings,
                                        _mains_basis(x.shape[0], fs_hz, settings.mains_hz))
    faults = _faults(ptp, clipped, mains, settings)
    verdicts = []
    for ch, f in enumerate(faults):
        if not finite[ch]:
            verdicts.append(ChannelVerdict(ch, SignalFault.NONFINITE, math.nan, math.nan,
                                           math.nan))
        else:
            verdicts.append(ChannelVerdict(ch, SignalFault(f), float(ptp[ch]), float(clipped[ch]),
                                           float(mains[ch])))
    return SignalVerdict(tuple(verdicts))


class SignalMonitor:
    """Sliding-window signal checks for the control loop.

    Parameters
    ----------
    fs_hz : float
        EMG sampling rate, Hz.
    n_channels : int
    settings : SignalCheckSettings, optional

    Notes
    -----
    Samples go into a doubled, channel-major ring buffer, so the window is always one
    contiguous slice per channel in time order. Non-finite samples and staleness are judged
    on every :meth:`update`; flat, saturation and mains every ``check_interval_s`` once the
    window is full (before that those bits stay clear). A non-finite sample latches
    ``NONFINITE`` on its channel until it has left the window.
    """

    def __init__(self, fs_hz: float, n_channels: int = 2,
                 settings: SignalCheckSettings | None = None):
        self.settings = settings or SignalCheckSettings()
        self.fs_hz = float(fs_hz)
        self.n_channels = int(n_channels)
        self._n = max(2, int(round(self.settings.window_s * self.fs_hz)))
        self._ring = np.zeros((self.n_channels, 2 * self._n))
        # the same memory as (channel, copy, sample): one assignment writes both copies
        self._ring_pairs = self._ring.reshape(self.n_channels, 2, self._n)
        self._write = 0  # next write position; the full window is ring[:, write:write + n]
        self._count = 0  # samples held (saturates at the window length)
        self._since_check = 0
        self._check_every = max(1, int(round(self.settings.check_interval_s * self.fs_hz)))
        self._basis = _mains_basis(self._n, self.fs_hz, self.settings.mains_hz)
        self._last_nonfinite = [-1] * self.n_channels  # sample index (Python ints: per tick)
        self._stale_after_s = self.settings.stale_after_s
        self._total = 0
        self._last_sample_t: float | None = None
        self._stale = False
        self._window_faults = [0] * self.n_channels
        self._stats = (np.full(self.n_channels, np.nan),) * 3
        #: Union of the fault bits of all channels after the last update (int).
        self.status = 0

    def reset(self) -> None:
        """Forget every sample (e.g. after the stream was restarted)."""
        self.__init__(self.fs_hz, self.n_channels, self.settings)

    def _push(self, x: np.ndarray) -> None:
        n = self._n
        if x.shape[0] > n:
            x = x[-n:]
        k = x.shape[0]
        w = self._write
        first = min(k, n - w)
        pairs = self._ring_pairs
        xt = x.T[:, None, :]
        if first == k:
            pairs[:, :, w:w + k] = xt
        else:
            pairs[:, :, w:w + first] = xt[:, :, :first]
            pairs[:, :, :k - first] = xt[:, :, first:]
        self._write = (w + k) % n
        self._count = min(n, self._count + k)

    def update(self, chunk, t_s: float, *, stale: bool = False) -> int:
        """Add one chunk of raw samples and return the current fault bits.

        Parameters
        ----------
        chunk : ndarray, shape (k, n_channels)
            New raw EMG, mV (``k`` may be 0).
        t_s : float
            Current time (tick time), s; used for staleness only.
        stale : bool
            The source itself reports a stale stream.

        Returns
        -------
        int
            Union of :class:`SignalFault` bits over all channels (0 when clean).
        """
        x = chunk if type(chunk) is np.ndarray and chunk.dtype == np.float64 else np.asarray(
            chunk, dtype=float)
        k = x.shape[0]
        if k:
            # the sum is finite when every sample is (an overflowing sum only costs the check)
            if not math.isfinite(x.sum()) and (bad := ~np.isfinite(x)).any():
                rows = np.nonzero(bad.any(axis=1))[0]
                for ch in np.nonzero(bad.any(axis=0))[0]:
                    last_row = rows[bad[rows, ch]].max()
                    self._last_nonfinite[ch] = self._total + int(last_row)
                x = np.where(bad, 0.0, x)
            self._push(x)
            self._total += k
            self._last_sample_t = t_s
            self._since_check += k
        elif self._last_sample_t is None:
            self._last_sample_t = t_s
        if self._count == self._n and self._since_check >= self._check_every:
            self._since_check = 0
            window = self._ring[:, self._write:self._write + self._n]
            self._stats = _window_stats(window, self.settings, self._basis)
            self._window_faults = _faults(*self._stats, self.settings)
        is_stale = stale or (t_s - self._last_sample_t > self._stale_after_s)
        self._stale = is_stale
        status = 0
        for ch in range(self.n_channels):
            status |= self._channel_bits(ch)
        self.status = status
        return status

    def _channel_bits(self, channel: int) -> int:
        f = self._window_faults[channel]
        last = self._last_nonfinite[channel]
        if last >= 0 and self._total - last <= self._n:
            f |= _NONFINITE
        if self._stale:
            f |= _STALE
        return f

    def channel_faults(self, channel: int) -> SignalFault:
        """Fault bits of one channel as of the last update."""
        return SignalFault(self._channel_bits(channel))

    def verdict(self) -> SignalVerdict:
        """Typed verdict of the last update (allocates: for events, not every tick)."""
        ptp, clipped, mains = self._stats
        return SignalVerdict(tuple(
            ChannelVerdict(ch, self.channel_faults(ch), float(ptp[ch]), float(clipped[ch]),
                           float(mains[ch]))
            for ch in range(self.n_channels)
        ))
