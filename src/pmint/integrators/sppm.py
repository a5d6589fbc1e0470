"""Progressive photon mapping: SPPM, PPM and the global-radius variant.

Photon mapping is biased; progressive photon mapping makes it consistent: "in each
iteration reduce the photon search radius such that total bias and total variance go
to zero" (seed document, "Progressive photon mapping"). One core serves three
algorithms, chosen by two switches:

    sppm, radius_mode=per_pixel   Hachisuka & Jensen 2009 (stochastic PPM): a new camera
                                  pass every iteration, per-pixel statistics N, R, τ
    ppm,  radius_mode=per_pixel   Hachisuka et al. 2008: the same statistics for visible
                                  points of one fixed eye pass
    either, radius_mode=global    Knaus & Zwicker 2011: one radius per iteration from a
                                  schedule, iterations independent, image = their average

Each iteration (the stage names of the papers):

1. Generate visible points: one camera ray per pixel, followed through delta lobes
   (up to ``max_specular_depth``) to the first vertex with a non-delta lobe. (With
   ``camera_samples`` K > 1, K rays per pixel estimate the emission and direct light, and
   the first one's vertex is the visible point: an extension, not in the papers.)
2. Direct illumination at the visible points (emitter sampling with BSDF-sampling MIS,
   plus emission seen through the delta chain), averaged over iterations. With
   ``direct=photons`` the photons carry direct light too.
3. Trace photons and accumulate, per visible point x with throughput β:
       Φ = β Σ_p f_r(x, ω_p, ω_o) Φ_p,  M = number of photons p within R of x
   (photons from the other side of the surface are skipped, as in the estimators, except
   where the BSDF has a glossy or diffuse transmission lobe).
4. Update pixel values from this pass's photons (per-pixel mode: the radius reduction and
   flux correction of Hachisuka et al. 2008, kept by H&J 2009; pbrt-v4's "update pixel
   values"):
       N ← N + αM,  R ← R sqrt((N + αM)/(N + M)),  τ ← (τ + Φ) R_new²/R_old²
   and the pixel is  L = L_direct / n + τ / (n π R²)  after n iterations (photon flux
   is already divided by the photon paths of one iteration).
   In global mode iteration i (1-based) uses r_i² = r_1² ∏_{k<i} (k + α')/(k + 1)
   (K&Z 2011's radius sequence) and contributes  x_i = L_direct,i + Φ_i / (π r_i²)  to
   self-contained sums (Σx, Σx², count) that runs on other processes can merge.

Paths are partitioned so that nothing is counted twice: camera→S*→emitter by the camera
pass; camera→S*→x→emitter by emitter sampling (``direct=emitter``; photons of depth 1 are
then left out) or by photons; everything longer by photons.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..estimators import delta_context, photon_term, smooth_context
from ..params import Params
from ..partial import Partial, merge_partials  # noqa: F401 (pmint.integrators.sppm.Partial)
from ..scene_info import check_radius_precision, scene_features
from ..search.grid import SCAN_HEAVY, HashGrid
from ..support import check_scene
from ..tracing import photons as _photons
from ..tracing.emission import emitter_powers
from ..tracing.chains import delta_flags, pick_lobe, walk_delta_chain
from ..tracing.photons import PhotonMap, trace_photons
from ..tracing.rays import sample_emitter_visible, spawn_ray
from ..tracing.media import sample_channel, scene_media, sensor_medium, walk_to_event
from ..tracing.transport import intersect, sample_lobes, scene_lobes
from .common import (RNG, Film, add_at, begin_render, iteration_count, mis_power, plain_seed,
                     seed_hash, while_active)
from .sppm_media import auto_volume_radius, direct_media, gather_volume

log = logging.getLogger("pmint")

RADIUS_MODES = ("per_pixel", "global")
DIRECT_MODES = ("emitter", "photons")
#: Automatic initial radius: a disk holding this many photon paths' records per iteration
#: where photons land uniformly on the non-delta surfaces (see ``auto_radius``).
AUTO_RADIUS_PATHS = 16.0
#: ... but at most this fraction of the scene's bounding-sphere radius.
AUTO_RADIUS_MAX = 0.05

# Seed keys of the random streams of one iteration (seed_hash(seed, iteration, key)).
_KEY_PHOTONS, _KEY_DIRECT = 0x9407, 0xD1EC


def auto_radius(scene: mi.Scene, photon_count: int) -> float:
    """Initial radius when ``initial_radius`` is 0, from the scene size and photon count.

    r_0 = sqrt(K A / (π N)) with A the area of the shapes with a non-delta BSDF, N the photon
    paths of one iteration and K = AUTO_RADIUS_PATHS: a disk of radius r_0 receives about K
    first photon hits per iteration where the photons are spread evenly (more with the
    bounces), capped at AUTO_RADIUS_MAX times the bounding-sphere radius. It depends on
    the scene and the parameters only, so independent runs of the global mode agree on it.
    """
    feat = scene_features(scene)
    cap = AUTO_RADIUS_MAX * feat.radius
    if feat.smooth_area <= 0:
        return cap
    return min(cap, math.sqrt(AUTO_RADIUS_PATHS * feat.smooth_area / (math.pi * photon_count)))


def global_radius(r1: float, alpha: float, iteration: int, dim: int = 2) -> float:
    """Knaus & Zwicker's radius of iteration ``iteration`` (1-based) for a kernel of
    dimension ``dim`` (2: surfaces; 3: media, their section 4.3):

        r_i^d = r_1^d ∏_{k=1}^{i-1} (k + α)/(k + 1) = r_1^d Γ(i + α) / (Γ(1 + α) Γ(i + 1))
    """
    lg = math.lgamma(iteration + alpha) - math.lgamma(1.0 + alpha) - math.lgamma(iteration + 1.0)
    return r1 * math.exp(lg / dim)


# ---------------------------------------------------------------------- photon pass

def trace_photon_pass(scene, n_paths: int, seed: int, max_depth: int, rr_depth: int,
                      powers, null: bool | None = None, media=None) -> PhotonMap:
    """One iteration's photons (:func:`pmint.tracing.photons.trace_photons`)."""
    return trace_photons(scene, n_paths, seed=seed, max_depth=max_depth, rr_depth=rr_depth,
                         powers=powers, name="photon_count", null=null, media=media)


