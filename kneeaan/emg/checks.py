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


class _Basis:
    """Precomputed mains basis of a window of ``n`` samples.

    Attributes
    ----------
    matrix : ndarray, shape (n, 3) or (n, 1)
        Columns: ones, and (with the mains check on) cos and sin at the mains frequency
        over the window's sample index; ``window @ matrix`` gives each channel's sum, mV,
        and its two mains projections, mV, in one call.
    sum_cos, sum_sin : float
        Sums of the cos and sin columns (to remove the window mean from the projections).
    mains : bool
        Whether the mains check is on.
    """

    def __init__(self, n: int, fs_hz: float, mains_hz: float | None):
        self.mains = mains_hz is not None and mains_hz < fs_hz / 2
        columns = [np.ones(n)]
        if self.mains:
            phase = 2 * math.pi * mains_hz / fs_hz * np.arange(n)
            columns += [np.cos(phase), np.sin(phase)]
        self.matrix = np.ascontiguousarray(np.column_stack(columns))
        self.sum_cos, self.sum_sin = (
            (float(columns[1].sum()), float(columns[2].sum())) if self.mains else (0.0, 0.0))


#: Relative variance floor of the mains fraction (rounding of ``E[x²] − E[x]²``).
_VAR_FLOOR = 1e-10


def _window_stats(x: np.ndarray, settings: SignalCheckSettings, basis: _Basis
                  ) -> tuple[list[float], list[float], list[float]]:
    """Per-channel peak-to-peak, clipped fraction and mains fraction of a finite window.

    Parameters
    ----------
    x : ndarray, shape (n_channels, n_samples)
        Finite raw EMG, mV, channel-major (each channel's samples contiguous, so every
        reduction runs along a contiguous row).
    settings : SignalCheckSettings
    basis : _Basis
        Built for ``n_samples``.

    Returns
    -------
    ptp_mv, clipped_fraction, mains_fraction : list of float
        One value per channel (mains fraction NaN when the check is off).

    Notes
    -----
    Four numpy calls in the common path (max, min, sum of squares, one product with the
    basis), then scalar arithmetic on Python floats: the cost in the control loop is call
    overhead, not the 2 × 512 samples. The clipped samples are only counted when some
    sample can be clipped: with a known range when the window's largest ``|x|`` reaches it,
    without one when the crest-factor rule finds a plateau.
    """
    n = x.shape[1]
    hi_ch = x.max(axis=1).tolist()
    lo_ch = x.min(axis=1).tolist()
    sum_sq_ch = np.einsum("ij,ij->i", x, x).tolist()
    projections = (x @ basis.matrix).tolist()  # per channel: sum, cos and sin projections
    sat_mv = settings.saturation_mv
    crest, min_mv = settings.saturation_crest, settings.saturation_min_mv
    sum_c, sum_s, scale = basis.sum_cos, basis.sum_sin, 0.5 * (2.0 / n) ** 2
    ptp, clipped, mains = [], [], []
    for ch, (hi, lo, sq, proj) in enumerate(zip(hi_ch, lo_ch, sum_sq_ch, projections,
                                                strict=True)):
        ptp.append(hi - lo)
        peak = max(hi, -lo)  # max |x|
        level = None
        if sat_mv is not None:
            if peak >= 0.999 * sat_mv:  # otherwise no sample reaches the range
                level = 0.999 * sat_mv
        # a natural crest factor means the plateau is quantisation, not clipping: the
        # clipped count is only taken on a channel with a real plateau
        elif peak < crest * math.sqrt(sq / n) and peak >= min_mv:
            level = 0.999 * peak
        clipped.append(0.0 if level is None else
                       np.count_nonzero(np.abs(x[ch]) >= level) / n)
        if not basis.mains:
            mains.append(math.nan)
            continue
        mean_sq = sq / n
        mean = proj[0] / n
        var = mean_sq - mean * mean
        # a variance at the rounding level of the mean square (a constant channel) is 0:
        # the fraction would be rounding noise over rounding noise
        if var > _VAR_FLOOR * mean_sq:
            pc = proj[1] - sum_c * mean
            ps = proj[2] - sum_s * mean
            mains.append(scale * (pc * pc + ps * ps) / var)  # ½·(mains amplitude)² / var
        else:
            mains.append(0.0)
    return ptp, clipped, mains


_NONFINITE, _FLAT, _SATURATED, _MAINS, _STALE = (
    int(SignalFault.NONFINITE), int(SignalFault.FLAT), int(SignalFault.SATURATED),
    int(SignalFault.MAINS), int(SignalFault.STALE))


