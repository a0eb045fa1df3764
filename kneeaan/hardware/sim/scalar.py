"""Float helpers for the simulator's per-tick code.

The builtins ``min`` and ``max`` cost several times the comparison they make; the per-tick
code clamps a few dozen floats a tick, so it uses these instead. Each gives exactly the
builtin expression it names, for every float (NaN and signed zeros included).
"""

from __future__ import annotations


def clamp(x: float, low: float, high: float) -> float:
    """``min(high, max(low, x))`` (NaN gives ``low``)."""
    x = x if x > low else low
    return x if x < high else high


def at_least(x: float, low: float) -> float:
    """``max(low, x)`` (NaN gives ``low``)."""
    return x if x > low else low
