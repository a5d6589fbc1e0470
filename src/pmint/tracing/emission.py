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

Area emitters are sampled here, not by ``sample_ray``: a uniform position on the shape
(``sample_position``), a cosine-weighted direction, and the radiance evaluated there
(``eval``), weight L_e π / p_A: the distribution of Mitsuba's area ``sample_ray``, whose
wavelength sampling calls ``Texture::sample_spectrum``, which procedural textures
(``checkerboard``, ``mesh_attribute``, ...) do not implement. A vectorized ``sample_ray``
call traces every emitter alive in the process (Dr.Jit's registry, not only the scene's), so
the other emitters are called one by one (their own ``sample_ray``) where they are few
(PER_EMITTER_MAX) or such an emitter is in the scene, instead of through one call.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .rays import offset_origin

#: Samples per emitter for the power estimate (fixed, so results are reproducible).
POWER_SAMPLES = 1 << 16
#: Up to this many non-area emitters are sampled one by one (their own sample_ray, inlined
#: in the kernel), not through one vectorized call (module docstring).
PER_EMITTER_MAX = 8


@dataclass
class EmitterPowers:
    """Emitted power of each of a scene's emitters and the selection distribution."""
    power: list          # Φ_l per emitter (mean over spectral channels), python floats
    power_rgb: list      # Φ_l per emitter, per channel
    rel_error: list      # relative standard error of each Φ_l estimate (0 for exact ones)
    distribution: object # mi.DiscreteDistribution over emitters, pmf ∝ power (None if no power)
    total: float         # Φ_total = Σ Φ_l
    area: list = None    # per emitter: a surface emitter (sampled by area_emission)
    per_emitter: bool = False  # call the non-area emitters' sample_ray one by one
                               # (module docstring)

    @property
    def count(self) -> int:
        return len(self.power)


def unsampled_textures(emitter) -> list:
    """The textures of ``emitter`` (its radiance, intensity, ...) that do not implement
    ``Texture::sample_spectrum`` (probed: Mitsuba raises "not implemented")."""
    out = []
    for node, (parent, _) in mi.traverse(emitter).hierarchy.items():
        if parent is not emitter or not isinstance(node, mi.Texture):
            continue
        try:
            node.sample_spectrum(dr.zeros(mi.SurfaceInteraction3f, 2),
                                 dr.zeros(mi.Float, 2) if mi.is_spectral else dr.zeros(mi.Color0f))
        except RuntimeError:
            out.append(node)
    return out


def area_emission(emitter, time, s2, s3, active=True):
    """(ray, weight) of a surface emitter: position by ``sample_position`` (s2), a cosine-
    weighted direction (s3), weight L_e(x, ω) π / p_A(x) (the emission of ``sample_ray``
    without its wavelength sampling; module docstring). ``emitter``: an Emitter or an
    EmitterPtr array."""
    ps, _ = emitter.sample_position(time, s2, active)
    local = mi.warp.square_to_cosine_hemisphere(s3)
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(local))
    si.p, si.n, si.uv, si.time = ps.p, ps.n, ps.uv, ps.time
    si.sh_frame = mi.Frame3f(ps.n)
    si.wi = local
    if not mi.is_spectral:
        si.wavelengths = dr.zeros(mi.Color0f)
    d = si.sh_frame.to_world(local)
    ray = mi.Ray3f(offset_origin(ps.p, ps.n, d), d, dr.largest(mi.Float), si.time,
                   si.wavelengths)
    weight = emitter.eval(si, active) * dr.select(ps.pdf > 0, dr.pi / ps.pdf, 0.0)
    return ray, weight


def _emitter_ray(em, area: bool, sample1, s2, s3, active=True):
    if area:
        return area_emission(em, 0.0, s2, s3, active)
    return em.sample_ray(0.0, sample1, s2, s3, active)


def emitter_powers(scene: mi.Scene, samples: int = POWER_SAMPLES) -> EmitterPowers:
    """Estimate Φ_l = E[weight] of each emitter's photon sampling (``sample_emission``)."""
    emitters = scene.emitters()
    power, power_rgb, rel = [], [], []
    area = [mi.has_flag(em.flags(), mi.EmitterFlags.Surface) for em in emitters]
    for i, em in enumerate(emitters):
        rng = mi.PCG32(samples, initseq=mi.UInt64(0x9E3779B97F4A7C15 + i))
        _, w = _emitter_ray(em, area[i], rng.next_float32(),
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
    # Few non-area emitters: always one by one (a textured emitter of another scene alive in
    # the process breaks the vectorized call too: Dr.Jit traces every registered emitter).
    per_emitter = sum(not a for a in area) <= PER_EMITTER_MAX or \
        any(a and unsampled_textures(em) for a, em in zip(area, emitters))
    return EmitterPowers(power, power_rgb, rel, dist, total, area, per_emitter)


def _select_ray(mask, a: mi.Ray3f, b: mi.Ray3f) -> mi.Ray3f:
    return mi.Ray3f(dr.select(mask, a.o, b.o), dr.select(mask, a.d, b.d),
                    dr.select(mask, a.maxt, b.maxt), a.time, a.wavelengths)


def sample_emission(scene: mi.Scene, powers: EmitterPowers, n_total: int,
                    rng: mi.PCG32, active: mi.Bool | bool = True):
    """Sample photon rays; returns (ray, Φ_p,0, emitter index).

    ``n_total`` is N of the flux formula: the number of photon paths of the whole
    pass (all chunks), so the photons of every chunk carry Φ_total / N. The random numbers
    are drawn in the order emitter (1), wavelength (1), position (2), direction (2).
    """
    idx, pmf = powers.distribution.sample_pmf(rng.next_float32(), active)
    emitter = dr.gather(mi.EmitterPtr, scene.emitters_dr(), idx, active)
    sample1 = rng.next_float32()
    s2 = mi.Point2f(rng.next_float32(), rng.next_float32())
    s3 = mi.Point2f(rng.next_float32(), rng.next_float32())
    area = mi.Bool(active) & mi.has_flag(emitter.flags(), mi.EmitterFlags.Surface)
    ray, weight = area_emission(emitter, 0.0, s2, s3, area)
    other = mi.Bool(active) & ~area
    if not powers.per_emitter:
        ray_o, weight_o = emitter.sample_ray(0.0, sample1, s2, s3, other)
        ray = _select_ray(area, ray, ray_o)
        weight = dr.select(area, weight, weight_o)
    else:
        for i, em in enumerate(scene.emitters()):
            if powers.area[i]:
                continue
            mine = other & (idx == i)
            ray_o, weight_o = em.sample_ray(0.0, sample1, s2, s3, mine)
            ray = _select_ray(mine, ray_o, ray)
            weight = dr.select(mine, weight_o, weight)
    inv_n = dr.opaque(mi.Float, 1.0 / float(n_total))
    flux = weight * dr.select(pmf > 0, inv_n / pmf, 0.0)
    return ray, mi.Spectrum(flux), idx
