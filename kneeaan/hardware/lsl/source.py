"""EMG from a Lab Streaming Layer stream behind the ``EmgSource`` protocol.

Each tick ``read()`` pulls whatever has arrived without blocking into a preallocated
buffer, picks the extensor and flexor channels, scales them to mV and maps the LSL
timestamps (clock-synchronised and dejittered by liblsl) onto the session clock. A stream
that delivers nothing for ``stale_timeout_s`` reads as ``EmgChunk(stale=True)``; the safety
supervisor answers that with its EMG fault (HTE off, DESIGN §6).
"""

from __future__ import annotations

import time

import numpy as np

from kneeaan.errors import ConfigError
from kneeaan.hardware.base import EmgChunk
from kneeaan.hardware.common import SessionClock
from kneeaan.hardware.lsl._sdk import import_pylsl
from kneeaan.hardware.lsl.discovery import resolve_stream
from kneeaan.hardware.lsl.settings import LslSettings
from kneeaan.hardware.lsl.units import scale_to_mv


def _channel_metadata(info) -> list[dict[str, str]]:
    """Per-channel ``label``/``unit``/``type`` from ``desc/channels`` (may be empty)."""
    out = []
    channel = info.desc().child("channels").child("channel")
    while not channel.empty():
        out.append({key: channel.child_value(key) for key in ("label", "unit", "type")})
        channel = channel.next_sibling("channel")
    return out


def _sync_offset_s(info) -> float:
    """``desc/synchronization/offset_mean``, s, or 0 if absent or not a number."""
    text = info.desc().child("synchronization").child_value("offset_mean")
    try:
        value = float(text)
    except ValueError:
        return 0.0
    return value if np.isfinite(value) else 0.0


