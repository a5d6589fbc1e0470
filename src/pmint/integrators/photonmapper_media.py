"""The photon mapper in participating media (issue 13): the volume photon map and the beam
radiance estimate.

Jensen & Christensen (1998) add a volume photon map to the two surface maps and estimate
the in-scattered radiance along camera rays by ray marching with a point query per step.
The beam radiance estimate of Jarosz, Zwicker & Jensen (2008, "The beam radiance estimate
for volumetric photon mapping", eq. 21 and 24) replaces the marching: each volume photon
i gets a radius r_i (the distance to its k-th nearest volume photon, itself included,
at most the lookup radius), and the radiance scattered towards a ray segment's origin
along the segment is the sum over the photons whose sphere the segment crosses,

    L_m(o, ω) ≈ Σ_i K_2(d_i / r_i) / r_i² · Tr(o, o + t_i ω) f_p(x_i, ω_i, -ω) Φ_i,

with t_i the distance of the photon's closest approach, d_i the distance there, K_2 a 2D
kernel normalised over the unit disc (``box``: 1/π), ω_i the photon's incoming direction
and Φ_i its scattered flux (the volume photons carry Φ σ_s Tr/p, tracing/photons.py, so
Σ Φ_i K / r_i² estimates the source term σ_s ∫ f_p L dω integrated across the beam; no
σ_s at the query). The estimate is consistent as photons grow in number and radii shrink.

Where it is used (photonmapper.py): on every camera segment, through delta chains (also
the delta chains of final-gather hits). A final-gather ray takes one free flight instead
(tracing/media.py ``walk_to_event``): where it collides before its hit, the point estimate
of the same spheres (:func:`point_radiance`, weight Tr/p) is the light scattered towards
the surface vertex; otherwise its hit adds the global map's estimate with the weight of the
way. A beam query per gather ray measured 20 times the cost (14 of 19 s at 64 x 64 on the
fog box). Surface vertices reached through a medium take the transmittance of the way
(exact in homogeneous media, ratio tracking in heterogeneous ones, tracing/media.py
``march``), their direct light emitter sampling through media.

Transmittance to a photon: exact exp(-σ_t t) in homogeneous media; in heterogeneous media
ratio tracking from the segment's origin to t_i per photon (Novák et al. 2014), an
unbiased estimate with its own random numbers (TEA hashed from the lane and the photon).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..estimators import _KERNEL_AREA, kernel_weight
from ..search.beams import BeamGrid
from ..search.grid import HashGrid
from ..tracing.media import free_flight, phase_context, sample_emitter_medium
from ..util import arange

#: Ratio-tracking steps (tentative collisions) towards one photon at most: a photon farther
#: gets the product so far, which overestimates Tr where the rest of the way is denser than
#: empty; 64 majorant mean free paths (a symbolic loop needs a bound on divergent lanes).
MAX_RATIO_STEPS = 64
#: Photons whose k-NN distance sizes the grid of the radius search.
PILOT_QUERIES = 4096
#: ... searched at r_max in a grid of cells PILOT_CELL · r_max: the map's cells of 2 r_max
#: made each query visit thousands of photons in a dense medium (scenes/glass-of-liquid.xml:
#: 0.63 s for 4 K queries, a third of the map's build). (Growing radii, estimators.knn_radius,
#: were faster still, but a second render then compiled a kernel, cause not found:
#: tests/test_media.py::test_photonmapper_compiles_no_kernel_in_a_second_render.)
PILOT_CELL = 0.25
#: The volume map's k-NN rounds (build_volume_map): the first search radius over the lower
#: quartile of the pilot's k-NN distances, the growth per round, and the cell edge of each
#: round's grid over its radius. A query visits the cells its ball touches: 8 cells of edge
#: 2r hold 64 r³ of photons, 27 of edge r 27 r³ (cells of r/2: 125 cells, and slower).
#: Measured 2026-12-24 (/tmp A/B, 250 K volume paths, the same radii): the pilot above and
#: cells of r instead of 2r built the map 2.02x (glass of liquid: 2.66 -> 1.32 s), 1.64x
#: (fog box: 7.62 -> 4.65 s) and 1.11x (volumetric caustic) faster than before.
VOLUME_KNN_FIRST = 1.5
VOLUME_KNN_GROWTH = 4.0
VOLUME_KNN_CELL = 1.0


@dataclass
class VolumeMap:
    """Volume photons (in grid order) with their radii, indexed for beam queries."""
    photons: object       # PhotonMap of the volume records
    beams: BeamGrid       # spheres (position, r_i)
    radius_median: float  # of the r_i (for reports)
    k: int                # photons per radius (volume_lookup_size)


def build_volume_map(pv, k: int, r_max: float) -> VolumeMap | None:
    """Radii r_i = distance to the k-th nearest volume photon (itself included), at most
    ``r_max``; photons with fewer than k within r_max get r_max."""
    if pv is None or len(pv) == 0:
        return None
    n = len(pv)
    kk = max(k, 1)
    # A pilot of up to PILOT_QUERIES photons gives the first search radius (1.5 x the lower
    # quartile of their k-NN distances; a bounding-box density misjudges photons that fill a
    # room and the unbounded fog outside it). The photons go into grid order once.
    grid = HashGrid(pv.position, 2.0 * r_max, table_size=n, index=False)
    pv = pv.in_grid_order(grid)
    step = max(1, n // PILOT_QUERIES)
    q = dr.gather(mi.Point3f, grid.points, arange(0, n, step))
    pilot = HashGrid(grid.points, PILOT_CELL * r_max, table_size=n)
    r_p, c_p = pilot.knn(q, kk, r_max)
    rp = np.where(np.asarray(c_p) >= kk, np.asarray(r_p), np.inf)
    del pilot
    r_med = float(np.median(np.minimum(rp, r_max)))
    # k-NN by growing search radii (x VOLUME_KNN_GROWTH per round up to r_max), each round
    # over the photons not yet done in a grid of cells VOLUME_KNN_CELL times its radius: a
    # search visits the photons of the cells its radius touches, so a radius far above the
    # local k-NN distance (r_max in a dense region) costs thousands of photons per query
    # (measured 36 s for 2e5 queries).
    r_search = min(r_max, VOLUME_KNN_FIRST * float(np.percentile(np.minimum(rp, r_max), 25)))
    r_cap = dr.opaque(mi.Float, r_max)   # (literals would compile kernels per render)
    r = r_cap + dr.zeros(mi.Float, n)
    found = dr.zeros(mi.Bool, n)
    todo = dr.arange(mi.UInt32, n)
    while dr.width(todo):
        g = HashGrid(grid.points, VOLUME_KNN_CELL * r_search, table_size=n)
        q = dr.gather(mi.Point3f, grid.points, todo)
        r_k, c_k = g.knn(q, kk, r_search)
        ok = c_k >= kk
        dr.scatter(r, r_k, todo, ok)
        dr.scatter(found, True, todo, ok)
        del g
        if r_search >= r_max:
            break
        todo = dr.gather(mi.UInt32, todo, dr.compress(~ok))
        r_search = min(r_max, VOLUME_KNN_GROWTH * r_search)
    r = dr.select(found, r, r_cap)
    # coincident photons: a tiny sphere, not a zero one
    r = dr.maximum(r, dr.opaque(mi.Float, 1e-6 * max(r_med, 1e-30)))
    dr.eval(r)
    beams = BeamGrid(grid.points, r)
    return VolumeMap(pv, beams, float(np.median(r.numpy())), k)


def _tea(a, b) -> mi.Float:
    return mi.sample_tea_float32(mi.UInt32(a), mi.UInt32(b), 4)


def _ratio_to(medium, o, d, t, key, channel, active) -> mi.Spectrum:
    """Ratio tracking along o + s d, s < t (nested in the beam loop: no evaluated state)."""
    def body(x, left, tr, k, loop):
        r = mi.Ray3f(x, d)
        r.maxt = left
        mei = medium.sample_interaction(r, _tea(key, k), channel, loop)
        hit = loop & mei.is_valid()
        tr = dr.select(hit, tr * mi.Spectrum(mei.sigma_n) /
                       dr.maximum(mi.Spectrum(mei.combined_extinction), 1e-30), tr)
        x = dr.select(hit, mei.p, x)
        left = dr.select(hit, left - mei.t, left)
        go = hit & (dr.max(tr, axis=0) > 0) & (k + 1 < MAX_RATIO_STEPS)
        return x, left, tr, k + 1, go

    one = mi.Spectrum(t * 0.0 + 1.0)   # not a literal (nested-loop state, DRJIT_NOTES.md)
    state = (mi.Point3f(o), mi.Float(t), one, mi.UInt32(key * 0), mi.Bool(active))
    _, _, tr, _, _ = dr.while_loop(state, lambda *s: s[-1], body, label="pmint beam ratio tracking")
    return tr


def beam_radiance(vmap: VolumeMap | None, o, d, t, medium, kernel: str, active,
                  limit=None, heterogeneous: bool = False, seed=None, channel=None,
                  min_depth: int = 1) -> mi.Spectrum:
    """The radiance scattered towards ``o`` along the segment o + s d, 0 <= s <= ``t``,
    travelling in ``medium`` (module docstring). ``limit``: only photons of at most that
    depth (mi.UInt32; None: all); ``min_depth`` 2 leaves out single scattering (depth-1
    photons: the caller samples the emitters for it, :func:`single_scattering`). ``seed``
    (mi.UInt32 per lane): the random numbers of heterogeneous media's ratio tracking."""
    n = dr.width(active) if dr.width(active) > 1 else dr.width(o)
    if vmap is None:
        return dr.zeros(mi.Spectrum, n)
    active = mi.Bool(active) & (medium != None)   # noqa: E711
    if limit is not None:
        active &= mi.UInt32(limit) >= 1 if not isinstance(limit, int) else (limit >= 1)
    mei = dr.zeros(mi.MediumInteraction3f, n)
    mei.p = mi.Point3f(o)
    mei.wi = -mi.Vector3f(d)
    mei.sh_frame = mi.Frame3f(mei.wi)
    mei.medium = medium
    mei.t = dr.zeros(mi.Float, n)
    _, _, sigma_t = medium.get_scattering_coefficients(mei, active)
    sigma_t = mi.Spectrum(sigma_t)
    homogeneous = medium.is_homogeneous() if heterogeneous else None
    phase = medium.phase_function()
    pctx = phase_context()
    pm = vmap.photons
    norm = 1.0 / (math.pi * _KERNEL_AREA[kernel])
    if channel is None:
        channel = dr.zeros(mi.UInt32, n)

    def fn(j, t_c, d2, r2, mask):
        ok = mask
        if limit is not None or min_depth > 1:
            depth = pm.gather_depth(j, mask)
            if limit is not None:
                ok &= depth <= limit
            if min_depth > 1:
                ok &= depth >= min_depth
        wi = pm.gather_wi(j, ok)
        f, _ = phase.eval_pdf(pctx, mei, wi, ok)
        tr = dr.exp(-sigma_t * t_c)
        if heterogeneous:
            het = ok & ~homogeneous
            tr_h = _ratio_to(medium, o, d, t_c, seed * 0x9E3779B1 + j, channel, het)
            tr = dr.select(het, tr_h, tr)
        w = kernel_weight(kernel, d2, r2) * norm / r2
        return dr.select(ok, tr * mi.Spectrum(f) * pm.gather_flux(j, ok) * w, 0.0)

    L, _ = vmap.beams.query(o, d, t, fn, mi.Spectrum(0.0), active)
    return dr.select(active & dr.all(dr.isfinite(L), axis=0), L, 0.0)


