"""Radiance estimates from stored photons (seed document, "Radiance estimate").

    L_r(x, ω_o) ≈ 1/(π r²) · Σ_p f_r(x, ω_p, ω_o) Φ_p

over the k nearest photons (r = distance to the k-th, capped at r_max) or over
all photons within a fixed radius. Photons arriving from the other side of the
surface than the viewer are skipped (the seed tests dot(ω_p, N) > 0; we compare
against the viewing side so two-sided BSDFs seen from behind work too), except where
the BSDF has a glossy or diffuse transmission lobe (``photon_term``). An
optional kernel weights photons by distance to reduce blur at edges:

    box           w = 1,             ∫ w dA = π r²
    cone (k=1)    w = 1 - d/r,       ∫ w dA = π r² / 3      (Jensen 2001, eq. 7.9)
    epanechnikov  w = 1 - d²/r²,     ∫ w dA = π r² / 2
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .tracing.records import (decode_flux, encode_flux, flux_scale_for, oct_decode, oct_encode,
                              position_key, unpack_depth, unpack_normal)
from .tracing.transport import diffuse_only, has_smooth_transmission
from .util import concat, no_single_lane, uint32_from_numpy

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


def photon_term(photons, si: mi.SurfaceInteraction3f, bsdf, depth_limit=None,
                transmission: bool = False, lambertian: bool = False,
                only_lambertian: bool = False):
    """The per-photon term every density estimate shares: ``term(j, mask, x=None, w=None) ->
    (f_r Φ_p, ok)``; ``x`` is the photon's position where the grid query passes it
    (``position=True``), None reads it; ``w`` its direction's code where a packed map's grid
    passes it (``word=True``, ``PhotonMap.pack``), None reads it.

    f_r uses the non-delta lobes; photons arriving from the other side of the surface
    than the viewer are skipped (the seed tests dot(ω_p, N) > 0; comparing with the
    viewing side makes two-sided BSDFs seen from behind work too); ``depth_limit``
    (mi.UInt32, one value or one per query, or None) keeps only photons of at most that
    many segments from the light. Call it inside a grid query's callback.

    ``transmission`` (static: the scene has glossy or diffuse transmission lobes,
    tracing/transport.py): where the BSDF at the query has such a lobe, photons from the
    other side count too, with f_r evaluated for the pair (ω_p on the far side, ω_o):
    Mitsuba's eval in Radiance mode, which holds the 1/η² of radiance crossing the
    interface (the photons, traced in Importance mode, carry flux, which refraction does
    not scale). Reflection-only BSDFs keep the side test (it stops leaks through thin walls).

    ``lambertian`` (static: the scene's diffuse-only BSDFs are Lambertian,
    tracing/transport.SceneLobes): at queries whose BSDF is diffuse-only, f_r is one value
    over the viewer's hemisphere, evaluated once per query at the normal instead of once per
    photon (a virtual call in the query loop). ``only_lambertian`` (static: every BSDF of
    the scene with a non-delta lobe is Lambertian, the others delta-only, SceneLobes
    .smooth_lambertian): the per-photon evaluation is not traced at all. Traced and masked
    off, it still cost the SPPM gather 15 of 60 ms on the pool scene (diffuse and dielectric
    BSDFs; 0.6 ms on the all-diffuse Cornell box), /tmp ablation at 256², 250 K paths.
    """
    ctx = smooth_context()
    view_side = dr.sign(dr.dot(si.to_world(si.wi), si.n))
    n_view = si.n * view_side
    if transmission:
        both_sides = has_smooth_transmission(bsdf.flags())
    lambertian |= only_lambertian
    if lambertian:
        lamb = diffuse_only(bsdf.flags())
        # At the shading normal on the viewer's side; a photon counts where its direction
        # is on that side of the shading frame too (as the BSDF's own eval decides: with
        # shading normals the geometric side test above is not the same test).
        side = dr.sign(mi.Frame3f.cos_theta(si.wi))
        f_lamb = bsdf.eval(ctx, si, mi.Vector3f(0.0, 0.0, side), lamb)

    def term(j, mask, x_j=None, w=None):
        # The records are decoded here, in the query kernel (tracing/records.py).
        wi = photons.gather_wi(j, mask, w)
        same = dr.dot(wi, si.n) * view_side > 0
        ok = mask & same
        # The normal of the photon's side: n_view, or its opposite for a transmitted photon.
        n_side = n_view
        if transmission:
            ok = mask & (same | both_sides)
            n_side = dr.select(same, n_view, -n_view)
        # Convex edges: a photon on the inside of an adjacent face (a closed box around a
        # light, seen from outside) arrives from the viewer's side of this face's plane, so
        # the side test keeps it: light leaks round the edge. It lies behind the viewer's
        # tangent plane and its surface faces another way; photons round concave corners
        # (in front of the plane) and on gently curved surfaces (normals nearly parallel)
        # are kept as before (tests/test_stiff.py::test_light_enclosed_in_opaque_box).
        nd, flux_of = photons.gather_nd_flux(j, mask)
        n_j = unpack_normal(nd)
        if x_j is None:
            x_j = photons.gather_position(j, mask)
        ok &= (dr.dot(n_j, n_side) >= 0.5) | (dr.dot(x_j - si.p, n_side) >= 0.0)
        if depth_limit is not None:
            ok &= unpack_depth(nd) <= depth_limit
        flux = flux_of(ok)
        wo = si.to_local(wi)
        # BSDF.eval returns f·|cos θ_o|; the density estimate needs f alone.
        if only_lambertian:
            # (a delta-only BSDF: lamb false, f_lamb 0, as its eval in smooth_context)
            f = dr.select(lamb & (mi.Frame3f.cos_theta(wo) * side > 0), f_lamb, 0.0)
        elif lambertian:
            f = bsdf.eval(ctx, si, wo, ok & ~lamb) / \
                dr.maximum(dr.abs(mi.Frame3f.cos_theta(wo)), 1e-6)
            f = dr.select(lamb, dr.select(mi.Frame3f.cos_theta(wo) * side > 0, f_lamb, 0.0), f)
        else:
            f = bsdf.eval(ctx, si, wo, ok) / dr.maximum(dr.abs(mi.Frame3f.cos_theta(wo)), 1e-6)
        return dr.select(ok, f * flux, 0.0), ok

    return term


def photon_radiance(photons, grid, si: mi.SurfaceInteraction3f, bsdf, radius,
                    kernel: str = "box", active=True, max_depth: int | None = None,
                    transmission: bool = False, lambertian: bool = False,
                    only_lambertian: bool = False):
    """Σ_p w_p f_r(x, ω_p, ω_o) Φ_p / (∫w dA) at ``si`` over the photons within ``radius``.

    ``radius`` is a python float or per-lane mi.Float. ``max_depth``: only photons of at
    most that many segments from the light (a path-length limit; an int, or ``mi.UInt32``
    per lane). ``transmission``, ``lambertian``, ``only_lambertian``: see
    :func:`photon_term`. Returns (L_r, count).
    """
    if isinstance(radius, (int, float)):
        radius = dr.opaque(mi.Float, float(radius))  # a literal would recompile per value
    r2 = dr.square(mi.Float(radius))
    depth_limit = None if max_depth is None else \
        dr.opaque(mi.UInt32, max(max_depth, 0)) if isinstance(max_depth, int) else \
        mi.UInt32(max_depth)
    term = photon_term(photons, si, bsdf, depth_limit, transmission, lambertian,
                       only_lambertian)

    def contribution(j, d2, mask, x, w):
        value, _ = term(j, mask, x, w)
        return value * kernel_weight(kernel, d2, r2)

    # (word=True: a packed map's direction codes come with the positions, PhotonMap.pack)
    acc, count = grid.range_query(si.p, radius, contribution, mi.Spectrum(0.0), active,
                                  word=True)
    norm = dr.pi * r2 * _KERNEL_AREA[kernel]
    L = dr.select(active & (r2 > 0), acc / dr.maximum(norm, 1e-30), 0.0)
    return mi.Spectrum(L), count


def knn_radiance(photons, grid, si, bsdf, k: int, r_max: float, min_photons: int,
                 kernel: str = "box", active=True, r_guess: float | None = None,
                 max_depth=None, transmission: bool = False,
                 lambertian: bool = False, only_lambertian: bool = False):
    """The seed's RadianceEstimate: k nearest photons within r_max, zero below ``min_photons``.

    k = 0 means a fixed-radius estimate at r_max. ``r_guess`` (< r_max) is a radius
    expected to hold k photons: lanes that find k within it are done at a fraction of
    the cost (a k-NN pass visits every photon within its search radius), the others
    search again up to r_max. The result is the same exact k-NN either way.
    """
    found = mi.Bool(False)
    if k > 0:
        r, found = knn_radius(grid, si.p, k, r_max, active, r_guess)
    else:
        # Opaque: r_max comes from the photon count (density_radius), which changes with the
        # seed, and a literal compiled the estimate's kernel again for every render.
        r = dr.opaque(mi.Float, r_max)
    L, count = photon_radiance(photons, grid, si, bsdf, r, kernel, active, max_depth,
                               transmission, lambertian, only_lambertian)
    if kernel == "box":
        # r_k passes through the k-th photon, so k photons over π r_k² overestimate the
        # density by k/(k-1) (exactly so for a Poisson process); (k-1)/(π r_k²) does not.
        c = mi.Float(count)
        L = dr.select(found & (c > 1), L * (c - 1) / dr.maximum(c, 1.0), L)
    return dr.select(count >= min_photons, L, 0.0), count


def density_radius(n_photons: int, area: float, k: int, factor: float = 2.0) -> float | None:
    """A radius that holds about ``factor² · k`` photons where the density is average."""
    if n_photons <= 0 or area <= 0 or k <= 0:
        return None
    return factor * (k * area / (dr.pi * n_photons)) ** 0.5


def knn_radius(grid, p, k: int, r_max: float, active=True, r_guess: float | None = None,
               growth: float | None = None):
    """(r, found): distance to the k-th nearest photon where k lie within r_max, else r_max.

    ``r_guess``: a first search radius; the lanes with fewer than k photons within it
    search again at r_max, or, with ``growth``, at r_guess·growth, r_guess·growth², ...
    (capped at r_max). A k-NN pass visits every photon within its radius, so lanes in
    sparse regions pay for the largest ball only. The result is the exact k-NN either way.
    """
    if growth is not None and not growth > 1.0:
        raise ValueError(f"knn_radius(): `growth` must be > 1, got {growth!r}")
    if r_guess is None or not (0 < r_guess < r_max):
        r, n = grid.knn(p, k, r_max, active)
        return r, n >= k
    r, n = grid.knn(p, k, r_guess, active)
    radius = r_guess
    while radius < r_max:
        radius = r_max if growth is None else min(r_max, radius * growth)
        again = dr.compress(mi.Bool(active) & (n < k))
        if dr.width(again) == 0:
            break
        r2, n2 = grid.knn(dr.gather(mi.Point3f, p, again), k, radius)
        dr.scatter(r, r2, again)
        dr.scatter(n, n2, again)
    return r, n >= k


# ---------------------- precomputed irradiance (final-gathering lookups) ----------------------
# Christensen, "Faster photon map global illumination" (1999), as Jensen (2001, §7.3)
# recommends for final gathering: irradiance is estimated once at a subset of the photon
# positions; a gather ray then averages the few precomputed values near its hit instead of
# searching k photons. Exact for Lambertian surfaces (L = ρ/π · E); callers use the direct
# estimate where a BSDF has glossy lobes.

@dataclass
class IrradianceCache:
    position: object   # mi.Point3f of the chosen photons, in grid order (None: ``packed``)
    normal_code: object  # mi.UInt32, octahedral normal turned to the side light arrived from
                         # (None: ``packed``)
    irradiance_code: object  # E at each point: RGB shared-exponent codes (mono: float32)
    scale: object      # opaque mi.Float: the codes' scale (tracing/records.encode_flux)
    grid: object       # HashGrid over the points (index-free: the arrays are in its order)
    radius: float      # lookup radius (about `points_per_lookup` points at mean density)
    #: Photon-depth limits m with an irradiance of their own (max_depth's estimates): level i
    #: of ``level_codes`` codes E from the photons of at most ``limits[i]`` segments, and
    #: level len(limits) E of all photons (= ``irradiance_code``), same scale; level i of
    #: point j at ``i * len(self) + j``, so a per-lane limit is one gather per point.
    limits: tuple = ()
    level_codes: object = None
    #: Segments of the longest photon the map holds: a limit at or above counts all of them.
    deepest: int = 0
    #: The points and their normal codes live in the grid's 16-byte packets (HashGrid.pack:
    #: a lookup reads both with one packet gather); ``position`` and ``normal_code`` are None.
    packed: bool = False

    def __len__(self) -> int:
        return self.grid.n_points

    def points(self) -> mi.Point3f:
        """The cache points in grid order (a copy where ``packed``)."""
        return self.grid.points if self.position is None else self.position

    def normal_codes(self) -> mi.UInt32:
        """The normal codes in grid order (a copy where ``packed``)."""
        if self.normal_code is not None:
            return self.normal_code
        return self.grid.read(dr.arange(mi.UInt32, len(self)))[1]

    @property
    def normal(self) -> mi.Normal3f:
        return oct_decode(self.normal_codes(), CACHE_NORMAL_BITS)

    def level_offset(self, limit, active=True):
        """(offset, covered) of photon-depth limits ``limit`` (an int or ``mi.UInt32`` per
        lane; None: all photons): the ``level_codes`` offset of each limit's E
        (:meth:`irradiance`), and whether the cache holds E of that limit: it is one of
        :attr:`limits` or at least :attr:`deepest` (E of all photons, bit for bit). An int
        limit the cache lacks raises ``ValueError``."""
        if limit is None:
            return None, mi.Bool(active)
        if isinstance(limit, int):
            if limit in self.limits:
                return dr.opaque(mi.UInt32, self.limits.index(limit) * len(self)), \
                    mi.Bool(active)
            if limit >= self.deepest:
                return None, mi.Bool(active)
            raise ValueError(f"IrradianceCache: no irradiance of photon-depth limit {limit} "
                             f"(limits {self.limits}, deepest photon {self.deepest})")
        limit = mi.UInt32(limit)
        every = limit >= dr.opaque(mi.UInt32, self.deepest)
        if not self.limits:
            return None, mi.Bool(active) & every
        level = dr.full(mi.UInt32, len(self.limits) + 1, dr.width(limit))   # (not held)
        for i, m in enumerate(self.limits):
            level = dr.select(limit == dr.opaque(mi.UInt32, m), i, level)
        level = dr.select(every, len(self.limits), level)
        covered = mi.Bool(active) & (level <= len(self.limits))
        return dr.select(covered, level, 0) * dr.opaque(mi.UInt32, len(self)), covered

    def irradiance(self, j, active=True, offset=None) -> mi.Spectrum:
        """E at cache points ``j`` (decoded); ``offset`` (:meth:`level_offset`): E of that
        photon-depth limit (None: of all photons)."""
        if offset is None:
            code = dr.gather(type(self.irradiance_code), self.irradiance_code, j, active)
        else:
            code = dr.gather(type(self.level_codes), self.level_codes, offset + j, active)
        return decode_flux(code, self.scale)


#: Bits per octahedral coordinate of a cache point's normal (one 4-byte gather per point in
#: a lookup instead of three; 2^-15 steps, far finer than the lookup's cos > 0.7 test).
#: The irradiance is stored like a photon's flux (4 bytes in RGB, rounded stochastically:
#: unbiased, within 2^-8 of the largest channel): a lookup's query kernel measured 1.2x
#: faster than with three float gathers per point.
CACHE_NORMAL_BITS = 16


def _is_cache_point(j, stride: int):
    """A photon index's pseudo-random membership of the cache (probability 1/stride)."""
    h = mi.UInt32(j) * 0x9E3779B1
    h = (h ^ (h >> 16)) * 0x85EBCA6B
    h ^= h >> 13
    return (h % stride) == 0


