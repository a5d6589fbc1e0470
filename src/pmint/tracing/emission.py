"""Photon emission with light selection proportional to emitted power.

Seed document, "Photon emission": choose light l with P_l = Φ_l / Φ_total, sample
origin and direction from its emission distribution, and give the photon

    Φ_p,0 = (1/N) · L_e(x0, ω0) |cos θ0| / (P_l · p(x0, ω0)),

which is Φ_total / N for every photon when each emitter samples its own emission
exactly (uniform area lights, point lights). Mitsuba's ``Emitter.sample_ray``
returns the weight L_e |cos θ| / p(x0, ω0), whose expectation is Φ_l; we
estimate Φ_l from that expectation (exact for uniform emitters, a Monte Carlo
estimate with a stated error for textured ones) because Mitsuba's own emitter
sampling is uniform or user-weighted, not power-proportional.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

#: Samples per emitter for the power estimate (fixed, so results are reproducible).
POWER_SAMPLES = 1 << 16


@dataclass
class EmitterPowers:
    """Emitted power of each of a scene's emitters and the selection distribution."""
    power: list          # Φ_l per emitter (mean over spectral channels), python floats
    power_rgb: list      # Φ_l per emitter, per channel
    rel_error: list      # relative standard error of each Φ_l estimate (0 for exact ones)
    distribution: object # mi.DiscreteDistribution over emitters, pmf ∝ power (None if no power)
    total: float         # Φ_total = Σ Φ_l

    @property
    def count(self) -> int:
        return len(self.power)


def emitter_powers(scene: mi.Scene, samples: int = POWER_SAMPLES) -> EmitterPowers:
    """Estimate Φ_l = E[sample_ray weight] for each emitter of ``scene``."""
    emitters = scene.emitters()
    power, power_rgb, rel = [], [], []
    for i, em in enumerate(emitters):
        rng = mi.PCG32(samples, initseq=mi.UInt64(0x9E3779B97F4A7C15 + i))
        _, w = em.sample_ray(0.0, rng.next_float32(),
                             mi.Point2f(rng.next_float32(), rng.next_float32()),
                             mi.Point2f(rng.next_float32(), rng.next_float32()))
        w = dr.select(dr.isfinite(w), w, 0.0)
        nch = dr.size_v(type(w))
        lum = dr.mean(w, axis=0)  # mean over channels, per sample
        stats = [dr.mean(w[c]) for c in range(nch)] + [dr.mean(lum), dr.mean(lum * lum)]
        dr.eval(*stats)
        chans = [float(c[0]) for c in stats[:nch]]
        m, m2 = float(stats[nch][0]), float(stats[nch + 1][0])
        var = max(m2 - m * m, 0.0)
        power.append(m)
        power_rgb.append(chans)
        rel.append((var / samples) ** 0.5 / m if m > 0 else 0.0)
    total = float(sum(power))
    dist = None
    if total > 0 and all(p == p for p in power):
        dist = mi.DiscreteDistribution(mi.Float(power))
    return EmitterPowers(power, power_rgb, rel, dist, total)


def sample_emission(scene: mi.Scene, powers: EmitterPowers, n_total: int,
                    rng: mi.PCG32, active: mi.Bool | bool = True):
    """Sample photon rays; returns (ray, Φ_p,0, emitter index).

    ``n_total`` is N of the flux formula: the number of photon paths of the whole
    pass (all chunks), so the photons of every chunk carry Φ_total / N.
    """
    idx, pmf = powers.distribution.sample_pmf(rng.next_float32(), active)
    emitter = dr.gather(mi.EmitterPtr, scene.emitters_dr(), idx, active)
    ray, weight = emitter.sample_ray(0.0, rng.next_float32(),
                                     mi.Point2f(rng.next_float32(), rng.next_float32()),
                                     mi.Point2f(rng.next_float32(), rng.next_float32()),
                                     active)
    inv_n = dr.opaque(mi.Float, 1.0 / float(n_total))
    flux = weight * dr.select(pmf > 0, inv_n / pmf, 0.0)
    return ray, mi.Spectrum(flux), idx
