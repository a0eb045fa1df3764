"""Backends assembled from an actuator and an EMG source of different origins.

``HardwareBackend`` drives a real actuator (time passes by itself); ``RehearsalBackend``
keeps the simulator's plant and virtual person but takes its EMG from elsewhere (an LSL
stream), so the LSL path can be rehearsed without an exoskeleton. ``PacedSyntheticEmg`` is
simulated EMG produced at wall-clock pace, for a real actuator without an amplifier.
"""

from __future__ import annotations

import time

import numpy as np

from kneeaan.hardware.base import Actuator, Backend, EmgChunk, EmgSource
from kneeaan.hardware.common import SessionClock


def _open(part) -> None:
    if hasattr(part, "open"):
        part.open()


def _close(part) -> None:
    if hasattr(part, "close"):
        part.close()


class HardwareBackend:
    """``Backend`` on a real actuator: ``advance`` is a no-op, the clock is the wall clock.

    Parameters
    ----------
    name : str
        Backend name written to the log (``"hebi"``).
    actuator : Actuator
        Opened on ``open()`` if it has an ``open`` method.
    emg : EmgSource
        Opened on ``open()`` if it has an ``open`` method.
    clock : SessionClock
        Shared by actuator and EMG source; started on ``open()``.
    """

    def __init__(self, name: str, actuator: Actuator, emg: EmgSource,
                 clock: SessionClock) -> None:
        self.name = name
        self.actuator = actuator
        self.emg = emg
        self.clock = clock
        self.theta_ref = float("nan")
        self.theta_dot_ref = float("nan")

    def open(self) -> None:
        """Start the clock, then open the actuator and the EMG source."""
        self.clock.start()
        _open(self.actuator)
        try:
            _open(self.emg)
        except BaseException:
            self.close()
            raise

    def advance(self, dt_s: float) -> None:
        """Nothing: on hardware time passes by itself."""

    def show_reference(self, theta_ref: float, theta_dot_ref: float) -> None:
        """Keep the reference (and put it into HEBI's own log when that is running)."""
        self.theta_ref, self.theta_dot_ref = theta_ref, theta_dot_ref
        log = getattr(self.actuator, "log_reference", None)
        if log is not None:
            log(theta_ref, theta_dot_ref)

    def ground_truth(self) -> None:
        """No ground truth on hardware."""
        return None

    def close(self) -> None:
        """Relax the actuator and release both devices."""
        try:
            self.actuator.relax()
        finally:
            _close(self.actuator)
            _close(self.emg)


class _StartClockOnFirstRead:
    """An ``EmgSource`` whose session clock is (re)started at its first ``read``.

    The simulator's time is 0 at the first tick, while the EMG source was opened (and its
    stream may have been flowing) a while before: restarting the clock then puts the EMG
    timestamps on the plant's time axis (samples from before the first tick get negative
    times).
    """

    def __init__(self, source: EmgSource, clock: SessionClock) -> None:
        self.source = source
        self.clock = clock
        self.n_channels = source.n_channels
        self._started = False

    @property
    def rate_hz(self) -> float:
        return self.source.rate_hz

    def open(self) -> None:
        _open(self.source)
        self._started = False

    def read(self) -> EmgChunk:
        if not self._started:
            self.clock.start()
            self._started = True
        return self.source.read()

    def close(self) -> None:
        _close(self.source)


class RehearsalBackend:
    """The simulator's plant and person with EMG from another source.

    The plant integrates in simulated time; the EMG source is real time, so run it paced.
    The session clock the EMG is stamped on restarts at the first EMG read (the first
    tick), where the plant's time is 0. ``ground_truth()`` is the simulator's person, whose
    torque does not come from the external EMG.

    Parameters
    ----------
    plant : Backend
        A simulator backend (``SimBackend``).
    emg : EmgSource
        The EMG source that replaces the simulator's.
    clock : SessionClock, optional
        The clock the EMG source stamps on; started on ``open()``.
    """

    def __init__(self, plant: Backend, emg: EmgSource,
                 clock: SessionClock | None = None) -> None:
        self.plant = plant
        self.clock = clock
        self.name = f"{plant.name}+external-emg"
        self.actuator = plant.actuator
        self.emg = emg if clock is None else _StartClockOnFirstRead(emg, clock)

    def open(self) -> None:
        """Open the plant, start the clock, then open the EMG source."""
        self.plant.open()
        if self.clock is not None:
            self.clock.start()
        try:
            _open(self.emg)
        except BaseException:
            self.plant.close()
            raise

    def advance(self, dt_s: float) -> None:
        """Integrate the plant over one period."""
        self.plant.advance(dt_s)

    def show_reference(self, theta_ref: float, theta_dot_ref: float) -> None:
        """Show the reference to the virtual person."""
        self.plant.show_reference(theta_ref, theta_dot_ref)

    def ground_truth(self):
        """The virtual person's truth (its own torque, not the external EMG's)."""
        return self.plant.ground_truth()

    def close(self) -> None:
        """Close the EMG source and the plant."""
        try:
            _close(self.emg)
        finally:
            self.plant.close()


class PacedSyntheticEmg:
    """Simulated EMG delivered at wall-clock pace: every ``read`` returns the samples due.

    Parameters
    ----------
    synthesizer : kneeaan.hardware.sim.EmgSynthesizer
        Produces the raw EMG.
    envelope_mv : array_like, shape (2,)
        Constant muscle envelope, mV (0 = a relaxed person: noise, hum and wander only).
    clock : SessionClock
        The session clock the samples are stamped on.
    """

    def __init__(self, synthesizer, envelope_mv, clock: SessionClock) -> None:
        self.synthesizer = synthesizer
        self.rate_hz = synthesizer.fs_hz
        self.n_channels = synthesizer.n_channels
        self.envelope_mv = np.broadcast_to(
            np.asarray(envelope_mv, dtype=float), (self.n_channels,)
        ).copy()
        self.clock = clock
        self._start_monotonic = time.monotonic()
        self._t0_session = 0.0

    def open(self) -> None:
        """Start producing samples from now."""
        self._start_monotonic = time.monotonic()
        self._t0_session = self.clock.now()

    def read(self) -> EmgChunk:
        """The samples due since the last call."""
        due = int((time.monotonic() - self._start_monotonic) * self.rate_hz)
        k = max(0, due - self.synthesizer.next_index)
        t_s = self._t0_session + self.synthesizer.sample_times(k)
        samples = self.synthesizer.synthesize(np.tile(self.envelope_mv, (k, 1)))
        return EmgChunk(t_s, samples, False)