#: Where the fixed radius holds more than DENSE_FACTOR times the k photons it holds at the
#: mean density, a cache point's estimate reads a thinned-out photon set (``dense_levels``).
DENSE_FACTOR = 8.0
#: Thinning levels: level j keeps one photon in 4^j, j <= DENSE_LEVELS (4^8 = 65536).
DENSE_LEVELS = 8


def _kept_at_level(j, level: int):
    """A photon index's pseudo-random membership of thinning level ``level`` (probability
    4^-level, nested: level + 1 keeps a subset of level), independent of ``_is_cache_point``
    (other multipliers, high bits)."""
    if not 1 <= level <= 16:
        raise ValueError(f"_kept_at_level(): `level` must be in 1..16, got {level!r}")
    h = mi.UInt32(j) * 0x2C1B3C6D
    h = (h ^ (h >> 15)) * 0x297A2D39
    h ^= h >> 16
    return (h >> (32 - 2 * level)) == 0


def dense_levels(p, r: float, k: int, stride: int):
    """Thinning level j of each cache point ``p``: its irradiance estimate reads one photon
    in 4^j, scaled up by the fraction kept (numpy int array).

    The fixed radius r holds about k photons at the scene's mean density; where photons
    crowd (under a small lamp, in a lampshade, at a caustic's focus) it holds hundreds of
    times as many, and the precompute's cost is the photons its balls hold (a lamp in a
    shade: 29 s of a 30 s render). A point counts the cache points c in its cell of side 2r
    (the larger count of two grids offset by half a cell, so that a point near a face sees
    the density beside it): on a plane through the cell they estimate n̂ = c (stride - 1) π / 4
    photons in its ball, and j is the least level with n̂ / 4^j <= DENSE_FACTOR k. So points
    up to DENSE_FACTOR times the mean density read every photon, and a dense point's ball
    still holds about 2k to 8k photons. Thinning is Russian roulette on photons: the
    estimate's expectation is the fixed-radius estimate's, its blur the same; only its
    variance grows, where photons are plentiful. The level comes from the cache points, the
    thinned-out subset that estimates no irradiance, so it is independent of the photons
    counted at it.
    """
    P = [np.asarray(c, dtype=np.float32) for c in (p.x, p.y, p.z)]
    if len(P[0]) == 0:
        return np.zeros(0, dtype=np.int64)
    P = [a - a.min() for a in P]
    c = 0
    for shift in (0.0, 0.5):
        cell = [np.floor(a * np.float32(0.5 / r) + np.float32(shift)).astype(np.int64)
                for a in P]
        dims = [int(ci.max()) + 1 for ci in cell]
        cells = dims[0] * dims[1] * dims[2]
        if cells < 2 ** 62:
            key = (cell[0] * dims[1] + cell[1]) * dims[2] + cell[2]
        else:   # (a radius tiny against the points' extent)
            key = np.stack(cell, 1)
        if cells <= max(4 * len(P[0]), 1 << 22):
            c = np.maximum(c, np.bincount(key, minlength=cells)[key])
        else:
            _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True,
                                           axis=0 if key.ndim == 2 else None)
            c = np.maximum(c, counts[inverse.reshape(-1)])
    n_hat = c * (stride - 1) * np.pi / 4.0
    level = np.ceil(np.log(np.maximum(n_hat / (DENSE_FACTOR * k), 1.0)) / np.log(4.0))
    return np.clip(level, 0, DENSE_LEVELS).astype(np.int64)