def point_radiance(vmap: VolumeMap | None, mei: mi.MediumInteraction3f, active,
                   limit=None) -> mi.Spectrum:
    """σ_s L_s(x, ω) at medium points ``mei`` (wi towards the viewer) from the same
    spheres as :func:`beam_radiance`: Σ over the spheres that contain x of
    f_p Φ_i K_3(d_i / r_i) / r_i³, with K_3 the 3D box kernel 3/(4π) (the kernel whose
    integral across a beam is the beam estimate's disc). Used at the free-flight
    collisions of final-gather rays (one sample along the ray each: the gather averages
    many rays, and a beam query costs ~20 point queries)."""
    n = dr.width(active) if dr.width(active) > 1 else dr.width(mei.p)
    if vmap is None:
        return dr.zeros(mi.Spectrum, n)
    active = mi.Bool(active)
    if limit is not None:
        active &= mi.UInt32(limit) >= 1
    phase = mei.medium.phase_function()
    pctx = phase_context()
    pm = vmap.photons
    norm = 3.0 / (4.0 * math.pi)

    def fn(j, d2, r2, mask):
        ok = mask
        if limit is not None:
            ok &= pm.gather_depth(j, mask) <= limit
        f, _ = phase.eval_pdf(pctx, mei, pm.gather_wi(j, ok), ok)
        return dr.select(ok, mi.Spectrum(f) * pm.gather_flux(j, ok) * norm / (r2 * dr.sqrt(r2)),
                         0.0)

    L, _ = vmap.beams.point_query(mei.p, fn, mi.Spectrum(0.0), active)
    return dr.select(active & dr.all(dr.isfinite(L), axis=0), L, 0.0)


