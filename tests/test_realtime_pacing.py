"""Absolute-deadline pacing: no drift, stall skipping, unpaced mode, OS settings report."""

import json
import subprocess
import sys
import time

from kneeaan.control.pacing import Pacer, configure_realtime


def test_deadlines_do_not_drift_with_compute_time():
    pacer = Pacer(0.002, spin_margin_s=2e-4)
    pacer.start()
    first = pacer.deadline_ns
    for _ in range(50):
        pacer.wait()
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 0.0008:  # 0.8 ms of "compute" per tick
            pass
    assert pacer.deadline_ns - first == 50 * pacer.period_ns + pacer.skipped * pacer.period_ns
    # The loop ended on the grid: now is within a period of the last deadline.
    assert time.monotonic_ns() < pacer.deadline_ns + pacer.period_ns


def test_stall_skips_missed_deadlines_instead_of_bursting():
    pacer = Pacer(0.002)
    pacer.start()
    time.sleep(0.0205)  # a 20 ms stall: ten deadlines missed
    lateness = pacer.wait()
    assert lateness >= 18_000_000
    assert pacer.skipped >= 8
    assert pacer.deadline_ns > time.monotonic_ns()
    assert pacer.wait() < 2_000_000  # the next tick is on time again


def test_work_before_the_deadline_runs_once_in_the_prepare_margin_then_the_tick_is_on_grid():
    """The next tick's preparation, given to ``wait``, runs after the sleep, never earlier
    than both margins before the deadline, and ``wait`` still returns at the deadline."""
    pacer = Pacer(0.01, spin_margin_s=1e-3, prepare_margin_s=3e-3)
    pacer.start()
    for _ in range(5):
        deadline = pacer.deadline_ns
        calls = []
        lateness = pacer.wait(lambda calls=calls: calls.append(time.monotonic_ns()))
        assert len(calls) == 1
        assert calls[0] >= deadline - 4_000_000  # the sleep never ends early
        assert time.monotonic_ns() >= deadline and lateness >= 0
    unpaced = Pacer(0.5, paced=False)
    calls = []
    assert unpaced.wait(lambda: calls.append(1)) == 0 and calls == [1]


def test_unpaced_never_waits():
    pacer = Pacer(0.5, paced=False)
    pacer.start()
    t0 = time.monotonic()
    assert all(pacer.wait() == 0 for _ in range(100))
    assert time.monotonic() - t0 < 0.5


def test_configure_realtime_reports_each_setting():
    # In a child process: the settings must not stick to the test runner.
    code = ("import json; from kneeaan.control.pacing import configure_realtime; "
            "print(json.dumps(configure_realtime(10, -1)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    notes = json.loads(out.stdout)
    assert len(notes) == 2
    assert "SCHED_FIFO" in notes[0] and ("granted" in notes[0] or "refused" in notes[0])
    assert "CPU" in notes[1]
    assert configure_realtime(0, None) == []
