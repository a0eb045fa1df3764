"""Faults the simulator can inject (DESIGN §6), scheduled on the backend's clock.

- ``emg-dropout``: the EMG stream stops delivering; after the stale timeout ``emg.read()``
  reports ``stale=True``.
- ``emg-saturation``: an electrode overload drives every sample to the amplifier's range.
- ``encoder-nan``: the joint angle (and the velocity derived from it) reads NaN.
- ``joint-limit``: an external push toward extension drives the leg past the joint limit.

``solver-failure`` and ``overrun`` are controller faults, injected by the control loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from kneeaan.errors import ConfigError, check_option

#: Fault kinds the simulator injects itself.
SIM_FAULT_KINDS: tuple[str, ...] = ("emg-dropout", "emg-saturation", "encoder-nan", "joint-limit")


@dataclass(frozen=True)
class ScheduledFault:
    """One fault: what, from when, for how long.

    Attributes
    ----------
    kind : str
        One of ``SIM_FAULT_KINDS``.
    at_s : float
        Backend time at which the fault starts, s.
    duration_s : float
        How long it lasts, s (``inf`` = until the end).
    """

    kind: str
    at_s: float
    duration_s: float = math.inf

    def active(self, t_s: float) -> bool:
        """Whether the fault is in effect at time ``t_s`` (s)."""
        return self.at_s <= t_s < self.at_s + self.duration_s


def make_fault(kind: str, at_s: float, duration_s: float | None = None) -> ScheduledFault:
    """Validate and build a ``ScheduledFault`` (``duration_s`` None = until the end)."""
    check_option("fault kind", kind, SIM_FAULT_KINDS)
    if not math.isfinite(at_s) or at_s < 0:
        raise ConfigError(f"fault {kind!r}: start time must be a finite number >= 0 s, "
                          f"got {at_s!r}")
    if duration_s is None:
        duration_s = math.inf
    if not duration_s > 0:
        raise ConfigError(f"fault {kind!r}: duration must be > 0 s, got {duration_s!r}")
    return ScheduledFault(kind, float(at_s), float(duration_s))


def parse_fault_spec(spec: str, allowed: tuple[str, ...] = SIM_FAULT_KINDS) -> tuple[str, float]:
    """Parse ``KIND@SECONDS`` (the CLI's ``--sim-fault``) into ``(kind, at_s)``.

    The one parser of ``--sim-fault`` (``kneeaan simulate`` and, through
    ``kneeaan.control.realtime.parse_sim_fault``, ``kneeaan session``).

    Parameters
    ----------
    spec : str
        E.g. ``"emg-dropout@3.5"``.
    allowed : tuple of str
        Kinds accepted (the session adds the controller's ``solver-failure`` and
        ``overrun``).

    Raises
    ------
    ConfigError
        No ``@``, an unknown kind, or a time that is not a finite number >= 0 s.
    """
    kind, sep, when = spec.partition("@")
    if not sep:
        raise ConfigError(f"--sim-fault {spec!r}: expected KIND@SECONDS, e.g. emg-dropout@3.5")
    kind = kind.strip()
    try:
        check_option("--sim-fault kind", kind, allowed)
    except ConfigError as exc:
        raise ConfigError(f"--sim-fault {spec!r}: {exc}") from None
    try:
        at_s = float(when)
    except ValueError:
        raise ConfigError(f"--sim-fault {spec!r}: time {when!r} is not a number of seconds") \
            from None
    if not math.isfinite(at_s) or at_s < 0:
        raise ConfigError(f"--sim-fault {spec!r}: time must be finite and >= 0 s")
    return kind, at_s
