"""Cycle-aligned statistics: mean ± SD across reference cycles as a function of phase."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kneeaan.report.metrics import cycle_index


@dataclass(frozen=True)
class CycleProfile:
    """Mean and SD of a signal across complete reference cycles.

    Attributes
    ----------
    phase : ndarray, shape (n_bins,)
        Bin centres of the cycle position, 1 (0 = start of extension).
    mean, sd : ndarray, shape (n_bins,)
        Across-cycle mean and standard deviation, unit of the signal.
    n_cycles : int
        Number of complete cycles averaged.
    """

    phase: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    n_cycles: int


def cycle_profile(values, ref_phase, *, n_bins: int = 100) -> CycleProfile:
    """Average ``values`` over the complete cycles told by ``ref_phase``.

    A cycle is complete when it covers every phase bin; partial first/last cycles are left
    out so that a session cut mid-cycle does not bias the mean.
    """
    values = np.asarray(values, dtype=float)
    phase = np.asarray(ref_phase, dtype=float)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    ok = np.isfinite(phase) & np.isfinite(values)
    cycles = cycle_index(np.where(np.isfinite(phase), phase, 0.0))
    bins = np.clip(np.digitize(phase, edges) - 1, 0, n_bins - 1)
    rows = []
    for c in np.unique(cycles[ok]):
        sel = ok & (cycles == c)
        sums = np.bincount(bins[sel], weights=values[sel], minlength=n_bins)
        counts = np.bincount(bins[sel], minlength=n_bins)
        if np.all(counts > 0):
            rows.append(sums / counts)
    if not rows:
        nan = np.full(n_bins, np.nan)
        return CycleProfile(centres, nan, nan.copy(), 0)
    stack = np.vstack(rows)
    return CycleProfile(centres, stack.mean(axis=0), stack.std(axis=0), len(rows))
