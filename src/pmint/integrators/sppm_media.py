"""SPPM and PPM in participating media (issue 13): volume visible points.

The camera walk (``sppm.trace_visible_points``, whose media branch this module's estimator
relies on) and the photon tracer sample free flights with tracing/media.py.
The estimator chosen (one of the two the issue allows): camera paths sample free flights in
media (tracing/media.py), and a path whose flight ends in a real collision before its next
surface makes its visible point there, in the medium, as a diffuse surface would. At such a
point x with throughput β (the free flight's Tr/p, without σ_s) the radiance scattered
towards the camera, σ_s(x) L_s(x, ω), is estimated from the volume photons within a ball
of radius R (Jensen & Christensen 1998, "Efficient simulation of light transport in scenes
with participating media using photon maps", eq. 13 times σ_s; the photons carry the
scattered flux Φ σ_s Tr/p, tracing/photons.py)

    σ_s L_s(x, ω) ≈ Σ_p f_p(x, ω, ω_p) Φ_p / ((4/3) π R³),

which stays finite for any σ_t (σ_s/σ_t ≤ 1 enters the photons, 1/σ_t the camera weight).
A pixel accumulates Φ_v = β Σ_p f_p Φ_p and M_v photons per iteration, in statistics of
its own beside the surface ones (a pixel's visible point lies on a surface in some
iterations and in a medium in others; each kind's statistics see only their own photons,
and both divide by every iteration, so their sum estimates the pixel). The radius of a 3D
kernel shrinks as in Knaus & Zwicker 2011 (section 4.3, d = 3): per pixel,

    N ← N + αM,  R ← R ((N + αM)/(N + M))^(1/3),  τ ← (τ + Φ)(N + αM)/(N + M),

(Hachisuka & Jensen's rule with the volume ratio R_new³/R_old³ in place of the area
ratio), and in the global mode r_i³ = r_1³ ∏_{k<i} (k + α)/(k + 1), i.e. r_i ∝ i^((α-1)/3).
tests/test_media.py checks that the error falls with the iterations.

Direct light at a volume visible point (``direct=emitter``) is emitter sampling through
the media (transmittance) with phase-function sampling, power-heuristic MIS (volpath's
next event estimation); volume photons of depth 1 are then left out, as surface ones are.
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

from ..estimators import knn_radius, smooth_context
from ..tracing.media import (after_surface, phase_context, sample_emitter_medium,
                             spawn_from_medium, walk_to_event)
from ..tracing.rays import spawn_ray
from ..tracing.transport import sample_lobes
from ..util import arange
from .common import RNG, mis_power

#: Automatic initial radius of the volume kernel: a ball that holds this many of one
#: iteration's volume photons around a typical volume photon (median over the pilot's).
AUTO_VOLUME_PHOTONS = 16
#: Photon paths of the pilot pass that sizes it (fixed seed: the radius depends on the
#: scene and the parameters only, so independent global-mode runs agree on it).
PILOT_PATHS = 1 << 16
PILOT_SEED = 0x3D1F
PILOT_QUERIES = 4096


def auto_volume_radius(scene: mi.Scene, photon_count: int, cap: float, max_depth: int = -1,
                       rr_depth: int = 1, powers=None, null=None, media=None) -> float:
    """The initial radius of the volume kernel when ``volume_radius`` is 0.

    A pilot pass of min(N, PILOT_PATHS) photon paths (fixed seed) and the median, over up
    to PILOT_QUERIES of its volume photons, of the distance r_p to their
    K = AUTO_VOLUME_PHOTONS-th nearest neighbour; the density of a pass of N paths is
    N / n_pilot times the pilot's, so r_0 = median r_p · (n_pilot / N)^(1/3). The ball then
    holds about K photons where the volume photons are typical: small in a dense medium,
    whose camera collisions lie within a mean free path of its boundary, where a ball
    reaching outside the medium finds fewer photons (a bias the radius controls: measured
    -5 to -8 % on the milky cube of scenes/glass-of-liquid.xml with the bounding-box rule
    used before, (16 V / ((4/3) π N))^(1/3)). That rule is the fallback when the pilot
    stores fewer than 4 K volume photons; at most ``cap`` either way.
    """
    from ..tracing.photons import trace_photons
    bb = scene.bbox()
    ext = [max(float(bb.max[i] - bb.min[i]), 1e-6) for i in range(3)]
    v = ext[0] * ext[1] * ext[2]
    fallback = min(cap, (AUTO_VOLUME_PHOTONS * v / (4.0 / 3.0 * math.pi * photon_count))
                   ** (1.0 / 3.0))
    n = min(int(photon_count), PILOT_PATHS)
    pm = trace_photons(scene, n, seed=PILOT_SEED, max_depth=max_depth, rr_depth=rr_depth,
                       powers=powers, name="photon_count", null=null, media=media)
    pv = pm.volume
    k = AUTO_VOLUME_PHOTONS
    if pv is None or len(pv) < 4 * k:
        return fallback
    from ..search.grid import HashGrid
    grid = HashGrid(pv.position, fallback, active=None)
    step = max(1, len(pv) // PILOT_QUERIES)
    q = dr.gather(mi.Point3f, pv.position, arange(0, len(pv), step))
    # k + 1: the query is a photon itself. 2x first, then 4x and 8x for the lanes that did
    # not find k + 1 (the same exact k-NN): a pass visits every photon within its radius,
    # and one pass at 8x took 1.75 s for 4 K queries where the photons are sparser than the
    # bounding box suggests (support matrix, sensor medium; 0.47 s in three passes).
    r_k, found = knn_radius(grid, q, k + 1, 8.0 * fallback, r_guess=2.0 * fallback, growth=2.0)
    import numpy as np
    r = np.array(r_k)[np.array(found)]
    if len(r) == 0:
        return fallback
    return float(min(cap, np.median(r) * (n / float(photon_count)) ** (1.0 / 3.0)))


def _interaction(vp) -> mi.Interaction3f:
    """The visible point as a plain interaction (surface or medium, per lane)."""
    it = dr.zeros(mi.Interaction3f, dr.width(vp.found))
    it.p = dr.select(vp.volume, vp.mei.p, vp.si.p)
    it.n = dr.select(vp.volume, mi.Normal3f(0.0), vp.si.n)
    it.t = dr.select(vp.volume, vp.mei.t, vp.si.t)
    it.time = vp.si.time
    return it


def direct_media(scene, vp, seed: int, max_depth: int, null: bool, media) -> mi.Spectrum:
    """β · (direct light) at surface and volume visible points through media: one emitter
    sample (with transmittance) and one BSDF or phase sample, power heuristic."""
    n = dr.width(vp.found)
    active = mi.Bool(vp.found)
    if max_depth != -1:
        active &= vp.depth + 1 <= dr.opaque(mi.UInt32, max_depth)
    surf = active & ~vp.volume
    vol = active & vp.volume
    si, mei = vp.si, vp.mei
    bsdf = si.bsdf()
    phase = mei.medium.phase_function()
    ctx, pctx = smooth_context(), phase_context()
    rng = RNG(n, seed)
    it = _interaction(vp)
    # ---------------------- Emitter sampling ----------------------
    ds, em_w = sample_emitter_medium(scene, it, si, surf, vp.medium, rng.next_2d(), rng.pcg,
                                     vp.channel, active, media, null)
    ok = active & (ds.pdf > 0)
    f_s, pdf_s = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), ok & surf)
    f_v, pdf_v = phase.eval_pdf(pctx, mei, ds.d, ok & vol)
    f = dr.select(vol, mi.Spectrum(f_v), f_s)
    pdf_b = dr.select(vol, pdf_v, pdf_s)
    mis = dr.select(ds.delta, 1.0, mis_power(1, ds.pdf, 1, pdf_b))
    L = dr.select(ok, f * em_w * mis, 0.0)
    # ---------------------- BSDF or phase-function sampling ----------------------
    bs, w_s = sample_lobes(bsdf, ctx, si, rng.next_1d(), rng.next_2d(), surf, null)
    wo_s = si.to_world(bs.wo)
    wo_v, w_v, pdf_pv = phase.sample(pctx, mei, rng.next_1d(), rng.next_2d(), vol)
    wo = dr.select(vol, wo_v, wo_s)
    w = dr.select(vol, mi.Spectrum(w_v), w_s)
    pdf_dir = dr.select(vol, pdf_pv, bs.pdf)
    ok = active & (pdf_dir > 0) & (dr.max(w, axis=0) > 0)
    ray = mi.Ray3f(spawn_ray(si, wo))
    ray_v = spawn_from_medium(mei, wo)
    ray = dr.select(vol, ray_v, ray)
    medium = dr.select(vol, vp.medium, after_surface(si, wo, vp.medium))
    ev = walk_to_event(scene, ray, medium, rng.pcg, vp.channel, ok, media, null)
    reach = ok & ~ev.scattered
    y = ev.si
    ds_y = mi.DirectionSample3f(scene, y, it)
    pdf_e = scene.pdf_emitter_direction(it, ds_y, reach)
    Le = y.emitter(scene).eval(y, reach)
    L += dr.select(reach, w * ev.weight * Le * mis_power(1, pdf_dir, 1, pdf_e), 0.0)
    # At a medium point the scattering coefficient (the volume points' β leaves it out).
    L = vp.beta * dr.select(vp.volume, mi.Spectrum(mei.sigma_s), 1.0) * L
    return dr.select(dr.all(dr.isfinite(L), axis=0), L, 0.0)


def gather_volume(photons, grid, vp, radius, max_depth: int):
    """(Φ_v, M_v) at the volume visible points: β Σ f_p(ω, ω_p) Φ_p over the volume photons
    within ``radius`` (per pixel or one opaque value), M_v their number; depth as for
    surfaces (d_c + d ≤ max_depth)."""
    n = dr.width(vp.found)
    if grid is None or grid.n_points == 0:
        return dr.zeros(mi.Spectrum, n), dr.zeros(mi.Float, n)
    mei = vp.mei
    q = vp.found & vp.volume
    phase = mei.medium.phase_function()
    pctx = phase_context()
    limit = None if max_depth == -1 else dr.opaque(mi.UInt32, max_depth) - vp.depth

    def contribution(j, d2, mask):
        ok = mask
        if limit is not None:
            ok &= photons.gather_depth(j, mask) <= limit
        wi = photons.gather_wi(j, ok)
        f, _ = phase.eval_pdf(pctx, mei, wi, ok)
        value = dr.select(ok, mi.Spectrum(f) * photons.gather_flux(j, ok), 0.0)
        return value, dr.select(ok, 1.0, 0.0)

    (phi, M), _ = grid.range_query(mei.p, radius, contribution,
                                   (mi.Spectrum(0.0), mi.Float(0.0)), q)
    return vp.beta * phi, M
