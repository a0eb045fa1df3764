"""Cost of writing the HDF5 session log as the supervisor does (prints numbers).

A 60 s session at 500 Hz drained from the ring buffer in batches of 10 ticks (20 ms): time
per ``append_records`` call (most only buffer; every 0.5 s of session one writes and
flushes), the whole write, file size, and a full ``read_session_log``.

Usage: ``.venv/bin/python benchmarks/storage_log.py``
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from kneeaan.control.record import RECORD_DTYPE
from kneeaan.storage import SessionLogWriter, read_session_log

RATE_HZ = 500.0
DURATION_S = 60.0
BATCH = 10


def records(start: int, n: int) -> np.ndarray:
    tick = np.arange(start, start + n)
    rec = np.zeros(n, RECORD_DTYPE)
    rec["tick"] = tick
    rec["t"] = tick / RATE_HZ
    rec["theta"] = np.sin(rec["t"])
    rec["emg_count"] = 4 + (tick % 10 == 0)
    rec["emg_t"] = rec["t"][:, None] + np.arange(rec["emg_t"].shape[1]) / 2048.0
    rec["emg_raw"] = np.random.default_rng(start).normal(size=rec["emg_raw"].shape)
    return rec


def main() -> None:
    n_ticks = int(DURATION_S * RATE_HZ)
    batches = [records(s, BATCH) for s in range(0, n_ticks, BATCH)]
    attrs = {"subject_id": "B", "mode": "aan", "condition": "R", "backend": "sim",
             "rate_hz": RATE_HZ}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.h5"
        times = np.empty(len(batches))
        t_start = time.perf_counter()
        with SessionLogWriter(path, attrs=attrs, with_sim=True) as log:
            for i, batch in enumerate(batches):
                t0 = time.perf_counter()
                log.append_records(batch)
                times[i] = time.perf_counter() - t0
        total = time.perf_counter() - t_start
        t0 = time.perf_counter()
        read = read_session_log(path)
        read_s = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
    us = times * 1e6
    print(f"session {DURATION_S:.0f} s at {RATE_HZ:.0f} Hz, {len(batches)} batches of {BATCH}")
    print(f"append_records: median {np.median(us):.1f} us, p99 {np.percentile(us, 99):.1f} us, "
          f"max {us.max():.1f} us (the calls that write + flush 0.5 s of data)")
    print(f"write total {total * 1e3:.0f} ms = {100 * total / DURATION_S:.2f} % of session time")
    print(f"file {size_mb:.1f} MB, read_session_log {read_s * 1e3:.0f} ms, "
          f"{read.n_ticks} ticks, {len(read.emg_t)} EMG samples")


if __name__ == "__main__":
    main()