def _faults(ptp: list[float], clipped: list[float], mains: list[float],
            settings: SignalCheckSettings) -> list[int]:
    """Fault bits (int) per channel from the window statistics (Python floats)."""
    flat_mv, range_known = settings.flat_ptp_mv, settings.saturation_mv is not None
    saturated, mains_limit = settings.saturation_fraction, settings.mains_fraction
    out = []
    for p, c, m in zip(ptp, clipped, mains, strict=True):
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
    ptp, clipped, mains = _window_stats(np.ascontiguousarray(clean.T), settings,
                                        _Basis(x.shape[0], fs_hz, settings.mains_hz))
    faults = _faults(ptp, clipped, mains, settings)
    verdicts = []
    for ch, f in enumerate(faults):
        if not finite[ch]:
            verdicts.append(ChannelVerdict(ch, SignalFault.NONFINITE, math.nan, math.nan,
                                           math.nan))
        else:
            verdicts.append(ChannelVerdict(ch, SignalFault(f), ptp[ch], clipped[ch], mains[ch]))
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
    on every :meth:`update` (or :meth:`screen`); flat, saturation and mains every
    ``check_interval_s`` once the window is full (before that those bits stay clear), in
    :meth:`update` (or :meth:`observe`). A non-finite sample latches
    ``NONFINITE`` on its channel until it has left the window; meanwhile the channel's
    window statistics are those of the window with that sample set to 0.

    Cost: a tick without the window pass is a finite check on the chunk as Python floats
    and one ring write; the pass is four numpy calls on the (n_channels, n) window plus
    scalar arithmetic (see :func:`_window_stats`), so that the ticks that run it are not
    much slower than the others when caches are cold.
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
        self._basis = _Basis(self._n, self.fs_hz, self.settings.mains_hz)
        self._last_nonfinite = [-1] * self.n_channels  # sample index (Python ints: per tick)
        self._stale_after_s = self.settings.stale_after_s
        self._total = 0
        self._last_sample_t: float | None = None
        self._stale = False
        self._window_faults = [0] * self.n_channels
        self._window_status = 0  # union of _window_faults
        self._stats = ([math.nan] * self.n_channels,) * 3
        self._pending: np.ndarray | None = None  # screened, not yet in the window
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
        """Add one chunk of raw samples (:meth:`screen` then :meth:`observe`, same
        parameters) and return the current fault bits (int, 0 when clean)."""
        self.screen(chunk, t_s, stale=stale)
        self.observe()
        return self.status

    def screen(self, chunk, t_s: float, *, stale: bool = False) -> int:
        """The checks a chunk needs before its samples are used: non-finite samples and
        staleness; the window bits are those of the last :meth:`observe`.

        Split from :meth:`observe` so that a chunk's own verdict (may its samples be
        filtered?) is known before the window pass; the control law runs both after the
        torque command, for the next tick (docs/control.md).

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
        if self._pending is not None:
            self.observe()  # the previous chunk was screened but not observed
        x = chunk if type(chunk) is np.ndarray and chunk.dtype == np.float64 else np.asarray(
            chunk, dtype=float)
        k = x.shape[0]
        if k:
            # the sum is finite when every sample is (an overflowing sum only costs the
            # check); summed as Python floats: a numpy reduction costs ~3x more when cold
            if not math.isfinite(sum(x.ravel().tolist())) and (bad := ~np.isfinite(x)).any():
                rows = np.nonzero(bad.any(axis=1))[0]
                for ch in np.nonzero(bad.any(axis=0))[0]:
                    last_row = rows[bad[rows, ch]].max()
                    self._last_nonfinite[ch] = self._total + int(last_row)
                x = np.where(bad, 0.0, x)
            self._pending = x
            self._total += k
            self._last_sample_t = t_s
        elif self._last_sample_t is None:
            self._last_sample_t = t_s
        self._stale = stale or (t_s - self._last_sample_t > self._stale_after_s)
        return self._update_status()

    def observe(self) -> None:
        """Add the last screened chunk to the window and, every ``check_interval_s`` once
        the window is full, evaluate flat, saturation and mains on it."""
        x = self._pending
        if x is None:
            return
        self._pending = None
        self._push(x)
        self._since_check += x.shape[0]
        if self._count == self._n and self._since_check >= self._check_every:
            self._since_check = 0
            window = self._ring[:, self._write:self._write + self._n]
            self._stats = _window_stats(window, self.settings, self._basis)
            self._window_faults = faults = _faults(*self._stats, self.settings)
            window_status = 0
            for f in faults:
                window_status |= f
            self._window_status = window_status
        self._update_status()

    def _update_status(self) -> int:
        status = self._window_status | (_STALE if self._stale else 0)
        total, n = self._total, self._n
        for last in self._last_nonfinite:
            if last >= 0 and total - last <= n:
                status |= _NONFINITE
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
            ChannelVerdict(ch, self.channel_faults(ch), ptp[ch], clipped[ch], mains[ch])
            for ch in range(self.n_channels)
        ))
