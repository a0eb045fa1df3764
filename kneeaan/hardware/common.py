"""Pieces shared by the hardware backends: the session clock (and, re-exported, the
device-absent error of ``kneeaan.errors``)."""

from __future__ import annotations

import time

from kneeaan.errors import DeviceNotFoundError

__all__ = ["DeviceNotFoundError", "SessionClock"]


class SessionClock:
    """Monotonic seconds since the session started (the clock of ``JointFeedback.t_s``).

    The HEBI actuator stamps its readings with it and the LSL source maps the stream's
    timestamps onto it, so both land on one time axis with 0 at ``start()``.
    """

    def __init__(self) -> None:
        self._origin_s = time.monotonic()

    def start(self) -> None:
        """Set t = 0 to now."""
        self._origin_s = time.monotonic()

    @property
    def origin_monotonic_s(self) -> float:
        """``time.monotonic()`` at t = 0, s."""
        return self._origin_s

    def now(self) -> float:
        """Seconds since ``start()``, s."""
        return time.monotonic() - self._origin_s