# ---------------------------------------------------------------------- visible points

@dataclass
class VisiblePoints:
    """Per pixel: the first non-delta camera vertex of one camera pass."""
    si: mi.SurfaceInteraction3f   # the vertex (valid where ``found``)
    beta: mi.Spectrum             # camera throughput up to it (includes the sensor weight)
    found: mi.Bool                # the pixel's path reached a non-delta vertex
    depth: mi.UInt32              # path segments from the camera to it (1: seen directly)
    emitted: mi.Spectrum          # emission seen along the delta chain (camera→S*→emitter)
    # Scenes with media only (sppm_media.py), else None:
    volume: object = None         # mi.Bool: the point is a medium collision (``mei``)
    mei: object = None            # mi.MediumInteraction3f of volume points
    medium: object = None         # mi.MediumPtr: the medium at the point (surface: the ray's side)
    channel: object = None        # mi.UInt32: the colour channel of the path's free flights

    def take(self, idx) -> VisiblePoints:
        g = lambda x: None if x is None else dr.gather(type(x), x, idx)
        return VisiblePoints(g(self.si), g(self.beta), g(self.found), g(self.depth),
                             g(self.emitted), g(self.volume), g(self.mei), g(self.medium),
                             g(self.channel))

    @property
    def on_surface(self) -> mi.Bool:
        """Found, and on a surface (not a volume point)."""
        return self.found if self.volume is None else self.found & ~self.volume


def trace_visible_points(scene, film: Film, seed: int, pass_index: int, max_depth: int,
                         max_specular_depth: int, hide_emitters: bool,
                         spp: int = 1, null: bool | None = None, media=None,
                         symbolic: bool = True) -> VisiblePoints:
    """``spp`` camera rays per pixel (pixel-major lanes), followed through delta lobes to a
    non-delta vertex (:func:`pmint.tracing.chains.walk_delta_chain`, ``pick``).

    A vertex with both lobes (e.g. ``plastic``) becomes the visible point or is passed
    through its delta lobe with probability 1/2 each (weight 2): SPPM keeps one visible
    point per pixel and iteration. ``media`` (static; a present SceneMedia, see
    sppm_media.py): the rays start in the sensor's medium and sample a free flight on every
    segment (tracing/media.py); a real collision makes a volume visible point
    (``vp.volume``), with the flight's weight Tr/p in β. Without media the kernels are
    those of a scene that never had any. ``symbolic`` (scenes without null components or
    media): the walk as one symbolic loop (:func:`_visible_points_loop`); False: the
    wavefront walk, one kernel per bounce, that the other scenes take.
    """
    if null is None:   # static: null components are stepped over, not vertices
        null = scene_lobes(scene).null
    _, ray, beta, _ = film.camera_rays(seed, pass_index, spp)
    n = film.n_pixels * spp
    rng = RNG(n, seed_hash(seed, pass_index, 0x5A))
    # The walk's depth d reaches its vertex with d + 1 segments: no deeper than max_depth.
    walk_depth = max_specular_depth if max_depth == -1 else \
        min(max_specular_depth, max_depth - 1)
    if symbolic and not null and not media:
        return _visible_points_loop(scene, ray, beta, rng, walk_depth, hide_emitters)
    vp = VisiblePoints(dr.zeros(mi.SurfaceInteraction3f, n), dr.zeros(mi.Spectrum, n),
                       dr.zeros(mi.Bool, n), dr.zeros(mi.UInt32, n), dr.zeros(mi.Spectrum, n))
    # Opaque: every bounce after the first runs the same kernel, however deep a pass goes.
    segments = lambda depth: dr.opaque(mi.UInt32, depth + 1)

    def on_hit(depth, si, beta, lanes, active):
        # Emission seen through the delta chain (camera→S*→emitter).
        if depth > 0 or not hide_emitters:
            add_at(vp.emitted, dr.select(active, beta * si.emitter(scene).eval(si, active), 0.0),
                   lanes)

    def on_smooth(depth, si, beta, lanes, medium, stop):
        # The visible point (the whole wavefront: ``stop`` says which lanes store one).
        fields = [(vp.si, si), (vp.beta, beta), (vp.found, mi.Bool(True)),
                  (vp.depth, segments(depth))]
        if media:
            fields.append((vp.medium, medium))
        for target, value in fields:
            dr.scatter(target, value, lanes, stop)
        # Now, in a kernel of its own: left lazy, the last bounce's stores would fuse with
        # whatever comes next, a kernel that depends on where the walk ended.
        dr.eval(*(target for target, _ in fields))

    segment = None
    channel = None
    if media:
        channel = sample_channel(rng.next_1d(), media.spectral)
        vp.volume, vp.channel = dr.zeros(mi.Bool, n), channel
        vp.mei, vp.medium = dr.zeros(mi.MediumInteraction3f, n), dr.zeros(mi.MediumPtr, n)

        def segment(depth, ray, medium, beta, lanes, rng, channel, active):
            ev = walk_to_event(scene, ray, medium, rng.pcg, channel, active, media, null)
            beta = dr.select(active, beta * ev.weight, beta)
            # A real collision: a volume visible point (σ_s: in the photons / direct_media).
            vol = active & ev.scattered
            for target, value in ((vp.mei, ev.mei), (vp.beta, beta), (vp.found, mi.Bool(True)),
                                  (vp.volume, mi.Bool(True)), (vp.depth, segments(depth)),
                                  (vp.medium, ev.medium)):
                dr.scatter(target, value, lanes, vol)
            return ev.si, beta, ev.medium, active & ~ev.scattered

    walk_delta_chain(scene, ray, beta, dr.arange(mi.UInt32, n), rng, walk_depth,
                     on_hit=on_hit, on_smooth=on_smooth, pick=True, compact_lanes=False,
                     null=null, media=media,
                     medium=sensor_medium(film.sensor, n) if media else None,
                     channel=channel, segment=segment)
    # Opaque: where no lane stored a point the zeros would stay literals, and kernels that
    # read them (the photon gather's loop) would be traced for constants.
    dr.make_opaque(vp.si, vp.beta, vp.found, vp.depth, vp.emitted)
    if media:
        dr.make_opaque(vp.volume, vp.mei, vp.medium)
    return vp