def cache_irradiance(photons, grid, p, n_o, r: float, k: int, stride: int, limits=()):
    """E at cache points ``p`` (normals ``n_o``) from the photons within r on the same side
    and surface that are not cache points, each point reading the photon set of its
    ``dense_levels`` level. ``photons`` are in the order of ``grid`` (index-free).

    ``limits``: photon-depth limits m (ints >= 1). Then the result is the list
    ``[E, E_m1, E_m2, ...]``, E_m from the photons of at most m segments (the same photons
    and weights otherwise, in the same pass): what an estimate under max_depth counts
    (photon_term's ``depth_limit``). Without, E alone."""
    from .search.grid import SCAN_HEAVY, HashGrid

    level = dense_levels(p, r, k, stride)
    limits = tuple(int(m) for m in limits)
    if any(m < 1 for m in limits):
        raise ValueError(f"cache_irradiance(): photon-depth `limits` must be >= 1, got {limits}")
    # Opaque: a render's limits change with max_depth, not the kernel (only their number).
    lim_op = [dr.opaque(mi.UInt32, m) for m in limits]

    def irradiance_at(q, n_q, grid_l, pm_l, scale, all_photons):
        # pm_l: photons in grid_l's order (fn's j is a sorted position). ``all_photons``:
        # pm_l is the map, whose cache points are skipped here; else a thinned-out copy that
        # holds none. ``scale``: the map's photon count over the count of those read. Opaque,
        # as the scale: every level runs the same kernel, so a render that meets its first
        # dense level compiles none.
        skip_cache = dr.opaque(mi.Bool, all_photons)

        def irradiance(j, d2, mask, x, w):
            # (w: the direction's code where pm_l is packed, PhotonMap.pack)
            wi = pm_l.gather_wi(j, mask, w)
            nd, flux_of = pm_l.gather_nd_flux(j, mask)
            nj = unpack_normal(nd)
            ok = mask & (dr.dot(wi, n_q) > 0) & (dr.dot(nj, n_q) > 0.5)
            # Only the photons that are not cache points (scaled by n / their count below).
            # Counting them biased both ways: a point's own photon added +1/k to every
            # estimate, and a lookup that averages the points it finds near a query sees, on
            # average, one point fewer near each than a typical point has (conditioning on
            # finding >= 1), which took about -0.6/k (measured +1.5 % and, without the first,
            # -2 % on the albedo-1 sphere furnace, tests/test_stiff.py). Cache points and the
            # photons that estimate their irradiance are then disjoint subsets (a thinning),
            # so neither bias remains.
            ok &= ~(skip_cache & _is_cache_point(j, stride))
            flux = dr.select(ok, flux_of(ok), 0.0)
            depth = unpack_depth(nd) if limits else None
            return [flux] + [dr.select(depth <= m, flux, 0.0) for m in lim_op]

        # SCAN_HEAVY: a photon's decoding costs more than looking at it (the sums bit for
        # bit the same; the precompute 1.07-1.08x faster, 1.16-1.19x with 8 limits, Cornell
        # box and pool, AMD EPYC 2026-12-24; scan=3 0.91-0.95x of 2).
        acc, _ = grid_l.range_query(q, r, irradiance,
                                    [mi.Spectrum(0.0) for _ in range(len(limits) + 1)],
                                    scan=SCAN_HEAVY, word=True)
        norm = dr.opaque(mi.Float, scale) / (dr.pi * dr.square(dr.opaque(mi.Float, r)))
        return [mi.Spectrum(a * norm) for a in acc]

    # E, then E_m per limit; unwrapped to E alone without limits.
    n, m = len(photons), dr.width(p)
    E = [dr.zeros(mi.Spectrum, m) for _ in range(len(limits) + 1)]
    if m == 0:
        return E if limits else E[0]
    j_all = dr.arange(mi.UInt32, n)
    free = ~_is_cache_point(j_all, stride)
    # The photons read are scaled up by n over their count: the count the hash chose in this
    # map, not its mean (stride - 1) / stride, from which it strays by its binomial noise
    # (-0.48 % of E at 49 K photons of a point light over a plane: a bias that the seed does
    # not average away, as the hash of indices 0..n-1 is the same in every render).
    n_free = int(dr.count(free)[0])
    for lv in range(int(level.max()) + 1):
        at = np.flatnonzero(level == lv)
        if len(at) == 0:
            continue
        sel = no_single_lane(uint32_from_numpy(at))   # (scattered twice, the same value)
        grid_l, pm_l, n_read = grid, photons, n_free
        if lv > 0:
            # One photon in 4^lv that is not a cache point, in a grid of cells r (a query's
            # box spans 3 per axis; cells of 2r, as the map's, measured 1.6x slower, of 0.7r
            # and 1.4r 1.3x and 1.4x). Weighted by the fraction the hash kept of this map
            # (4^-lv within its binomial noise, 4 % at 50 K photons and level 3).
            pm_l = photons.select(_kept_at_level(j_all, lv) & free)
            if len(pm_l) == 0:   # (a tiny map: read every photon)
                grid_l, pm_l = grid, photons
            else:
                n_read = len(pm_l)
                grid_l = HashGrid(pm_l.position, r, index=False)
                pm_l = pm_l.in_grid_order(grid_l).pack(grid_l)
        E_l = irradiance_at(dr.gather(mi.Point3f, p, sel), dr.gather(mi.Normal3f, n_o, sel),
                            grid_l, pm_l, n / max(n_read, 1), pm_l is photons)
        for E_i, E_li in zip(E, E_l):
            dr.scatter(E_i, E_li, sel)
        dr.eval(E)
        del grid_l, pm_l
    return E if limits else E[0]


