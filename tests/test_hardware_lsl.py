"""LSL EMG source against a real LSL outlet in a child process on this host (loopback)."""

import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid

import numpy as np
import pytest

from kneeaan.errors import ConfigError
from kneeaan.hardware.base import EmgSource
from kneeaan.hardware.common import DeviceNotFoundError, SessionClock
from kneeaan.hardware.lsl import LslEmgSource, LslSettings, scale_to_mv

pylsl = pytest.importorskip("pylsl")

FS_HZ = 2048.0
CHUNK = 32

#: The child publishes 4 channels in µV: sample n of channel c is (n mod 1000) + 1000·c.
PUBLISHER = textwrap.dedent("""
    import sys, time
    import numpy as np
    import pylsl
    name, seconds, linger = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    fs, chunk = 2048.0, 32
    info = pylsl.StreamInfo(name, "EMG", 4, fs, pylsl.cf_float32, name + "-src")
    info.set_channel_labels(["ch0", "ch1", "ch2", "ch3"])
    info.set_channel_units(["microvolts"] * 4)
    outlet = pylsl.StreamOutlet(info, chunk_size=chunk)
    if not outlet.wait_for_consumers(20.0):
        sys.exit(3)
    t0 = pylsl.local_clock()
    start = time.monotonic()
    print("T0", repr(t0), flush=True)
    n = 0
    while n / fs < seconds:
        idx = np.arange(n, n + chunk)
        block = (idx % 1000)[:, None] + 1000.0 * np.arange(4)[None, :]
        due = start + (n + chunk - 1) / fs
        time.sleep(max(0.0, due - time.monotonic()))
        outlet.push_chunk(block.astype(np.float32), t0 + (n + chunk - 1) / fs)
        n += chunk
    print("STOP", repr(pylsl.local_clock()), n, flush=True)
    time.sleep(linger)
""")