class LslEmgSource:
    """``EmgSource`` reading one LSL stream.

    Parameters
    ----------
    settings : LslSettings
        Stream selection, channels, scaling, stale timeout.
    clock : SessionClock, optional
        Session clock the timestamps are mapped to; a new one started at ``open()`` if
        omitted.

    Attributes
    ----------
    rate_hz : float
        The stream's nominal rate, Hz (``settings.expected_rate_hz`` or NaN before
        ``open()``).
    n_channels : int
        2: extensor, flexor.
    scale_mv : ndarray, shape (2,)
        Factor to mV per selected channel (after ``open()``).
    stream_name, channel_labels, sync_offset_s
        What the stream declared.
    lost : bool
        liblsl reported the stream lost (stale until the source is reopened).
    """

    n_channels = 2

    def __init__(self, settings: LslSettings, *, clock: SessionClock | None = None) -> None:
        self.settings = settings
        self.rate_hz = settings.expected_rate_hz or float("nan")
        self._clock = clock if clock is not None else SessionClock()
        self._own_clock = clock is None
        self._pylsl = import_pylsl()
        self._inlet = None
        self.scale_mv = np.full(2, np.nan)
        self.stream_name = ""
        self.channel_labels: tuple[str, str] = ("", "")
        self.sync_offset_s = 0.0
        self._index = np.array([0, 1])
        self._raw = np.zeros((0, 0), dtype=np.float32)
        self._lsl_to_monotonic_s = 0.0
        self._last_arrival_s = 0.0
        self._empty_t = np.zeros(0)
        self._empty_samples = np.zeros((0, 2))
        self.samples_received = 0
        self.lost = False

    # -- set-up -------------------------------------------------------------------------

    def open(self) -> None:
        """Resolve the stream, read its metadata and open the inlet.

        Raises
        ------
        DeviceNotFoundError
            If no stream matches (exit code 2).
        ConfigError
            Irregular or unexpected rate, unknown channel, missing or unknown unit.
        """
        pylsl = self._pylsl
        settings = self.settings
        found = resolve_stream(settings)
        inlet = pylsl.StreamInlet(
            found,
            max_buflen=settings.buffer_s,
            # liblsl's silent recovery re-resolves and re-synchronises inside a pull, which
            # blocked a tick for 1.3 s in a test: a lost stream stays lost (stale) instead.
            recover=False,
            processing_flags=pylsl.proc_clocksync | pylsl.proc_dejitter,
        )
        info = inlet.info(timeout=settings.resolve_timeout_s)
        where = f"LSL stream {info.name()!r} ({settings.describe()})"
        rate = float(info.nominal_srate())
        if rate <= 0:
            raise ConfigError(f"{where}: irregular rate; EMG needs a fixed sampling rate")
        expected = settings.expected_rate_hz
        if expected is not None and abs(rate - expected) > 1e-6 * expected:
            raise ConfigError(f"{where}: nominal rate {rate:g} Hz, expected {expected:g} Hz")
        if inlet.np_dtype is None:
            raise ConfigError(f"{where}: string samples; EMG needs a numeric stream")
        n_stream = int(info.channel_count())
        meta = _channel_metadata(info)
        self._index = np.array([self._channel_index(c, meta, n_stream, where)
                                for c in settings.channels])
        self.scale_mv = np.array([self._scale(i, meta, where) for i in self._index])
        self.channel_labels = tuple(
            (meta[i]["label"] if i < len(meta) else "") or f"#{i}" for i in self._index
        )
        self.sync_offset_s = _sync_offset_s(info) if settings.apply_sync_offset else 0.0
        self.stream_name = info.name()
        self.rate_hz = rate
        self._raw = np.zeros((settings.max_samples_per_read, n_stream), dtype=inlet.np_dtype)
        inlet.open_stream(timeout=settings.resolve_timeout_s)
        # With proc_clocksync the first pull waits (~0.6 s here) for liblsl's first clock
        # offset; fetch it now so that no tick ever blocks on it.
        inlet.time_correction(timeout=settings.resolve_timeout_s)
        self._inlet = inlet
        if self._own_clock:
            self._clock.start()
        before = time.monotonic()
        lsl_now = pylsl.local_clock()
        after = time.monotonic()
        self._lsl_to_monotonic_s = 0.5 * (before + after) - lsl_now - self.sync_offset_s
        self._last_arrival_s = time.monotonic()

    def _channel_index(self, channel, meta, n_stream: int, where: str) -> int:
        if isinstance(channel, str):
            labels = [m["label"] for m in meta]
            if channel not in labels:
                shown = ", ".join(repr(x) for x in labels) or "none declared"
                raise ConfigError(
                    f"{where}: no channel labelled {channel!r} in lsl.channels; the stream's "
                    f"labels are {shown}"
                )
            return labels.index(channel)
        if not 0 <= channel < n_stream:
            raise ConfigError(
                f"{where}: lsl.channels index {channel} out of range; the stream has "
                f"{n_stream} channels (0..{n_stream - 1})"
            )
        return int(channel)

    def _scale(self, index: int, meta, where: str) -> float:
        settings = self.settings
        if settings.scale_to_mv is not None:
            return settings.scale_to_mv
        if settings.unit is not None:
            return scale_to_mv(settings.unit, "lsl.unit")
        unit = meta[index]["unit"] if index < len(meta) else ""
        if not unit:
            raise ConfigError(
                f"{where}: channel {index} declares no unit; set lsl.unit (e.g. 'uV') or "
                "lsl.scale_to_mv in the configuration"
            )
        return scale_to_mv(unit, f"{where} channel {index}")

    @property
    def lsl_to_session_s(self) -> float:
        """Added to a (clock-synchronised) LSL timestamp gives session time, s (follows the
        session clock when it is restarted)."""
        return self._lsl_to_monotonic_s - self._clock.origin_monotonic_s

    # -- the tick -----------------------------------------------------------------------

    def read(self) -> EmgChunk:
        """Every sample that arrived since the last call (up to ``max_samples_per_read``).

        Never blocks. ``stale`` is True once nothing has arrived for
        ``settings.stale_timeout_s``, and for good once liblsl reports the stream lost
        (its source went away; it is not silently reconnected mid-session).
        """
        if self._inlet is None:
            raise ConfigError("LslEmgSource.read() before open()")
        try:
            _, stamps = self._inlet.pull_chunk(
                timeout=0.0,
                max_samples=self.settings.max_samples_per_read,
                dest_obj=self._raw,
                as_numpy=True,
            )
        except self._pylsl.util.LostError:
            self.lost = True
            stamps = self._empty_t
        now = time.monotonic()
        k = len(stamps)
        if k:
            self._last_arrival_s = now
            self.samples_received += k
        stale = self.lost or now - self._last_arrival_s > self.settings.stale_timeout_s
        if k == 0:
            return EmgChunk(self._empty_t, self._empty_samples, stale)
        t_s = stamps + (self._lsl_to_monotonic_s - self._clock.origin_monotonic_s)
        samples_mv = self._raw[:k, self._index] * self.scale_mv
        return EmgChunk(t_s, samples_mv, stale)

    def close(self) -> None:
        """Close the inlet."""
        if self._inlet is not None:
            try:
                self._inlet.close_stream()
            finally:
                self._inlet = None