def precompute_irradiance(photons, grid, k: int, r_max: float, area: float,
                          stride: int = 4, points_per_lookup: int = 8,
                          limits=()) -> IrradianceCache | None:
    """Irradiance at every stride-th photon from the photons on the same side and surface.

    The estimate uses the fixed radius that holds k photons at the scene's mean photon
    density (capped at r_max): one grid pass; a k-NN search per point cost ~10x more
    and the final gather averages the difference away. Where photons crowd far above the
    mean density, points read a thinned-out photon set (``dense_levels``). ``limits``:
    photon-depth limits with an irradiance of their own (:attr:`IrradianceCache.limits`).
    """
    from .search.grid import HashGrid

    n = len(photons)
    if n == 0:
        return None
    # Cache points: about every stride-th photon, chosen by a hash of its index, i.e.
    # independently of where it lies (photons arrive in grid order: every stride-th one of
    # that order favours dense cells, which measured +1.7 % on the sphere furnace).
    idx = dr.compress(_is_cache_point(dr.arange(mi.UInt32, n), stride))
    p = photons.gather_position(idx)
    n_o = photons.gather_normal(idx)
    dr.eval(p, n_o)
    m = dr.width(idx)
    r = min(r_max, density_radius(n, area, k, factor=1.0) or r_max)
    limits = tuple(sorted({int(x) for x in limits}))
    E = cache_irradiance(photons, grid, p, n_o, r, k, stride, limits)
    # E, then E_m per limit (a code holds finite values only).
    E = [dr.select(dr.isfinite(x), x, 0.0) for x in (E if limits else [E])]
    dr.eval(E)
    radius = density_radius(m, area, points_per_lookup, factor=1.0) or r_max
    radius = min(radius, r_max)
    # The cache in grid order, its grid index-free: a lookup reads a cell's points, normals
    # and irradiance from neighbouring memory, and the grid keeps no order (4 B per point less).
    grid = HashGrid(p, radius, index=False)
    # (E_m <= E channel by channel: E's scale holds them too.)
    e_max = float(dr.max(dr.max(E[0], axis=0))[0]) if dr.size_v(mi.Spectrum) > 1 else 1.0
    # A literal scale would compile a lookup kernel per scale.
    scale = dr.opaque(mi.Float, flux_scale_for(e_max, headroom_bits=1))
    key = position_key(p)
    codes = [encode_flux(x, scale, key) for x in E]
    code, *codes = grid.permute([oct_encode(n_o, CACHE_NORMAL_BITS)] + codes)
    dr.eval(code, codes)
    grid.release_order()
    # Levels: E_m per limit, then E (IrradianceCache.level_offset).
    level_codes = concat(codes[1:] + codes[:1]) if limits else None
    deepest = int(dr.max(photons.depth)[0])
    # The normal codes beside the points (a lookup reads every point it visits: one packet
    # gather for both where the grid packs, search.grid.PACKED_POINTS).
    del p
    if grid.pack(code):
        return IrradianceCache(None, None, codes[0], scale, grid, radius, limits, level_codes,
                               deepest, packed=True)
    return IrradianceCache(grid.points, code, codes[0], scale, grid, radius, limits,
                           level_codes, deepest)