def _visible_points_loop(scene, ray, beta, rng, walk_depth: int,
                         hide_emitters: bool) -> VisiblePoints:
    """:func:`trace_visible_points` in scenes without null components or media: the same walk
    (delta lobes followed, emission seen along them added, the ``pick`` at vertices with both
    lobes) as one symbolic loop, like Mitsuba's ``path``, instead of a kernel and a host
    round trip per bounce (221 launches and 35 ms at 256² on cornell-box-spheres). The loop
    keeps the ray that reaches each pixel's visible point and its preliminary intersection
    (``ray_intersect`` is ``ray_intersect_preliminary`` then ``compute_surface_interaction``):
    the interaction there is computed after the loop from both, the same bit for bit, without
    carrying a SurfaceInteraction through the loop or tracing the ray again (which took 14-18 %
    of the loop's kernel, 2026-12-24, pool and glass/chrome box)."""
    n = dr.width(beta)
    ctx = delta_context()
    walk_max = dr.opaque(mi.UInt32, walk_depth)
    hide = dr.opaque(mi.Bool, hide_emitters)

    def body(depth, active, ray, beta, found, v_depth, emitted, pcg, pi_vp):
        pi = scene.ray_intersect_preliminary(ray, False, active)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.All, active)
        seen = active & ((depth > 0) | ~hide)
        emitted[seen] += beta * si.emitter(scene).eval(si, seen)
        bsdf = si.bsdf(ray)
        smooth, delta = delta_flags(bsdf.flags(), active & si.is_valid(), False, None)
        stop, delta, w_pick = pick_lobe(smooth, delta, pcg.next_float32(active))
        delta &= depth < walk_max
        bs, w = bsdf.sample(ctx, si, pcg.next_float32(active),
                            mi.Point2f(pcg.next_float32(active), pcg.next_float32(active)), delta)
        beta_next = beta * w * w_pick
        alive = delta & (bs.pdf > 0) & (dr.max(beta_next, axis=0) > 0)
        found |= stop
        v_depth = dr.select(stop, depth + 1, v_depth)
        beta = dr.select(stop, beta * w_pick, dr.select(alive, beta_next, beta))
        ray = dr.select(alive, spawn_ray(si, si.to_world(bs.wo)), ray)
        pi_vp = dr.select(stop, pi, pi_vp)
        return depth + 1, alive, ray, beta, found, v_depth, emitted, pcg, pi_vp

    state = (dr.zeros(mi.UInt32, n), dr.full(mi.Bool, True, n), mi.Ray3f(ray), mi.Spectrum(beta),
             dr.zeros(mi.Bool, n), dr.zeros(mi.UInt32, n), dr.zeros(mi.Spectrum, n), rng.pcg,
             dr.zeros(mi.PreliminaryIntersection3f, n))
    _, _, ray, beta, found, v_depth, emitted, _, pi_vp = while_active(
        state, body, ("depth", "active", "ray", "beta", "found", "v_depth", "emitted", "pcg",
                      "pi_vp"), "pmint.sppm.visible_points")
    si = pi_vp.compute_surface_interaction(ray, mi.RayFlags.All, found)
    beta = dr.select(found, beta, 0.0)
    dr.eval(si, beta, found, v_depth, emitted)
    vp = VisiblePoints(si, beta, found, v_depth, emitted)
    dr.make_opaque(vp.si, vp.beta, vp.found, vp.depth, vp.emitted)
    return vp


def direct_at(scene, vp: VisiblePoints, seed: int, max_depth: int,
              null: bool | None = None) -> mi.Spectrum:
    """β · (direct light at the visible points): one emitter and one BSDF sample, power
    heuristic (as the photonmapper's direct term with one sample each)."""
    n = dr.width(vp.found)
    active = mi.Bool(vp.found)
    if max_depth != -1:
        active &= vp.depth + 1 <= dr.opaque(mi.UInt32, max_depth)
    si = vp.si
    bsdf = si.bsdf()
    ctx = smooth_context()
    rng = RNG(n, seed)
    if null is None:   # static: shadow and BSDF rays see through null components
        null = scene_lobes(scene).null
    # ---------------------- Emitter sampling ----------------------
    ds, em_w = sample_emitter_visible(scene, si, rng.next_2d(), active, null)
    ok = active & (ds.pdf > 0)
    f, pdf_b = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), ok)
    mis = dr.select(ds.delta, 1.0, mis_power(1, ds.pdf, 1, pdf_b))
    L = dr.select(ok, f * em_w * mis, 0.0)
    # ---------------------- BSDF sampling ----------------------
    bs, w = sample_lobes(bsdf, ctx, si, rng.next_1d(), rng.next_2d(), active, null)
    ok = active & (bs.pdf > 0) & (dr.max(w, axis=0) > 0)
    ray_y = spawn_ray(si, si.to_world(bs.wo))
    si_y, w = intersect(scene, ray_y, rng, ok, null, w)
    ds_y = mi.DirectionSample3f(scene, si_y, si)
    pdf_e = scene.pdf_emitter_direction(si, ds_y, ok)
    L += dr.select(ok, w * si_y.emitter(scene).eval(si_y, ok) * mis_power(1, bs.pdf, 1, pdf_e), 0.0)
    L = vp.beta * L
    # A visible point on an emitter's own surface samples that emitter at distance 0 (inf
    # pdf, 0·inf = NaN); one NaN would poison the pixel's running sum for good.
    return dr.select(dr.all(dr.isfinite(L), axis=0), L, 0.0)