def single_scattering(scene, o, d, t, medium, active, pcg, channel, media, null) -> mi.Spectrum:
    """Single scattering along the segment o + s d, s < ``t``, by emitter sampling: one
    free-flight distance (weight Tr/p, tracing/media.py), then next event estimation
    through media at the collision, σ_s f_p L_e Tr / p_e (volpath's estimator of the
    camera -> medium -> light paths); unbiased, and it reaches media that the photons do
    not (a sensor's medium that no emitter's light enters, as Mitsuba's media allow)."""
    active = mi.Bool(active) & (medium != None)   # noqa: E711
    ray = mi.Ray3f(o, d)
    mei, sc, w = free_flight(medium, ray, t, pcg, channel, active, media.heterogeneous)
    ok = active & sc
    n = dr.width(ok)
    si0 = dr.zeros(mi.SurfaceInteraction3f, n)
    ds, em_w = sample_emitter_medium(scene, mei, si0, False, medium,
                                     mi.Point2f(pcg.next_float32(), pcg.next_float32()), pcg,
                                     channel, ok, media, null)
    phase = mei.medium.phase_function()
    f, _ = phase.eval_pdf(phase_context(), mei, ds.d, ok & (ds.pdf > 0))
    L = dr.select(ok & (ds.pdf > 0), w * mi.Spectrum(mei.sigma_s) * mi.Spectrum(f) * em_w, 0.0)
    return dr.select(dr.all(dr.isfinite(L), axis=0), L, 0.0)
