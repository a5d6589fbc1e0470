"""Mergeable results of independent iterations: :class:`Partial` and :func:`merge_partials`.

Global-radius SPPM/PPM (Knaus & Zwicker 2011) and vcm/bdpt make iterations that are
independent given their index, so the sums of runs over disjoint iteration ranges (other
processes, machines: :mod:`pmint.distributed`) merge by adding. Plain numpy: no Mitsuba
variant is needed to merge or read them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Partial:
    """Self-contained result of global-radius iterations (Knaus & Zwicker 2011).

    Iterations are independent given their index, so results of runs over disjoint
    iteration ranges (other processes, machines) merge by adding: :func:`merge_partials`.
    Arrays are float64 numpy, H x W x C (C spectral channels: 3 in RGB, 1 in mono).
    """
    sum: np.ndarray        # Σ_i x_i per pixel and channel
    sum_sq: np.ndarray     # Σ_i x_i²
    count: int             # iterations
    ranges: list = field(default_factory=list)   # (seed, first iteration, iterations) merged
    settings: dict = field(default_factory=dict)  # what must agree for a merge
    #: Extra per-pixel sums that merge by adding like ``sum`` (vcm: one image per technique
    #: group), name -> H x W x C float64 array; :meth:`layer` gives their mean.
    layers: dict = field(default_factory=dict)

    def layer(self, name: str) -> np.ndarray:
        """The mean of the extra layer ``name`` over the iterations."""
        return self.layers[name] / max(self.count, 1)

    def mean(self) -> np.ndarray:
        """The image: the average of the iterations' estimates."""
        return self.sum / max(self.count, 1)

    def variance(self) -> np.ndarray:
        """Estimated variance of :meth:`mean` per value: s² / n with s² the sample variance
        of the iterations (inf for fewer than 2). The iterations' radii differ, so their
        expectations do too and s² also holds that spread: too large on average, not too
        small. Bias is not included."""
        n = self.count
        if n < 2:
            return np.full_like(self.sum, np.inf)
        s2 = np.maximum(self.sum_sq - self.sum * self.sum / n, 0.0) / (n - 1)
        return s2 / n


def merge_partials(parts) -> Partial:
    """Merge :class:`Partial` results of global-radius runs: sums, sums of squares and
    counts add. Raises ValueError when settings or image shapes differ, or when two parts
    share a (seed, iteration): those are the same samples, not independent ones."""
    parts = list(parts)
    if not parts:
        raise ValueError("merge_partials(): nothing to merge")
    first = parts[0]
    seen = set()
    for p in parts:
        if p.settings != first.settings:
            diff = {k: (first.settings.get(k), p.settings.get(k))
                    for k in set(first.settings) | set(p.settings)
                    if first.settings.get(k) != p.settings.get(k)}
            raise ValueError(f"merge_partials(): settings differ: {diff}")
        if p.sum.shape != first.sum.shape:
            raise ValueError(f"merge_partials(): image shapes differ: {p.sum.shape} vs {first.sum.shape}")
        for seed, start, count in p.ranges:
            for it in (range(start, start + count)):
                if (seed, it) in seen:
                    raise ValueError(f"merge_partials(): iteration {it} of seed {seed} appears "
                                     "twice (identical samples)")
                seen.add((seed, it))
        if set(p.layers) != set(first.layers):
            raise ValueError(f"merge_partials(): layers differ: {sorted(p.layers)} vs "
                             f"{sorted(first.layers)}")
    return Partial(sum(p.sum for p in parts), sum(p.sum_sq for p in parts),
                   sum(p.count for p in parts), [r for p in parts for r in p.ranges],
                   dict(first.settings),
                   {k: sum(p.layers[k] for p in parts) for k in first.layers})
