"""Publish the simulator's EMG as a real LSL stream (``kneeaan emg-stream``).

The virtual subject is run on the simulated exoskeleton under a PD controller with gravity
compensation tracking the paper's sinusoid, behaving per its condition; its raw EMG goes
out in chunks of ``chunk_samples`` at wall-clock pace, with the channel metadata
(labels, unit mV) an amplifier's writer would declare. The LSL path of a session can then
be rehearsed without an amplifier.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import numpy as np

from kneeaan.errors import ConfigError, DeviceNotFoundError
from kneeaan.hardware.lsl._sdk import import_pylsl
from kneeaan.trajectory import SinusoidReference

#: Channel labels, in kneeaan's order: extensor then flexor.
CHANNEL_LABELS = ("vastus_medialis", "biceps_femoris")

#: How long the outlet stays open, silent, after the last chunk, s.
_LINGER_S = 0.25

_PD_GAIN_NM_PER_RAD = 60.0
_PD_DAMPING_NM_S_PER_RAD = 4.0


def simulated_emg_chunks(
    subject,
    condition: str,
    *,
    seed: int = 0,
    chunk_samples: int = 32,
    settings=None,
    reference: SinusoidReference | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield the simulator's raw EMG in chunks of exactly ``chunk_samples``.

    Parameters
    ----------
    subject : VirtualSubject
        The simulated person.
    condition : str
        ``R``, ``EA``, ``ER``, ``FA`` or ``FR``.
    seed : int
        Simulator seed (the same seed gives the same samples).
    chunk_samples : int
        Samples per chunk.
    settings : SimulatorSettings, optional
        Simulator settings.
    reference : SinusoidReference, optional
        The tracked reference (default: the paper's).

    Yields
    ------
    t_s : ndarray, shape (chunk_samples,)
        Sample times on the simulator clock, s.
    samples_mv : ndarray, shape (chunk_samples, 2)
        Raw EMG, mV.
    """
    from kneeaan.hardware.sim import SimBackend, SimulatorSettings

    settings = settings or SimulatorSettings()
    reference = reference or SinusoidReference()
    backend = SimBackend(settings, subject, condition=condition, seed=seed)
    backend.open()
    gravity = backend.plant_params.gravity_torque
    dt = settings.dt_s
    t_buf: list[np.ndarray] = []
    x_buf: list[np.ndarray] = []
    buffered = 0
    tick = 0
    while True:
        feedback = backend.actuator.read()
        t = tick * dt
        theta_ref, theta_dot_ref = reference.theta(t), reference.theta_dot(t)
        backend.show_reference(theta_ref, theta_dot_ref)
        tau = (gravity * math.sin(feedback.theta)
               + _PD_GAIN_NM_PER_RAD * (theta_ref - feedback.theta)
               + _PD_DAMPING_NM_S_PER_RAD * (theta_dot_ref - feedback.theta_dot))
        backend.actuator.command_torque(tau)
        backend.advance(dt)
        tick += 1
        chunk = backend.emg.read()
        if len(chunk.t_s):
            t_buf.append(chunk.t_s)
            x_buf.append(chunk.samples_mv)
            buffered += len(chunk.t_s)
        while buffered >= chunk_samples:
            t_all, x_all = np.concatenate(t_buf), np.concatenate(x_buf)
            yield t_all[:chunk_samples], x_all[:chunk_samples]
            t_buf, x_buf = [t_all[chunk_samples:]], [x_all[chunk_samples:]]
            buffered -= chunk_samples


def make_stream_info(name: str, rate_hz: float, source_id: str, extra: dict[str, str]):
    """``pylsl.StreamInfo`` of a 2-channel EMG stream in mV with kneeaan's channel labels."""
    pylsl = import_pylsl()
    info = pylsl.StreamInfo(name, "EMG", 2, rate_hz, pylsl.cf_float32, source_id)
    channels = info.desc().append_child("channels")
    for label in CHANNEL_LABELS:
        channel = channels.append_child("channel")
        channel.append_child_value("label", label)
        channel.append_child_value("unit", "mV")
        channel.append_child_value("type", "EMG")
    info.desc().append_child_value("manufacturer", "kneeaan simulator")
    meta = info.desc().append_child("kneeaan")
    for key, value in extra.items():
        meta.append_child_value(key, value)
    return info


def publish_simulated_emg(
    subject,
    condition: str,
    *,
    name: str = "kneeaan-emg",
    duration_s: float | None = None,
    seed: int = 0,
    chunk_samples: int = 32,
    settings=None,
    on_chunk: Callable[[int, float], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    wait_for_consumer_s: float | None = None,
) -> int:
    """Publish the virtual subject's EMG on LSL in real time.

    Parameters
    ----------
    subject : VirtualSubject
        The simulated person.
    condition : str
        Its involvement condition.
    name : str
        LSL stream name (type ``EMG``, source id ``kneeaan-sim-<subject>-<seed>``).
    duration_s : float, optional
        Stop after this much stream time, s; None = until ``should_stop`` or Ctrl-C. The
        outlet then stays open, silent, for 0.25 s so that the last chunks reach the
        consumers (they see the stream stop at the last sample).
    seed : int
        Simulator seed.
    chunk_samples : int
        Samples per pushed chunk (32 at 2048 Hz = 15.6 ms, like a USB amplifier's block).
    settings : SimulatorSettings, optional
    on_chunk : callable, optional
        ``on_chunk(samples_sent, stream_time_s)`` after each chunk.
    should_stop : callable, optional
        Polled after each chunk; True ends the stream.
    wait_for_consumer_s : float, optional
        Publish nothing until an inlet has connected (waiting at most this long, s), so
        that the consumer receives the stream from its first sample; None: start at once.

    Returns
    -------
    int
        Samples published.
    """
    from kneeaan.hardware.sim import SimulatorSettings

    if not 1 <= chunk_samples <= 4096:
        raise ConfigError(f"chunk_samples must be in [1, 4096], got {chunk_samples}")
    if duration_s is not None and not duration_s > 0:
        raise ConfigError(f"--duration must be > 0 s, got {duration_s:g}")
    pylsl = import_pylsl()
    settings = settings or SimulatorSettings()
    rate = settings.timing.emg_rate_hz
    info = make_stream_info(
        name, rate, f"kneeaan-sim-{subject.name}-{seed}",
        {"virtual_subject": subject.name, "condition": condition, "seed": str(seed)},
    )
    outlet = pylsl.StreamOutlet(info, chunk_size=chunk_samples)
    if wait_for_consumer_s is not None and not outlet.wait_for_consumers(wait_for_consumer_s):
        raise DeviceNotFoundError(f"LSL stream {name!r}: no consumer connected within "
                                  f"{wait_for_consumer_s:g} s")
    chunks = simulated_emg_chunks(subject, condition, seed=seed, chunk_samples=chunk_samples,
                                  settings=settings)
    start_lsl = pylsl.local_clock()
    start_mono = time.monotonic()
    sent = 0
    for t_s, samples in chunks:
        t_last = float(t_s[-1])
        if duration_s is not None and t_last >= duration_s:
            break
        wait = start_mono + t_last - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        outlet.push_chunk(np.ascontiguousarray(samples, dtype=np.float32), start_lsl + t_last)
        sent += len(t_s)
        if on_chunk is not None:
            on_chunk(sent, t_last)
        if should_stop is not None and should_stop():
            break
    # The stream has stopped; keep the outlet open a moment so that the last chunks still
    # in liblsl's send buffers reach the consumers (destroying it drops them).
    time.sleep(_LINGER_S)
    return sent
