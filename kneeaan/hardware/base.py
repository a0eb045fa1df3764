"""Protocols every backend implements (simulator, HEBI, LSL).

Nothing above ``kneeaan.hardware`` knows which backend it drives: the control loop only
sees ``Backend``, ``Actuator`` and ``EmgSource``.

The tick contract (DESIGN §3): each control period the loop calls ``actuator.read()``,
``emg.read()``, computes, ``actuator.command_torque(tau_e)``, then ``backend.advance(dt_s)``.
On the simulator ``advance`` integrates the plant over one period; on real hardware time
passes by itself and ``advance`` does nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, slots=True)
class JointFeedback:
    """One actuator reading.

    Attributes
    ----------
    t_s : float
        Backend clock at the reading, s.
    theta : float
        Joint angle, rad (0 = shank hanging, positive = extension); NaN if the encoder failed.
    theta_dot : float
        Filtered joint velocity estimate, rad/s.
    tau_e_measured : float
        Measured exoskeleton torque, N·m.
    device_fault : str or None
        A fault the device itself reports (``"m-stop"``, ``"temperature"``,
        ``"position-limit"``, ``"effort-limit"``, ``"stale"``), or None.
    """

    t_s: float
    theta: float
    theta_dot: float
    tau_e_measured: float
    device_fault: str | None = None


@dataclass(frozen=True, slots=True)
class EmgChunk:
    """EMG samples that arrived since the previous read.

    Attributes
    ----------
    t_s : ndarray, shape (k,)
        Sample times on the session clock, s.
    samples_mv : ndarray, shape (k, n_channels)
        Raw EMG, mV; channel 0 extensor (vastus medialis), channel 1 flexor (biceps femoris).
    stale : bool
        True if the source has delivered nothing for longer than its stale timeout.
    """

    t_s: np.ndarray
    samples_mv: np.ndarray
    stale: bool = False


@runtime_checkable
class Actuator(Protocol):
    """A torque-controlled knee actuator."""

    torque_limit_nm: float

    def read(self) -> JointFeedback:
        """Return the newest feedback."""
        ...

    def command_torque(self, tau_e_nm: float) -> None:
        """Command an exoskeleton torque, N·m (the device clamps to its own hard limit)."""
        ...

    def relax(self) -> None:
        """Command zero torque (the device's safe state)."""
        ...


@runtime_checkable
class EmgSource(Protocol):
    """A multi-channel surface EMG stream."""

    rate_hz: float
    n_channels: int

    def read(self) -> EmgChunk:
        """Return every sample since the previous call (possibly none); never blocks."""
        ...


@runtime_checkable
class Backend(Protocol):
    """An actuator, an EMG source and the clock that binds them."""

    name: str
    actuator: Actuator
    emg: EmgSource

    def open(self) -> None:
        """Connect, configure limits and start streaming."""
        ...

    def advance(self, dt_s: float) -> None:
        """Let one control period pass (simulator: integrate; hardware: no-op)."""
        ...

    def show_reference(self, theta_ref: float, theta_dot_ref: float) -> None:
        """Show the current reference to the person (the paper's monitor)."""
        ...

    def ground_truth(self) -> dict[str, np.ndarray | float] | None:
        """Simulator only: true values of this tick (``tau_h``, ``activation``...); else None."""
        ...

    def close(self) -> None:
        """Leave the device in its safe state and release it."""
        ...