def gather_photons(photons, grid: HashGrid | None, vp: VisiblePoints, radius,
                   max_depth: int, transmission: bool = False, lambertian: bool = False,
                   only_lambertian: bool = False):
    """(Φ, M) at the visible points: Φ = β Σ f_r Φ_p over the photons within ``radius``
    (per-pixel mi.Float or one opaque value), M their number.

    Like :func:`pmint.estimators.photon_radiance` (non-delta lobes, photons from the other
    side skipped) but unnormalised, counting only the photons used, and keeping paths
    within ``max_depth`` segments: a photon of depth d at a visible point d_c segments from
    the camera makes a path of d_c + d segments (Mitsuba's max_depth). ``transmission``:
    the scene has glossy or diffuse transmission lobes; ``lambertian``: its diffuse-only
    BSDFs are Lambertian; ``only_lambertian``: its BSDFs are Lambertian or delta-only (all
    three: estimators.photon_term).
    """
    n = dr.width(vp.found)
    if grid is None or grid.n_points == 0:
        return dr.zeros(mi.Spectrum, n), dr.zeros(mi.Float, n)
    si = vp.si
    limit = None if max_depth == -1 else dr.opaque(mi.UInt32, max_depth) - vp.depth
    term = photon_term(photons, si, si.bsdf(), limit, transmission, lambertian, only_lambertian)
    query = vp.on_surface

    def contribution(j, d2, mask, x, w):
        value, ok = term(j, mask, x, w)
        return value, dr.select(ok, 1.0, 0.0)

    # (word=True: a packed map's direction codes come with the positions, PhotonMap.pack)
    (phi, M), _ = grid.range_query(si.p, radius, contribution,
                                   (mi.Spectrum(0.0), mi.Float(0.0)), query, word=True,
                                   scan=SCAN_HEAVY)
    return vp.beta * phi, M


# ---------------------------------------------------------------------- per-pixel statistics

#: Per-pixel accumulators are float64: over 10^5 iterations float32 sums drift (a sum of
#: 2·10^4 equal addends ends 3e-5 off; τ's rescaling and R's shrinking, one rounding each per
#: iteration, drift alike), tests/test_sppm.py::test_accumulators_keep_precision.
Float64 = dr.float64_array_t(mi.Float)
Spectrum64 = dr.float64_array_t(mi.Spectrum)


@dataclass
class PixelState:
    """SPPM's per-pixel statistics (Hachisuka & Jensen 2009), carried across iterations
    (float64: see Float64 above). ``dim`` 2: a surface kernel (disc); 3: a volume kernel
    (ball, sppm_media.py), whose radius shrinks with the cube root of the same ratio."""
    N: object            # Float64, accumulated photon count (after the α reduction)
    R: object            # Float64, search radius (queries take it as float32: :attr:`radius`)
    tau: object          # Spectrum64, accumulated flux Σ β f_r Φ_p, rescaled with the radius
    direct: object       # Spectrum64, Σ over iterations of the direct light and chain emission
    dim: int = 2

    @staticmethod
    def new(n: int, radius: float, dim: int = 2) -> PixelState:
        s = PixelState(dr.zeros(Float64, n), dr.full(Float64, radius, n),
                       dr.zeros(Spectrum64, n), dr.zeros(Spectrum64, n), dim)
        s._opaque()
        return s

    @property
    def radius(self) -> mi.Float:
        """The search radius of the next photon pass (float32, as positions are)."""
        return mi.Float(self.R)

    def update(self, direct, phi, M, alpha: float) -> None:
        """The papers' rule, in this one place (pbrt-v4 updates the same way):

            N ← N + αM,  R ← R sqrt((N + αM)/(N + M)),  τ ← (τ + Φ)·R_new²/R_old²

        ``ratio`` = R_new²/R_old² ≤ 1 (1 where M = 0, then Φ = 0 too): R never grows. In 3D
        the ratio is R_new³/R_old³ (Knaus & Zwicker 2011, d = 3).
        """
        M = Float64(M)
        has = M > 0
        N_new = self.N + alpha * M
        ratio = dr.select(has, N_new / dr.maximum(self.N + M, 1e-300), 1.0)
        shrink = dr.sqrt(ratio) if self.dim == 2 else dr.cbrt(ratio)
        self.R = self.R * dr.minimum(shrink, 1.0)
        self.tau = (self.tau + Spectrum64(phi)) * ratio
        self.N = N_new
        self.direct = self.direct + Spectrum64(direct)
        self._opaque()

    def radiance(self, iterations: int) -> mi.Spectrum:
        """L = direct / n + τ / (n π R²) after n iterations (3D: τ / (n (4/3) π R³))."""
        n = dr.opaque(Float64, float(iterations))
        photon = self.tau / dr.maximum(n * kernel_measure(self.R, self.dim), 1e-300)
        return mi.Spectrum(self.direct / n + dr.select(self.R > 0, photon, 0.0))

    def _opaque(self):
        # Evaluated, non-literal state: the next iteration's kernels are the same.
        dr.make_opaque(self.N, self.R, self.tau, self.direct)


def kernel_measure(r, dim: int):
    """The disc's area π r² (dim 2) or the ball's volume (4/3) π r³ (dim 3)."""
    return dr.pi * dr.square(r) if dim == 2 else (4.0 / 3.0 * dr.pi) * r * dr.square(r)


# ---------------------------------------------------------------------- the integrators

