"""Pieces shared by the hardware backends: the session clock and the device-absent error."""

from __future__ import annotations

import time

from kneeaan.errors import HardwareError


class DeviceNotFoundError(HardwareError):
    """An actuator or EMG stream named in the configuration is not on the network.

    It is answered like bad input (exit code 2, one line): the person has to fix a cable, a
    power switch or a name in the device profile, and nothing has run yet.
    """

    exit_code = 2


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
