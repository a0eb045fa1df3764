"""Float helpers for the simulator's per-tick code: clamps and a delay line of pairs.

The builtins ``min`` and ``max`` cost several times the comparison they make; the per-tick
code clamps a few dozen floats a tick, so it uses these instead. Each gives exactly the
builtin expression it names, for every float (NaN and signed zeros included).
"""

from __future__ import annotations

from collections import deque


def clamp(x: float, low: float, high: float) -> float:
    """``min(high, max(low, x))`` (NaN gives ``low``)."""
    x = x if x > low else low
    return x if x < high else high


def at_least(x: float, low: float) -> float:
    """``max(low, x)`` (NaN gives ``low``)."""
    return x if x > low else low


class PairDelay:
    """Fixed delay of a pair of floats in whole ticks: :meth:`delayed` gives the pair pushed
    ``delay_ticks`` pushes ago (``initial`` until then)."""

    def __init__(self, delay_ticks: int, initial: tuple[float, float]) -> None:
        # The pairs of the last delay_ticks + 1 pushes, oldest first.
        pair = (float(initial[0]), float(initial[1]))
        self._pairs = deque([pair] * (delay_ticks + 1), maxlen=delay_ticks + 1)

    def push(self, a: float, b: float) -> None:
        self._pairs.append((a, b))

    def delayed(self) -> tuple[float, float]:
        return self._pairs[0]
