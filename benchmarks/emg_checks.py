"""Cost of one :meth:`SignalMonitor.update` per control tick, in µs.

Feeds ``--calls`` realistic chunks (4–5 samples of 2-channel raw EMG at 2048 Hz per
500 Hz tick, from the simulator's :class:`EmgSynthesizer`: a 0.05 mV rest envelope with
0.4 mV contraction bursts) to a monitor and prints p50 / p99 / p99.9 / max of the
per-call time, for all calls and for the calls that ran the window pass (every
``check_interval_s``), in two regimes:

- ``back-to-back``: calls follow each other (warm caches, the best case);
- ``sleep 1.5 ms``: a ``time.sleep(1.5 ms)`` before each call, like the real-time loop's
  wait for its next deadline, which leaves caches and branch predictors cold;
- ``sleep + envelope``: the same, then (untimed) the tick's envelope filter update on the
  chunk, as in the loop, so numpy's dispatch code is no longer cold when the monitor runs.

Each regime runs with the default settings (unknown amplifier range: crest-factor rule)
and with a known range (``saturation_mv = 5``). ``--module PATH`` times another copy of
``kneeaan/emg/checks.py`` (e.g. the previous version) imported by path, for before/after.

    .venv/bin/python benchmarks/emg_checks.py [--calls 5000] [--module /tmp/checks_old.py]
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # like the controller process; before numpy

import numpy as np  # noqa: E402

from kneeaan.emg import EnvelopeFilter  # noqa: E402
from kneeaan.hardware.sim.emg_synth import EmgSynthesizer  # noqa: E402
from kneeaan.hardware.sim.settings import EmgSettings  # noqa: E402

EMG_HZ, RATE_HZ, N_CH = 2048.0, 500.0, 2


def _load_checks(path: str | None):
    """The checks module: the installed one, or a copy imported from ``path``."""
    if path is None:
        from kneeaan.emg import checks
        return checks
    spec = importlib.util.spec_from_file_location("_checks_under_test", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while decorating
    spec.loader.exec_module(module)
    return module


def _chunks(calls: int) -> list[np.ndarray]:
    """Per-tick raw EMG chunks (4 or 5 samples, mV) with contraction bursts."""
    n = int(calls / RATE_HZ * EMG_HZ) + 8
    t = np.arange(n) / EMG_HZ
    burst = (t % 2.0) < 0.3  # 0.3 s contractions every 2 s
    envelope = np.where(burst, 0.4, 0.05)[:, None] * np.array([1.0, 0.6])
    raw = EmgSynthesizer(EMG_HZ, N_CH, EmgSettings(), seed=3).synthesize(envelope)
    bounds = np.floor(np.arange(calls + 1) / RATE_HZ * EMG_HZ).astype(int)
    return [np.ascontiguousarray(raw[bounds[i]:bounds[i + 1]]) for i in range(calls)]


def _measure(checks, settings, chunks, sleep_s: float, envelope: bool
             ) -> tuple[np.ndarray, np.ndarray]:
    """Per-call time (ns) and whether the call ran the window pass."""
    monitor = checks.SignalMonitor(EMG_HZ, N_CH, settings)
    filt = EnvelopeFilter(EMG_HZ, N_CH)
    dt = 1.0 / RATE_HZ
    warm = int(0.5 * RATE_HZ)  # fill the window before timing
    for i in range(warm):
        monitor.update(chunks[i], i * dt)
    times = np.empty(len(chunks) - warm, dtype=np.int64)
    passed = np.zeros(len(chunks) - warm, dtype=bool)
    clock, sleep, update = time.perf_counter_ns, time.sleep, monitor.update
    gc.collect()
    gc.disable()  # the controller runs with gc off in steady state
    try:
        for j, i in enumerate(range(warm, len(chunks))):
            if sleep_s:
                sleep(sleep_s)
            if envelope:
                filt.update(chunks[i])
            t0 = clock()
            update(chunks[i], i * dt)
            times[j] = clock() - t0
            passed[j] = monitor._since_check == 0  # the window pass ran on this call
    finally:
        gc.enable()
    return times, passed


def _row(label: str, ns: np.ndarray) -> str:
    us = ns / 1e3
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    return (f"  {label:<22} n={us.size:5d}  p50 {p50:6.1f}  p99 {p99:6.1f}  "
            f"p99.9 {p999:6.1f}  max {us.max():7.1f} µs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=5000, help="timed update calls")
    parser.add_argument("--module", default=None, help="path of another checks.py to time")
    args = parser.parse_args()
    checks = _load_checks(args.module)
    chunks = _chunks(args.calls + int(0.5 * RATE_HZ))
    print(f"SignalMonitor.update from {checks.__file__}")
    for name, settings in (("unknown range", checks.SignalCheckSettings()),
                           ("known range 5 mV", checks.SignalCheckSettings(saturation_mv=5.0))):
        for regime, sleep_s, envelope in (("back-to-back", 0.0, False),
                                          ("sleep 1.5 ms", 1.5e-3, False),
                                          ("sleep + envelope", 1.5e-3, True)):
            times, passed = _measure(checks, settings, chunks, sleep_s, envelope)
            print(f"{name}, {regime}:")
            print(_row("all calls", times))
            print(_row("window-pass calls", times[passed]))
            print(_row("other calls", times[~passed]))


if __name__ == "__main__":
    main()