def _start_publisher(seconds: float, linger: float):
    name = f"kneeaan-test-{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen(
        [sys.executable, "-c", PUBLISHER, name, str(seconds), str(linger)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    return name, proc


def _settings(name: str, **extra) -> LslSettings:
    return LslSettings(name=name, type=None, resolve_timeout_s=15.0, **extra)


def _read_until(source: LslEmgSource, proc, deadline_s: float):
    """Poll like the 500 Hz loop; return chunks and the local-clock time of the first
    stale read after the publisher reported STOP."""
    ts, xs = [], []
    stop_clock = None
    stale_clock = None
    os.set_blocking(proc.stdout.fileno(), False)
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        chunk = source.read()
        if len(chunk.t_s):
            ts.append(chunk.t_s)
            xs.append(chunk.samples_mv)
        if stop_clock is None:
            line = proc.stdout.readline()
            if line.startswith("STOP"):
                stop_clock = float(line.split()[1])
            elif line and not line.startswith("T0"):
                raise AssertionError(line)
            assert not chunk.stale or not ts, "stale while the stream was flowing"
        elif chunk.stale:
            stale_clock = pylsl.local_clock()
            break
        time.sleep(0.002)
    return np.concatenate(ts), np.concatenate(xs), stop_clock, stale_clock


def test_samples_timestamps_scaling_and_stale_stop():
    name, proc = _start_publisher(seconds=1.5, linger=1.0)
    try:
        clock = SessionClock()
        source = LslEmgSource(_settings(name, channels=("ch2", 0)), clock=clock)
        assert isinstance(source, EmgSource)
        source.open()
        t0 = float(proc.stdout.readline().split()[1])
        assert source.rate_hz == FS_HZ and source.channel_labels == ("ch2", "ch0")
        np.testing.assert_array_equal(source.scale_mv, [1e-3, 1e-3])
        t, x, stop_clock, stale_clock = _read_until(source, proc, deadline_s=20.0)
        source.close()
    finally:
        proc.kill()
        proc.wait()
    # every sample, in order, none lost (the publisher waits for this inlet before it starts)
    n = np.arange(3072)
    assert len(t) == len(n)
    # scaling: µV to mV, and the channel picked by label
    np.testing.assert_allclose(x[:, 0], (n % 1000 + 2000) * 1e-3, rtol=1e-12)
    np.testing.assert_allclose(x[:, 1], (n % 1000) * 1e-3, rtol=1e-12)
    # timestamps on the session clock: 1/fs apart and where the publisher stamped them
    assert np.allclose(np.diff(t), 1.0 / FS_HZ, atol=2e-4)
    expected_t = t0 + n / FS_HZ + source.lsl_to_session_s
    assert np.max(np.abs(t - expected_t)) < 0.02
    # the stream stopped: flagged stale within 100 ms of its last sample
    assert stop_clock is not None and stale_clock is not None
    assert stale_clock - stop_clock < 0.1


def test_killed_publisher_is_flagged_stale_within_100_ms():
    name, proc = _start_publisher(seconds=30.0, linger=0.0)
    try:
        source = LslEmgSource(_settings(name, unit="uV", stale_timeout_s=0.05))
        source.open()
        proc.stdout.readline()
        end = time.monotonic() + 10.0
        received = 0
        while received < 1000 and time.monotonic() < end:
            received += len(source.read().t_s)
            time.sleep(0.002)
        assert received >= 1000
        os.kill(proc.pid, signal.SIGKILL)
        killed = time.monotonic()
        stale_after = None
        while time.monotonic() - killed < 1.0:
            if source.read().stale:
                stale_after = time.monotonic() - killed
                break
            time.sleep(0.002)
        source.close()
    finally:
        proc.kill()
        proc.wait()
    assert stale_after is not None and stale_after < 0.1


def test_absent_stream_is_a_clear_exit_2_error():
    source = LslEmgSource(LslSettings(name=f"absent-{uuid.uuid4().hex[:6]}",
                                      resolve_timeout_s=0.3))
    t0 = time.monotonic()
    with pytest.raises(DeviceNotFoundError, match="no LSL stream with name='absent-") as err:
        source.open()
    assert err.value.exit_code == 2
    assert time.monotonic() - t0 < 3.0


@pytest.mark.parametrize(
    ("unit", "factor"),
    [("mV", 1.0), ("millivolts", 1.0), ("uV", 1e-3), ("µV", 1e-3), ("microvolts", 1e-3),
     ("µVolt", 1e-3), ("V", 1e3), ("Volt", 1e3), ("nV", 1e-6), ("-6", 1e-3), ("-3", 1.0),
     ("0", 1e3)],
)
def test_units_scale_to_mv(unit, factor):
    assert scale_to_mv(unit, "test") == pytest.approx(factor, rel=1e-15)


def test_unknown_unit_names_the_allowed_ones():
    with pytest.raises(ConfigError, match="unknown EMG unit 'furlong'.*allowed: V, mV, uV"):
        scale_to_mv("furlong", "stream x channel 0")


def test_settings_need_a_selector_and_build_the_predicate():
    with pytest.raises(ValueError, match="at least one of name, type and source_id"):
        LslSettings(type=None)
    settings = LslSettings(name="tmsi", type="EEG", source_id="tmsi-123")
    assert settings.predicate() == "name='tmsi' and type='EEG' and source_id='tmsi-123'"


def test_emg_stream_cli_publishes_the_simulators_emg():
    """``kneeaan emg-stream`` sends exactly the samples the simulator path produces."""
    from kneeaan.hardware.lsl.outlet import simulated_emg_chunks
    from kneeaan.hardware.sim import load_virtual_subject

    name = f"kneeaan-emg-{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "kneeaan", "emg-stream", "--virtual-subject", "paper-S1",
         "--condition", "EA", "--duration", "4", "--name", name, "--seed", "3", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    try:
        source = LslEmgSource(LslSettings(name=name, resolve_timeout_s=40.0))
        source.open()
        assert source.channel_labels == ("vastus_medialis", "biceps_femoris")
        assert source.rate_hz == FS_HZ and np.all(source.scale_mv == 1.0)
        xs = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            chunk = source.read()
            if len(chunk.t_s):
                xs.append(chunk.samples_mv)
            time.sleep(0.002)
        source.close()
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    received = np.concatenate(xs)
    assert len(received) > 1000
    chunks = simulated_emg_chunks(load_virtual_subject("paper-S1"), "EA", seed=3)
    reference = np.concatenate([next(chunks)[1] for _ in range(4 * 2048 // CHUNK)])
    reference = reference.astype(np.float32).astype(np.float64)
    start = int(np.flatnonzero(np.all(reference == received[0], axis=1))[0])
    np.testing.assert_array_equal(received, reference[start:start + len(received)])
    assert '"samples_sent": 8192' in out  # 256 chunks of 32 in 4 s