def cache_lookup(cache: IrradianceCache, p, n_view, active=True, limit=None):
    """(ΣE, count): the irradiance of the cache points within the lookup radius of ``p``
    whose normal is within ~45° of ``n_view``, in the order the queries come (one range
    query: may run inside a symbolic loop). ``limit``: the irradiance of the photons of at
    most that many segments (an int or ``mi.UInt32`` per query; None: all): lanes whose limit
    the cache does not hold (:meth:`IrradianceCache.level_offset`) find nothing."""
    offset, covered = cache.level_offset(limit, active)

    def average(j, d2, mask, x, code):
        if code is None:   # (an unpacked cache)
            code = dr.gather(mi.UInt32, cache.normal_code, j, mask)
        nj = oct_decode(code, CACHE_NORMAL_BITS)
        ok = mask & (dr.dot(nj, n_view) > 0.7)
        return (dr.select(ok, cache.irradiance(j, ok, offset), 0.0),
                dr.select(ok, 1.0, 0.0))

    # (A packed cache's normal codes come with its points: word=True.)
    (E, w), _ = cache.grid.range_query(p, cache.radius, average,
                                       (mi.Spectrum(0.0), mi.Float(0.0)), covered, word=True)
    return E, w


def cached_radiance(cache: IrradianceCache, si, bsdf, active=True, limit=None):
    """(ρ/π · E, found): diffuse outgoing radiance at si from the irradiance cache
    (``limit``: of the photons of at most that many segments, :func:`cache_lookup`).

    ``found`` is false where no cached point lies within the lookup radius (sparse
    photons); callers must estimate those lanes otherwise, or the image darkens there.

    The lookups run in grid-slot order (``HashGrid.coherent_order``), so neighbouring SIMD
    lanes read the same cells: final-gather hits arrive scattered over the scene, and in
    that order a lookup was memory-bound (bench/bench_grid.py ``--cache-lookups``: 2.4x
    the rate with the sort, gathers and scatter back included). Evaluates (a sort).
    """
    n = dr.width(si.p)
    act = mi.Bool(active) & dr.full(mi.Bool, True, n)
    n_view = dr.mulsign(si.n, dr.dot(si.n, si.to_world(si.wi)))
    albedo = bsdf.eval_diffuse_reflectance(si, act)
    p = dr.select(act, si.p, 0.0)
    dr.eval(p, n_view, act, albedo)
    perm = cache.grid.coherent_order(p)
    g = lambda x: dr.gather(type(x), x, perm)  # noqa: E731
    p_s, n_s, act_s = g(p), g(n_view), g(act)
    if limit is not None and not isinstance(limit, int):
        limit = g(mi.UInt32(limit))   # (per lane: in the queries' order too)
    dr.eval(p_s, n_s, act_s, limit)   # read by every iteration of the query: stored
    E_s, w_s = cache_lookup(cache, p_s, n_s, act_s, limit)
    E, w = dr.zeros(mi.Spectrum, n), dr.zeros(mi.Float, n)
    dr.scatter(E, E_s, perm)
    dr.scatter(w, w_s, perm)
    found = act & (w > 0)
    return dr.select(found, albedo * dr.inv_pi * E / dr.maximum(w, 1.0), 0.0), found