class _ProgressivePhotonMapper(mi.SamplingIntegrator):
    #: True for PPM: the visible points of one fixed eye pass serve every iteration.
    FIXED_EYE_PASS = False
    NAME = "sppm"

    def __init__(self, props=None):
        props = mi.Properties() if props is None else props
        super().__init__(props)
        p = Params(props, self.NAME, legacy=True)   # + Mitsuba 0.6 names
        self.photon_count = p.int("photon_count", 250_000, 1)
        self.initial_radius = p.float("initial_radius", 0.0, 0.0)
        self.radius_mode = p.choice("radius_mode", "per_pixel", RADIUS_MODES)
        self.alpha = p.float("alpha", 2.0 / 3.0, 0.0, 1.0, min_open=True, max_open=True)
        self.global_alpha = p.float("global_alpha", 2.0 / 3.0, 0.0, 1.0, min_open=True, max_open=True)
        self.direct = p.choice("direct", "emitter", DIRECT_MODES)
        self.iterations = p.int("iterations", 0, 0, allow_infinite=True)
        self.timeout = p.float("timeout", -1.0)
        self.max_depth = p.int("max_depth", -1, 1, allow_infinite=True)
        self.rr_depth = p.int("rr_depth", 1, 1)
        self.max_specular_depth = p.int("max_specular_depth", 8, 0)
        self.camera_samples = p.int("camera_samples", 1, 1)
        self.hide_emitters = p.bool("hide_emitters", False)
        self.volume_radius = p.float("volume_radius", 0.0, 0.0)
        p.finish()
        wrong = {"per_pixel": "global_alpha", "global": "alpha"}[self.radius_mode]
        if wrong in props:
            raise p.error(wrong, f"does not apply to radius_mode='{self.radius_mode}' "
                          f"(alpha: per-pixel mode, Hachisuka & Jensen; global_alpha: "
                          f"global mode, Knaus & Zwicker)")
        if not (self.timeout == -1.0 or self.timeout > 0):
            raise p.error("timeout", f"must be > 0 seconds or -1 (none), got {self.timeout}")
        if self.FIXED_EYE_PASS and self.camera_samples != 1:
            raise p.error("camera_samples", "must be 1 for ppm (its eye pass is fixed)")
        if self.iterations == -1 and self.timeout <= 0:
            raise p.error("iterations", "-1 (unlimited) needs a timeout > 0")
        #: ``callback(iteration, snapshot, stats)`` after every iteration, if set:
        #: ``snapshot()`` returns the current image (mi.TensorXf); returning False stops.
        self.callback = None
        #: What the last render did (for users and tests).
        self.stats: dict = {}
        #: The last global-mode render's mergeable result.
        self.partial: Partial | None = None
        #: Per-pixel mode: the statistics N, R, τ of the current (or last) render.
        self.state: PixelState | None = None

    # ------------------------------------------------------------------ entry points
    def render(self, scene: mi.Scene, sensor=0, seed=0, spp: int = 0,
               develop: bool = True, evaluate: bool = True):
        sensor = begin_render(scene, sensor)
        n = iteration_count(self.iterations, sensor, spp)
        with dr.suspend_grad():
            film = Film(sensor)
            L = self._run(scene, film, plain_seed(seed), 0, n)
            return _develop(film, L)

    def render_partial(self, scene: mi.Scene, sensor=0, seed: int = 0,
                       first_iteration: int = 0, iterations: int | None = None) -> Partial:
        """Global mode: iterations ``first_iteration`` ... of ``seed`` as a mergeable
        :class:`Partial` (the radius follows the global iteration index). ``iterations``
        None: the integrator's ``iterations`` (then the sensor's spp)."""
        if self.radius_mode != "global":
            raise ValueError(f"{self.NAME}: render_partial() needs radius_mode='global'")
        if first_iteration < 0:
            raise ValueError(f"{self.NAME}: first_iteration must be >= 0, got {first_iteration}")
        sensor = begin_render(scene, sensor)
        n = iteration_count(self.iterations if iterations is None else iterations, sensor)
        with dr.suspend_grad():
            self._run(scene, Film(sensor), plain_seed(seed), int(first_iteration), n)
        return self.partial

    # ------------------------------------------------------------------ the loop
    def _run(self, scene, film: Film, seed: int, first: int, n_max: int | None):
        check_scene(scene, film.sensor, self.NAME)
        t0 = time.perf_counter()
        deadline = t0 + self.timeout if self.timeout > 0 else None
        per_pixel = self.radius_mode == "per_pixel"
        n_px = film.n_pixels
        feat = scene_features(scene)
        if not math.isfinite(feat.radius) and (not self.initial_radius or (
                scene_media(scene) and not self.volume_radius)):
            # No shape gives the scene a size (e.g. a light in an unbounded medium).
            raise ValueError(
                f"{self.NAME}: the scene has no shapes, so an automatic search radius has no "
                "scale: set 'initial_radius'" + (" and 'volume_radius'" if scene_media(scene)
                                                 else "") + " (scene units)")
        r0 = self.initial_radius or auto_radius(scene, self.photon_count)
        self._lobes = scene_lobes(scene)
        self._media = media = scene_media(scene)
        # A photon needs at least one segment from its visible point to the camera.
        photon_depth = -1 if self.max_depth == -1 else self.max_depth - 1
        trace = photon_depth != 0 and feat.n_emitters > 0 and (feat.has_smooth or bool(media))
        if feat.n_emitters == 0 or not (feat.has_smooth or media):
            log.info("%s: no photons traced (%s)", self.NAME, "the scene has no emitter"
                     if feat.n_emitters == 0 else "no non-delta BSDF: photons cannot be stored")
        # Estimated once per render (it samples every emitter), not once per photon pass.
        powers = emitter_powers(scene) if trace else None
        if trace and powers.distribution is None:
            log.warning("%s: the scene has no emitter with positive power; no photons traced",
                        self.NAME)
            trace = False
        rv0 = 0.0
        if media:
            rv0 = self.volume_radius or auto_volume_radius(
                scene, self.photon_count, AUTO_RADIUS_MAX * feat.radius, photon_depth,
                self.rr_depth, powers, self._lobes.null, media) if trace else \
                (self.volume_radius or AUTO_RADIUS_MAX * feat.radius)
        self.state = state = PixelState.new(n_px, r0) if per_pixel else None
        #: Per-pixel mode in media: the volume kernel's statistics (sppm_media.py).
        self.state_volume = state_v = PixelState.new(n_px, rv0, 3) if per_pixel and media \
            else None
        acc_sum = acc_sq = None
        if not per_pixel:
            # Global mode's per-pixel sums of the iterations' estimates and their squares
            # (float64; 48 B per pixel, so not allocated in the per-pixel mode).
            acc_sum, acc_sq = dr.zeros(Spectrum64, n_px), dr.zeros(Spectrum64, n_px)
            dr.make_opaque(acc_sum, acc_sq)   # not literals, or iteration 2 compiles anew
        self.partial = None
        fixed = (trace_visible_points(scene, film, seed, 0, self.max_depth,
                                      self.max_specular_depth, self.hide_emitters,
                                      null=self._lobes.null, media=media)
                 if self.FIXED_EYE_PASS else None)
        times, done, stopped_by, mean_r, mean_rv = [], 0, "iterations", r0, rv0
        # Radii below the float32 position precision: warned once, at the start or when the
        # shrinking radius gets there (the scene far from the origin, or a tiny radius).
        precision_warned = trace and check_radius_precision(feat, self.NAME, "initial radius", r0)
        self._table_size = {}   # per grid kind: fixed by the first pass (see _gather)
        counts = {"photons_stored": 0, "photons_dropped": 0, "paths_capped": 0}
        if media:
            counts["volume_photons_stored"] = 0

        def current():
            if per_pixel:
                L = state.radiance(done)
                if state_v is not None:   # (its direct sum stays 0: the surface state has it)
                    L += state_v.radiance(done)
                return L
            return mi.Spectrum(acc_sum / dr.opaque(Float64, float(max(done, 1))))

        while n_max is None or done < n_max:
            t_it = time.perf_counter()
            it = first + done                  # global iteration index (0-based)
            # ---------------------- Generate visible points ----------------------
            K = self.camera_samples
            vp = fixed if fixed is not None else trace_visible_points(
                scene, film, seed, it, self.max_depth, self.max_specular_depth,
                self.hide_emitters, K, self._lobes.null, media)
            # ---------------------- Direct illumination ----------------------
            direct = mi.Spectrum(vp.emitted)
            if self.direct == "emitter" and media:
                direct += direct_media(scene, vp, seed_hash(seed, it, _KEY_DIRECT),
                                       self.max_depth, self._lobes.null, media)
            elif self.direct == "emitter":
                direct += direct_at(scene, vp, seed_hash(seed, it, _KEY_DIRECT), self.max_depth,
                                    self._lobes.null)
            if K > 1:
                # The K samples' average for emission and direct light; the first sample's
                # visible point for the photons (one per pixel and iteration, as in SPPM).
                direct = dr.block_sum(direct, K) / K
                vp = vp.take(dr.arange(mi.UInt32, n_px) * K)
            # ---------------------- Trace photons and accumulate contributions ----------------------
            radius_v = None
            if per_pixel:
                radius = state.radius
                mean_r = _mean_radius(radius, vp.on_surface, mean_r)
                if media:
                    radius_v = state_v.radius
                    mean_rv = _mean_radius(radius_v, vp.found & vp.volume, mean_rv)
            else:
                mean_r = global_radius(r0, self.global_alpha, it + 1)
                radius = dr.opaque(mi.Float, mean_r)
                if media:
                    mean_rv = global_radius(rv0, self.global_alpha, it + 1, 3)
                    radius_v = dr.opaque(mi.Float, mean_rv)
            if trace and not precision_warned:
                precision_warned = check_radius_precision(
                    feat, self.NAME, f"mean radius at iteration {it + 1}", mean_r)
            zero = lambda: (dr.zeros(mi.Spectrum, n_px), dr.zeros(mi.Float, n_px))
            (phi, M), (phi_v, M_v) = zero(), zero()
            if trace:
                (phi, M), vol = self._photon_pass(
                    scene, powers, vp, radius, mean_r, seed_hash(seed, it, _KEY_PHOTONS),
                    photon_depth, counts, radius_v, mean_rv)
                if vol is not None:
                    phi_v, M_v = vol
            # ---------------------- Update pixel values from this pass's photons ----------------------
            if per_pixel:
                state.update(direct, phi, M, self.alpha)
                if media:
                    state_v.update(dr.zeros(mi.Spectrum, n_px), phi_v, M_v, self.alpha)
            else:
                x = direct + phi / (dr.pi * dr.square(radius))
                if media:
                    x += phi_v / kernel_measure(radius_v, 3)
                x = Spectrum64(x)
                acc_sum, acc_sq = acc_sum + x, acc_sq + dr.square(x)
                dr.make_opaque(acc_sum, acc_sq)
            done += 1
            # ---------------------- Progress ----------------------
            dr.sync_thread()
            now = time.perf_counter()
            times.append(now - t_it)
            self.stats = {
                "integrator": self.NAME, "radius_mode": self.radius_mode, "direct": self.direct,
                "iterations": done, "first_iteration": first, "seed": seed,
                "photon_paths": done * self.photon_count if trace else 0, **counts,
                "initial_radius": r0, "mean_radius": mean_r, "time_s": now - t0,
                **({"initial_volume_radius": rv0, "mean_volume_radius": mean_rv} if media else {}),
                "iteration_times_s": times, "stopped_by": stopped_by,
            }
            log.info("%s: iteration %d%s, %d photon paths, %.3f s (total %.2f s), mean radius %.4g",
                     self.NAME, done, "" if n_max is None else f"/{n_max}",
                     self.photon_count if trace else 0, times[-1], now - t0, mean_r)
            if self.callback is not None and \
                    self.callback(done, lambda: _develop(film, current()), self.stats) is False:
                stopped_by = "callback"
                break
            # Stop when the next iteration, as long as the slowest so far, would end past the
            # budget: the budget is then never exceeded by more than one iteration.
            if deadline is not None and now + max(times) > deadline:
                stopped_by = "timeout"
                break
        self.stats["stopped_by"] = stopped_by
        if counts["photons_dropped"] or counts["paths_capped"]:
            log.warning("%s: %d photon records with non-finite flux dropped, %d photon paths cut "
                        "at %d bounces", self.NAME, counts["photons_dropped"],
                        counts["paths_capped"], _photons.SAFETY_MAX_DEPTH)
        if not per_pixel:
            shape = (int(film.size[1]), int(film.size[0]), dr.size_v(mi.Spectrum))
            to_np = lambda a: np.array(a, dtype=np.float64).reshape(shape[2], -1).T.reshape(shape)
            self.partial = Partial(
                to_np(acc_sum), to_np(acc_sq), done, [(seed, first, done)],
                {"integrator": self.NAME, "photon_count": self.photon_count,
                 "initial_radius": r0, "global_alpha": self.global_alpha,
                 "direct": self.direct, "max_depth": self.max_depth, "rr_depth": self.rr_depth,
                 "max_specular_depth": self.max_specular_depth,
                 "camera_samples": self.camera_samples,
                 "hide_emitters": self.hide_emitters, "shape": shape,
                 **({"initial_volume_radius": rv0} if media else {})})
        return current()

    def _photon_pass(self, scene, powers, vp, radius, mean_r, seed, photon_depth, counts,
                     radius_v=None, mean_rv=0.0):
        """Trace one photon pass and gather it at the visible points: ((Φ, M), volume) with
        volume = (Φ_v, M_v) at the volume visible points in scenes with media, else None."""
        pm = trace_photon_pass(scene, self.photon_count, seed, photon_depth, self.rr_depth, powers,
                               self._lobes.null, self._media)
        counts["photons_dropped"] += pm.n_dropped
        counts["paths_capped"] += pm.n_capped
        vol = None
        if pm.volume is not None:
            vol = self._gather(pm.volume, vp, mean_rv, "volume", counts,
                               lambda p, g: gather_volume(p, g, vp, radius_v, self.max_depth))
        pm.volume = None
        surface = self._gather(pm, vp, mean_r, "surface", counts,
                               lambda p, g: gather_photons(p, g, vp, radius, self.max_depth,
                                                           self._lobes.smooth_transmission,
                                                           self._lobes.lambertian,
                                                           self._lobes.smooth_lambertian))
        return surface, vol

    def _gather(self, pm, vp, mean_r, kind: str, counts, gather):
        """(Φ, M) of one pass's photons ``pm`` (``kind`` "surface" or "volume": its own grid)
        by ``gather(photons, grid)``."""
        n = dr.width(vp.found)
        if len(pm) == 0:
            return dr.zeros(mi.Spectrum, n), dr.zeros(mi.Float, n)
        # Emitter sampling has the paths of the depth-1 photons already.
        keep = pm.depth > 1 if self.direct == "emitter" else None
        # The table size is fixed by the first pass. (Dr.Jit baked it into the grid's counting
        # kernel until that scatter-add took ReduceMode.Local; a size that follows each pass's
        # photon count still changes the build's radix passes at 2^12 and 2^24 slots.)
        if self._table_size.get(kind) is None:
            self._table_size[kind] = max(len(pm), 1024)
        # Cells of twice the mean radius: a query of a typical radius visits ~2x2x2 cells. The
        # pass's photons in grid order, the grid an index of 4-8 bytes per photon sharing
        # their positions (HashGrid index=False).
        grid = HashGrid(pm.position, 2.0 * mean_r, table_size=self._table_size[kind],
                        active=keep, index=False)
        pm = pm.in_grid_order(grid)
        if kind == "surface":
            pm = pm.pack(grid)    # (two packet reads per photon in the gather: PhotonMap.pack)
        counts["photons_stored" if kind == "surface" else "volume_photons_stored"] += grid.n_points
        phi, M = gather(pm, grid)
        dr.eval(phi, M)
        return phi, M

    def to_string(self):
        return (f"{type(self).__name__}[photon_count={self.photon_count}, "
                f"radius_mode={self.radius_mode}, direct={self.direct}]")


