"""Radiance estimates from stored photons (seed document, "Radiance estimate").

    L_r(x, ω_o) ≈ 1/(π r²) · Σ_p f_r(x, ω_p, ω_o) Φ_p

over the k nearest photons (r = distance to the k-th, capped at r_max) or over
all photons within a fixed radius. Photons arriving from the other side of the
surface than the viewer are skipped (the seed tests dot(ω_p, N) > 0; we compare
against the viewing side so two-sided BSDFs seen from behind work too). An
optional kernel weights photons by distance to reduce blur at edges:

    box           w = 1,             ∫ w dA = π r²
    cone (k=1)    w = 1 - d/r,       ∫ w dA = π r² / 3      (Jensen 2001, eq. 7.9)
    epanechnikov  w = 1 - d²/r²,     ∫ w dA = π r² / 2
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

KERNELS = ("box", "cone", "epanechnikov")
_KERNEL_AREA = {"box": 1.0, "cone": 1.0 / 3.0, "epanechnikov": 0.5}


def kernel_weight(kernel: str, d2, r2):
    if kernel == "box":
        return mi.Float(1.0)
    if kernel == "cone":
        return dr.maximum(1.0 - dr.safe_sqrt(d2 / r2), 0.0)
    if kernel == "epanechnikov":
        return dr.maximum(1.0 - d2 / r2, 0.0)
    raise ValueError(f"unknown kernel {kernel!r}; choose one of {KERNELS}")


def smooth_context(mode=None) -> mi.BSDFContext:
    """A BSDF context restricted to the non-delta lobes (f_r,D of the seed's split)."""
    ctx = mi.BSDFContext(mode if mode is not None else mi.TransportMode.Radiance)
    ctx.type_mask = int(mi.BSDFFlags.Smooth)
    return ctx


def delta_context(mode=None) -> mi.BSDFContext:
    """A BSDF context restricted to the delta lobes (f_r,S: recursion)."""
    ctx = mi.BSDFContext(mode if mode is not None else mi.TransportMode.Radiance)
    ctx.type_mask = int(mi.BSDFFlags.Delta)
    return ctx


def photon_radiance(photons, grid, si: mi.SurfaceInteraction3f, bsdf, radius,
                    kernel: str = "box", active=True):
    """Σ_p w_p f_r(x, ω_p, ω_o) Φ_p / (∫w dA) at ``si`` over the photons within ``radius``.

    ``radius`` is a python float or per-lane mi.Float. Returns (L_r, photon count).
    """
    ctx = smooth_context()
    r2 = dr.square(mi.Float(radius))
    view_side = dr.sign(dr.dot(si.to_world(si.wi), si.n))

    def contribution(j, d2, mask):
        wi = dr.gather(mi.Vector3f, photons.wi, j, mask)
        flux = dr.gather(mi.Spectrum, photons.flux, j, mask)
        ok = mask & (dr.dot(wi, si.n) * view_side > 0)
        wo = si.to_local(wi)
        f_cos = bsdf.eval(ctx, si, wo, ok)
        # BSDF.eval returns f·|cos θ_o|; the density estimate needs f alone.
        f = f_cos / dr.maximum(dr.abs(mi.Frame3f.cos_theta(wo)), 1e-6)
        w = kernel_weight(kernel, d2, r2)
        return dr.select(ok, f * flux * w, 0.0)

    acc, count = grid.range_query(si.p, radius, contribution, mi.Spectrum(0.0), active)
    norm = dr.pi * r2 * _KERNEL_AREA[kernel]
    L = dr.select(active & (r2 > 0), acc / dr.maximum(norm, 1e-30), 0.0)
    return mi.Spectrum(L), count


def knn_radiance(photons, grid, si, bsdf, k: int, r_max: float, min_photons: int,
                 kernel: str = "box", active=True):
    """The seed's RadianceEstimate: k nearest photons within r_max, zero below ``min_photons``.

    k = 0 means a fixed-radius estimate at r_max.
    """
    if k > 0:
        r, _ = grid.knn(si.p, k, r_max, active)
        r = dr.select(r > 0, r, r_max)
    else:
        r = mi.Float(r_max)
    L, count = photon_radiance(photons, grid, si, bsdf, r, kernel, active)
    return dr.select(count >= min_photons, L, 0.0), count
