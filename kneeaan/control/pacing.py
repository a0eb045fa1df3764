"""Absolute-deadline pacing of the control loop and the OS real-time settings (DESIGN §4).

The loop's k-th tick is due at ``t0 + k·period`` on ``time.monotonic_ns``; the pacer sleeps
until ``spin_margin`` before the deadline, then spins, so the sleep's wake-up jitter does not
reach the tick. Work given to ``wait`` (the next tick's preparation) runs ``prepare_margin``
before that, after the sleep: close enough to the tick that its data is still in the
caches when the tick starts. Deadlines never drift with compute time. When the loop has
fallen more than one period behind (a stall), the missed deadlines are skipped rather than
run back to back.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable


class Pacer:
    """Wait for the next absolute deadline.

    Parameters
    ----------
    period_s : float
        Tick period, s.
    paced : bool
        False: never wait (unpaced ``--fast`` mode); lateness is then 0.
    spin_margin_s : float
        Busy-wait this long before each deadline instead of sleeping, s.
    prepare_margin_s : float
        Wake this long before the spin when ``wait`` is given work to run first, s.
    """

    def __init__(self, period_s: float, *, paced: bool = True, spin_margin_s: float = 2e-4,
                 prepare_margin_s: float = 0.0):
        self.period_ns = round(period_s * 1e9)
        self.paced = paced
        self.spin_margin_ns = round(spin_margin_s * 1e9)
        self.prepare_margin_ns = round(prepare_margin_s * 1e9)
        self.deadline_ns = 0
        self.skipped = 0  # deadlines skipped after stalls

    def start(self) -> None:
        """Anchor the deadline grid: the first tick is due one period from now."""
        self.deadline_ns = time.monotonic_ns() + self.period_ns
        self.skipped = 0

    def wait(self, before: Callable[[], object] | None = None) -> int:
        """Wait for the current deadline and return the lateness of this tick, ns (≥ 0).

        ``before``, if given, runs once first: after sleeping until ``prepare_margin +
        spin_margin`` before the deadline (at once when unpaced), and the pacer spins
        from its end to the deadline. The deadline then advances by one period (skipping
        any already missed by more than a period).
        """
        deadline = self.deadline_ns
        if not self.paced:
            if before is not None:
                before()
            return 0
        margin = self.spin_margin_ns
        if before is not None:
            margin += self.prepare_margin_ns
        remaining = deadline - time.monotonic_ns() - margin
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        if before is not None:
            before()
        now = time.monotonic_ns()
        while now < deadline:
            now = time.monotonic_ns()
        lateness = now - deadline
        next_deadline = deadline + self.period_ns
        if now > next_deadline:
            missed = (now - deadline) // self.period_ns
            self.skipped += missed
            next_deadline += missed * self.period_ns
        self.deadline_ns = next_deadline
        return lateness


def configure_realtime(priority: int, cpu: int | None) -> list[str]:
    """Ask the OS for SCHED_FIFO and pin to a CPU where allowed; say what happened.

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority (1–99); 0 skips the request.
    cpu : int or None
        CPU to pin the process to; -1 = the last allowed CPU; None skips pinning.

    Returns
    -------
    list of str
        One line per setting: granted, or refused with the reason (logged as events).
    """
    notes: list[str] = []
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            notes.append(f"SCHED_FIFO priority {priority} granted")
        except (PermissionError, OSError, AttributeError) as exc:
            notes.append(f"SCHED_FIFO priority {priority} refused ({exc}); "
                         "running under the default scheduler")
    if cpu is not None:
        try:
            allowed = sorted(os.sched_getaffinity(0))
            chosen = allowed[-1] if cpu < 0 else cpu
            os.sched_setaffinity(0, {chosen})
            notes.append(f"pinned to CPU {chosen} (of {allowed})")
        except (PermissionError, OSError, AttributeError, IndexError) as exc:
            notes.append(f"CPU affinity {cpu} refused ({exc})")
    return notes