def _mean_radius(radius, mask, previous: float) -> float:
    """The mean of the per-pixel ``radius`` over ``mask`` (``previous`` where none)."""
    r_sum, k = dr.sum(dr.select(mask, radius, 0.0)), dr.count(mask)
    dr.eval(r_sum, k)
    return float(r_sum[0]) / int(k[0]) if int(k[0]) else previous


def _develop(film: Film, L) -> mi.TensorXf:
    """Per-pixel values through the film, with a box-filtered block whatever the film's
    filter: SPPM's estimates are per pixel already (DRJIT_NOTES)."""
    base = film.new_block()
    block = mi.ImageBlock(base.size(), base.offset(), base.channel_count(),
                          rfilter=mi.load_dict({"type": "box"}))
    w = int(film.size[0])
    idx = dr.arange(mi.UInt32, film.n_pixels)
    pos = mi.Vector2f(mi.Vector2u(idx % w, idx // w)) + mi.Vector2f(film.film.crop_offset())
    film.put(block, pos, L)
    return film.develop(block)


_DOC_PARAMS = r"""
    .. pluginparameters::

     * - photon_count
       - |int|
       - Photon paths traced per iteration. (Default: 250000)
     * - initial_radius
       - |float|
       - Initial photon search radius in scene units; 0 chooses it from the scene size:
         r = sqrt(16 A / (π photon_count)) with A the area of the non-delta surfaces (a disk
         that receives ~16 photon paths per iteration at the mean density), at most 0.05 x
         the scene's bounding-sphere radius. (Default: 0)
     * - radius_mode
       - |string|
       - ``per_pixel``: per-pixel statistics N, R, τ (Hachisuka & Jensen 2009);
         ``global``: one radius per iteration from Knaus & Zwicker's (2011) schedule,
         independent iterations averaged (mergeable across runs, with a variance
         estimate). (Default: per_pixel)
     * - alpha
       - |float|
       - Per-pixel mode only: Hachisuka & Jensen's α in (0, 1), the fraction of each
         iteration's photons kept in N (N ← N + αM). (Default: 2/3)
     * - global_alpha
       - |float|
       - Global mode only: Knaus & Zwicker's α in (0, 1) of the radius schedule
         r_{i+1}² = r_i² (i + α)/(i + 1), i.e. r_i² ∝ i^(α-1). (Default: 2/3)
     * - direct
       - |string|
       - Direct light at the visible points: ``emitter`` (one emitter and one BSDF sample
         per iteration, MIS, averaged over iterations) or ``photons`` (density estimation
         of the depth-1 photons too). (Default: emitter)
     * - iterations
       - |int|
       - Iterations (camera pass + photon pass each); 0 takes ``spp`` of ``mi.render``
         (or the sensor's sample count), -1 runs until ``timeout``. (Default: 0)
     * - timeout
       - |float|
       - Time budget in seconds (-1: none). No iteration is started that would end past
         it if it took as long as the slowest so far; at least one runs. (Default: -1)
     * - max_depth
       - |int|
       - Longest path in segments from the camera to the light, Mitsuba's meaning
         (1: emitters seen directly, 2: direct light); -1 is unlimited. (Default: -1)
     * - rr_depth
       - |int|
       - Photon depth at which Russian roulette starts (1: at every bounce, keeping
         photon flux even). (Default: 1)
     * - max_specular_depth
       - |int|
       - Delta bounces followed from the camera to find a visible point. (Default: 8)
     * - camera_samples
       - |int|
       - sppm only: camera samples per pixel and iteration for the emission seen along delta
         chains and for direct light; the photon estimate uses the first sample's visible
         point (one per pixel and iteration, as in the paper). Emitters seen directly or
         through mirrors and glass then anti-alias K times faster for little cost (the
         camera pass is small next to the photon pass); 1 is the paper's SPPM. (Default: 1)
     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. (Default: false)
     * - volume_radius
       - |float|
       - Scenes with participating media: initial radius of the volume kernel (a ball
         around visible points in a medium, sppm_media.py); 0 chooses it from a pilot
         photon pass (fixed seed): the radius that holds ~16 of one iteration's volume
         photons around a typical one, at most 0.05 x the bounding-sphere radius. It
         shrinks as r_i³ ∝ i^(α-1) (Knaus & Zwicker 2011, d = 3) in both radius modes.
         (Default: 0)

    Participating media (``homogeneous``, ``heterogeneous``; any phase function; media
    bounded by ``null`` or dielectric surfaces; the sensor inside a medium) are rendered
    with volume photons: camera paths sample free flights and make their visible point
    at a real collision in a medium, where the volume photons within the ball estimate the
    in-scattered light (integrators/sppm_media.py). A scene without media runs the same
    kernels as before.

    One iteration is one camera sample per pixel and one photon pass; the image is the
    per-pixel estimate developed with a box filter, whatever the film's filter. Progress:
    one INFO line per iteration on the ``pmint`` logger (silence it with
    ``logging.getLogger("pmint").setLevel(logging.WARNING)``), and :attr:`callback`
    (``callback(iteration, snapshot, stats)``, ``snapshot()`` giving the current image,
    False stops) for notebooks collecting error-against-time curves. :attr:`stats` says
    what the last render did; in global mode :attr:`partial` holds its mergeable result
    (:func:`merge_partials`, :meth:`render_partial` for a range of iterations).
"""


class SPPM(_ProgressivePhotonMapper):
    __doc__ = r"""
    .. _integrator-sppm:

    Stochastic progressive photon mapping (:monosp:`sppm`)
    ------------------------------------------------------

    Hachisuka & Jensen 2009: every iteration traces a new camera pass (so anti-aliasing,
    depth of field and glossy paths converge), stores a visible point per pixel at the
    first non-delta vertex, traces a photon pass and updates the pixel's N, R and τ.
""" + _DOC_PARAMS + r"""
    .. tabs::

        .. code-tab:: xml

            <integrator type="sppm">
                <integer name="photon_count" value="500000"/>
                <float name="timeout" value="60"/>
                <integer name="iterations" value="-1"/>
            </integrator>

        .. code-tab:: python

            {'type': 'sppm', 'photon_count': 500000, 'timeout': 60, 'iterations': -1}
    """
    FIXED_EYE_PASS = False
    NAME = "sppm"


class PPM(_ProgressivePhotonMapper):
    __doc__ = r"""
    .. _integrator-ppm:

    Progressive photon mapping (:monosp:`ppm`)
    ------------------------------------------

    Hachisuka et al. 2008: the core of :monosp:`sppm` with the visible points of one fixed
    eye pass (one sample per pixel, at a random position in it): each pixel converges to
    the radiance at that one point, so pixels do not anti-alias (what SPPM fixes). Direct
    light is still sampled anew every iteration. In participating media the same holds for
    the free flight: a pixel keeps the one collision its eye pass sampled, so image and
    region means are right but the per-pixel error does not fall with the iterations (use
    :monosp:`sppm` there).
""" + _DOC_PARAMS + r"""
    .. tabs::

        .. code-tab:: python

            {'type': 'ppm', 'photon_count': 200000}
    """
    FIXED_EYE_PASS = True
    NAME = "ppm"
