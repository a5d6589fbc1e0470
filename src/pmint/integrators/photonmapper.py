"""Jensen's two-pass photon mapping (seed document, "Phase 2: Rendering with photon maps").

Pass 1 traces a global map (L[S|D]*D) and a caustic map (L S+ D) with separate
photon budgets. Pass 2 is distributed ray tracing from the camera that splits
reflected radiance as the seed's table does, with f_r = f_r,D + f_r,S the
non-delta and delta lobes of the BSDF:

    f_r,S · L_i           recursion through delta lobes (up to max_specular_depth)
    f_r,D · L_i,direct    emitter sampling + BSDF sampling, power-heuristic MIS
    f_r,D · L_i,caustic   radiance estimate from the caustic map
    f_r,D · L_i,indirect  final gathering: BSDF-sampled rays whose hits use the
                          global map's radiance estimate (which holds direct light)
"""
from __future__ import annotations

import logging
import math

import drjit as dr
import mitsuba as mi

from ..estimators import (KERNELS, cached_radiance, delta_context, density_radius, knn_radiance,
                          precompute_irradiance, smooth_context)
from ..params import Params
from ..scene_info import check_radius_precision, scene_features
from ..search.grid import HashGrid
from ..support import check_scene
from ..tracing.media import (after_surface, march, sample_channel, sample_emitter_medium,
                             scene_media, sensor_medium, SceneMedia, walk_to_event)
from ..tracing.chains import (delta_chain_emission, delta_chain_stages, delta_flags,
                               walk_delta_chain)
from ..tracing.photons import trace_photons
from ..tracing.rays import sample_emitter_visible, spawn_ray
from ..tracing.transport import (has_null, has_smooth_transmission,
                                 intersect, sample_lobes, scene_lobes,
                                 SceneLobes)
from ..util import arange
from .common import (RNG, Film, accumulator, add_at, begin_render, compact, mis_power,
                     plain_seed, seed_hash)
from .photonmapper_media import (beam_radiance, build_volume_map, point_radiance,
                                 single_scattering)

log = logging.getLogger("pmint")

#: Lanes per batch of shading work (vertices x samples); bounds memory, keeps cores busy.
MAX_LANES = 1 << 22


def replicate(si, count: int, seed: int):
    """``count`` lanes per vertex (samples of one vertex run in one batch): (si, owner, rng)."""
    n = dr.width(si.p)
    owner = dr.arange(mi.UInt32, n * count) // count
    return dr.gather(mi.SurfaceInteraction3f, si, owner), owner, RNG(n * count, seed)


def average(values, owner, n: int, count: int):
    """Mean of each vertex's ``count`` sample values (inverse of :func:`replicate`).

    Non-finite samples count as zero: a vertex on an emitter's own surface samples that
    emitter at distance 0 (infinite pdf, 0·inf = NaN), and one NaN would poison the pixel.
    """
    values = dr.select(dr.all(dr.isfinite(values), axis=0), values, 0.0)
    out = accumulator(mi.Spectrum, n)
    add_at(out, values / count, owner)
    dr.eval(out)
    return out


class PhotonMapper(mi.SamplingIntegrator):
    r"""
    .. _integrator-photonmapper:

    Photon mapper (:monosp:`photonmapper`)
    --------------------------------------

    .. pluginparameters::

     * - global_photons
       - |int|
       - Photon paths traced for the global map (0: no global map). (Default: 250000)
     * - caustic_photons
       - |int|
       - Photon paths traced for the caustic map; only L S+ D records are kept
         (0: no caustic map). (Default: 250000)
     * - global_lookup_radius
       - |float|
       - Largest radius of a global-map lookup, relative to the radius of the
         scene's bounding sphere. (Default: 0.05)
     * - caustic_lookup_radius
       - |float|
       - Largest radius of a caustic-map lookup, relative like the above. (Default: 0.0125)
     * - lookup_size
       - |int|
       - Photons per global-map estimate (k nearest within the lookup radius);
         0 uses all photons within the radius. (Default: 120)
     * - caustic_lookup_size
       - |int|
       - Photons per caustic-map estimate; 0 as above. (Default: 120)
     * - volume_photons
       - |int|
       - Photon paths traced for the volume photon map in scenes with participating
         media (their records at real medium collisions; 0: no volume map, so light
         scattered in media is missing). Ignored without media. (Default: 250000)
     * - volume_lookup_size
       - |int|
       - k of the volume photons' radii: each volume photon's sphere reaches its k-th
         nearest volume photon, itself included (Jarosz et al. 2008). (Default: 16)
     * - volume_lookup_radius
       - |float|
       - Largest radius of a volume photon's sphere, relative like the above. (Default: 0.05)
     * - volume_direct
       - |string|
       - Single scattering along camera rays (light -> one medium scattering -> camera,
         also through delta chains): ``photons``: the beam estimate counts all volume
         photons (low noise, the kernel's bias); ``emitter``: one free-flight distance per
         segment and emitter sampling through media there (unbiased, noisier at equal time:
         measured 18-100x the beam estimate's variance of the fog box's image mean; the
         beam estimate then counts photons of two or more segments only). (Default: photons)
     * - min_photons
       - |int|
       - Estimates that find fewer photons than this are zero (seed: 5). (Default: 5)
     * - kernel
       - |string|
       - Density-estimation kernel: ``box``, ``cone`` or ``epanechnikov``. (Default: box)
     * - direct_samples
       - |int|
       - Emitter samples for direct illumination per camera vertex. (Default: 1)
     * - glossy_samples
       - |int|
       - BSDF samples per camera vertex: final-gather rays, which also serve as the
         BSDF-sampling technique of direct illumination. (Default: 2)
     * - final_gather
       - |bool|
       - When false, show the global map's estimate at the first non-delta vertex
         instead of gathering (fast preview; it shows why final gathering exists). (Default: true)
     * - gather_lookup
       - |string|
       - Global-map lookups of final-gather rays. ``precomputed``: irradiance estimated
         once at every 4th photon (Christensen 1999; Jensen 2001, §7.3), a gather ray
         averages the few values near its hit and multiplies by the diffuse albedo there;
         exact for Lambertian surfaces, so hits on BSDFs with glossy lobes (and hits with
         no cached point near) use ``radius``. Where photons crowd more than 8x the mean
         density, a cache point reads a hash-chosen 1 in 4^j of them, weighted back (same
         expectation; estimators.dense_levels). ``radius``: the fixed radius that holds
         ``lookup_size``/4 photons at the scene's mean photon density (capped by the lookup
         radius; one grid pass; half the k-NN radius, so half its blur at edges, the
         gather averaging the noise). Camera vertices always use the k nearest.
         (Default: precomputed)
     * - max_depth
       - |int|
       - Longest path in segments from the camera to the light, as in Mitsuba's
         ``path`` (2: direct light only); -1 is unlimited (Russian roulette ends photon
         paths, with a reported safety cap of 1024). A limit makes every estimate count
         only photons short enough: the irradiance cache then also holds, per cache point,
         E of the photons of at most m segments for each limit m a final-gather lookup
         asks for (``cache_limits``: up to ``max_depth`` - 2, one accumulator each in its
         precomputation), and each shaded vertex carries its own limit (the camera
         pass's symbolic loops mix walk depths in one shading batch). Where no stored
         photon is that long (at most ``max_depth`` - 2 ``max_specular_depth`` - 2
         segments: 46 at 64, which the project's scenes set), the limit leaves no path
         out and the render is the unlimited one (:attr:`stats` ``left_out``). (Default: -1)
     * - rr_depth
       - |int|
       - Depth at which photon Russian roulette starts; 1 applies the seed's rule
         q = min(1, max Φ_new / max Φ) at every bounce, keeping photon flux even. (Default: 1)
     * - max_specular_depth
       - |int|
       - Delta bounces followed from the camera and by final-gather rays. (Default: 8)
     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. (Default: false)
     * - emission_samples
       - |int|
       - Camera rays per camera sample for the emission seen directly or through delta
         lobes (E S* L paths: the light itself, its mirror and glass images): K rays, the
         first of which is also shaded, each weighted 1/K. Those pixels are where the
         error of an equal-time render sits (anti-aliasing of a bright light edge), and an
         emission-only ray costs a small part of a shaded one. 1 is the classic algorithm.
         (Default: 8)

    The defaults are for a render of many camera samples per pixel (``spp``): each sample
    shades its vertex with 1 emitter sample and 2 gather rays, so the samples that
    anti-alias the image also average direct light and final gathering. Jensen's classic
    16 emitter samples and 32 gather rays per vertex (and ``emission_samples`` 1) make one
    sample 14 times as costly; at equal time on the glass/chrome box (bench/bench_photonmapper.py)
    they gave 5.6 times the RMSE of Mitsuba's ``path`` at 1 s, where these defaults give
    0.6-0.7 times it at 3-12 s (0.57-0.65 on the floor, where the caustic is).

    ``spp`` of ``mi.render`` is the number of camera samples per pixel. Both maps are
    traced once per render call with seeds derived from its ``seed``. What the scene
    does not need is left out (no delta BSDF: no caustic map; no non-delta BSDF: no
    surface photon maps; no medium: no volume map) and reported in :attr:`stats` and the
    ``pmint`` logger.

    **Participating media** (homogeneous and heterogeneous media, any phase function,
    media bounded by ``null`` or dielectric surfaces, a sensor inside a medium): photons
    sample free flights and scatter in media (tracing/photons.py); the volume photons form
    a third map, and the radiance scattered in media towards camera rays and delta chains is
    the beam radiance estimate of Jarosz, Zwicker & Jensen 2008 (photonmapper_media.py):
    every volume photon's sphere the ray crosses, weighted by the transmittance to it and
    the phase function. Final-gather rays take one free flight each and, where it collides,
    the point estimate of the same spheres. Surfaces seen through a medium take its
    transmittance, their direct light emitter sampling through media.

    .. tabs::

        .. code-tab:: xml

            <integrator type="photonmapper">
                <integer name="global_photons" value="500000"/>
                <integer name="caustic_photons" value="1000000"/>
            </integrator>

        .. code-tab:: python

            {'type': 'photonmapper', 'global_photons': 500000, 'caustic_photons': 1000000}
    """

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        p = Params(props, "photonmapper", legacy=True)   # + Mitsuba 0.6 names
        self.global_photons = p.int("global_photons", 250_000, 0)
        self.caustic_photons = p.int("caustic_photons", 250_000, 0)
        self.global_lookup_radius = p.float("global_lookup_radius", 0.05, 0.0, 1e3, min_open=True)
        self.caustic_lookup_radius = p.float("caustic_lookup_radius", 0.0125, 0.0, 1e3, min_open=True)
        self.lookup_size = p.int("lookup_size", 120, 0)
        self.caustic_lookup_size = p.int("caustic_lookup_size", 120, 0)
        self.min_photons = p.int("min_photons", 5, 0)
        self.volume_photons = p.int("volume_photons", 250_000, 0)
        self.volume_lookup_size = p.int("volume_lookup_size", 16, 1, 4096)
        self.volume_lookup_radius = p.float("volume_lookup_radius", 0.05, 0.0, 1e3, min_open=True)
        self.volume_direct = p.choice("volume_direct", "photons", ("photons", "emitter"))
        self.kernel = p.choice("kernel", "box", KERNELS)
        self.direct_samples = p.int("direct_samples", 1, 0)
        self.glossy_samples = p.int("glossy_samples", 2, 0)
        self.final_gather = p.bool("final_gather", True)
        self.gather_lookup = p.choice("gather_lookup", "precomputed", ("precomputed", "radius"))
        self.max_depth = p.int("max_depth", -1, 1, allow_infinite=True)
        self.rr_depth = p.int("rr_depth", 1, 1)
        self.max_specular_depth = p.int("max_specular_depth", 8, 0)
        self.hide_emitters = p.bool("hide_emitters", False)
        self.emission_samples = p.int("emission_samples", 8, 1, 1024)
        p.finish()
        #: What the last render built and left out (for users and tests).
        self.stats: dict = {}
        self._lobes = SceneLobes(False, False)   # the render's scene's (tracing/transport.py)
        self._media = SceneMedia(False, False, False)   # ... and its media (tracing/media.py)
        #: Delta chains as symbolic loops where the scene allows (:meth:`chain_loops`);
        #: False: the wavefront walk everywhere (the tests compare the two).
        self._chain_loops = True
        #: Whether max_depth limits the estimates of the maps last built (:meth:`build_maps`:
        #: not where no stored photon is long enough for a limit to exclude it).
        self._limited = self.max_depth != -1

    # ------------------------------------------------------------------ maps
    def build_maps(self, scene: mi.Scene, seed: int) -> dict:
        """Trace the photon maps this scene needs; returns a dict of maps and grids."""
        feat = scene_features(scene)
        R = feat.radius
        left_out = {}
        maps = {"radius_global": self.global_lookup_radius * R,
                "radius_caustic": self.caustic_lookup_radius * R,
                # Static: estimates count photons from both sides where a BSDF transmits,
                # walks step over null components (tracing/transport.py).
                "lobes": scene_lobes(scene), "media": scene_media(scene)}
        self._lobes, self._media = maps["lobes"], maps["media"]
        want_global = self.global_photons > 0
        want_caustic = self.caustic_photons > 0 and self.final_gather
        if not feat.has_smooth:
            left_out["global_map"] = left_out["caustic_map"] = \
                "no non-delta BSDF in the scene: photons cannot be stored anywhere"
            want_global = want_caustic = False
        if want_caustic and not feat.has_delta:
            left_out["caustic_map"] = "no delta BSDF in the scene: no L S+ D paths exist"
            want_caustic = False
        if self.caustic_photons > 0 and not self.final_gather and "caustic_map" not in left_out:
            left_out["caustic_map"] = "final_gather is false: the global map holds caustics too"
        if feat.n_emitters == 0:
            left_out["global_map"] = left_out["caustic_map"] = "the scene has no emitter"
            want_global = want_caustic = False
        if self.max_depth == 1:
            left_out["global_map"] = left_out["caustic_map"] = \
                "max_depth is 1: only emitters seen directly contribute"
            want_global = want_caustic = False
        capped = dropped = 0
        for name, (want, n, caustic_only, key) in {
                "global_map": (want_global, self.global_photons, False, 1),
                "caustic_map": (want_caustic, self.caustic_photons, True, 2)}.items():
            if not want:
                maps[name] = None
                continue
            photon_depth = -1 if self.max_depth == -1 else self.max_depth - 1
            pm = trace_photons(scene, n, seed=seed_hash(seed, key), max_depth=photon_depth,
                               rr_depth=self.rr_depth, caustic_only=caustic_only,
                               name=name.replace("_map", "_photons"),
                               null=maps["lobes"].null, media=maps["media"])
            pm.volume = None   # the volume map has paths of its own (volume_photons)
            capped += pm.n_capped
            dropped += pm.n_dropped
            r = maps["radius_" + name.split("_")[0]]
            maps[name] = pm
            k = self.lookup_size if name == "global_map" else self.caustic_lookup_size
            # A query visits every photon in the cells its radius touches: cells of the typical
            # k-NN radius r_typ (at the scene's mean photon density) measured ~3x faster than
            # cells of 2 r_max on the Cornell box (photons lie on surfaces, so small cells
            # waste less), and the first k-NN search stops at 1.5 r_typ.
            r_typ = density_radius(len(pm), feat.smooth_area, k, factor=1.0) if k else None
            cell = 2.0 * r if r_typ is None else min(2.0 * r, r_typ)
            grid = None
            if len(pm):
                # The photons in grid order (queries read neighbouring photons from
                # neighbouring memory: random gathers made them memory-bound), the grid an
                # index of 4-8 bytes per photon that shares the map's positions.
                grid = HashGrid(pm.position, cell, table_size=len(pm), index=False)
                # (packed: one packet read per photon and query, PhotonMap.pack)
                pm = pm.in_grid_order(grid).pack(grid)
                maps[name] = pm
            maps[name + "_grid"] = grid
            maps[name + "_guess"] = None if r_typ is None else 1.5 * r_typ
            if len(pm):
                # k-NN radii are about r_typ where the photon density is average.
                check_radius_precision(feat, "photonmapper", f"{name.split('_')[0]} lookup radius",
                                       r if r_typ is None else min(r, r_typ))
            if len(pm) == 0:
                left_out[name] = "photon tracing stored no photon (nothing reached a non-delta surface)"
                maps[name] = None
        maps["volume_map"] = None
        if maps["media"] and self.volume_photons > 0 and feat.n_emitters > 0 and \
                self.max_depth != 1:
            if not (math.isfinite(R) and R > 0):
                raise ValueError(
                    "photonmapper: `volume_lookup_radius` is relative to the radius of the "
                    "scene's bounding sphere, and this scene has no shape to size it (a "
                    "medium with no surfaces): add a shape, e.g. a large sphere with a "
                    "`null` BSDF around what the camera sees")
            pass_v = trace_photons(scene, self.volume_photons, seed=seed_hash(seed, 3),
                                   max_depth=-1 if self.max_depth == -1 else self.max_depth - 1,
                                   rr_depth=self.rr_depth, name="volume_photons",
                                   null=maps["lobes"].null, media=maps["media"])
            capped += pass_v.n_capped
            dropped += pass_v.n_dropped
            pv, pass_v = pass_v.volume, None   # the pass's surface records are not kept
            maps["volume_map"] = build_volume_map(pv, self.volume_lookup_size,
                                                  self.volume_lookup_radius * R)
            if maps["volume_map"] is None:
                left_out["volume_map"] = "photon tracing stored no volume photon"
        elif maps["media"]:
            left_out["volume_map"] = ("volume_photons is 0" if self.volume_photons == 0 else
                                      "no emitter, or max_depth 1")
        self._limited = self.max_depth != -1
        if self._limited and not maps["media"]:
            deepest = self._deepest_photon(maps)
            reach = self.limit_reach()
            if deepest <= reach:
                # Every estimate's photon-depth limit is at least `reach`: none excludes a
                # photon, and the camera side's walks are as long as unlimited ones.
                self._limited = False
                left_out["depth_limits"] = (
                    f"max_depth {self.max_depth} excludes no path here: the longest stored "
                    f"photon has {deepest} segments, every estimate may count {reach}")
        maps["irradiance_cache"] = None
        if maps.get("global_map") is not None and self.final_gather and \
                self.gather_lookup == "precomputed":
            # Under a limit, the cache holds E of every photon-depth limit a final-gather
            # lookup may ask for (:meth:`cache_limits`) beside E of all photons.
            limits = self.cache_limits() if self._limited else ()
            maps["irradiance_cache"] = precompute_irradiance(
                maps["global_map"], maps["global_map_grid"], max(self.lookup_size // 4, 8),
                maps["radius_global"], feat.smooth_area, limits=limits)
        for name, why in left_out.items():
            log.info("photonmapper: no %s (%s)", name.replace("_", " "), why)
        self.stats = {
            "left_out": left_out,
            "global_photons_stored": len(maps["global_map"]) if maps.get("global_map") else 0,
            "caustic_photons_stored": len(maps["caustic_map"]) if maps.get("caustic_map") else 0,
            "volume_photons_stored": len(maps["volume_map"].photons) if maps["volume_map"] else 0,
            "volume_radius_median": maps["volume_map"].radius_median if maps["volume_map"] else 0.0,
            "global_paths": self.global_photons if maps.get("global_map") else 0,
            "caustic_paths": self.caustic_photons if maps.get("caustic_map") else 0,
            # Photon paths cut by the safety cap (max_depth -1) and non-finite records dropped.
            "paths_capped": capped, "photons_dropped": dropped,
            # Photon-depth limits with an irradiance of their own in the cache (max_depth).
            "cache_limits": maps["irradiance_cache"].limits if maps["irradiance_cache"] else (),
            "scene": feat,
        }
        return maps

    # ------------------------------------------------------------------ render
    def render(self, scene: mi.Scene, sensor=0, seed=0, spp: int = 0,
               develop: bool = True, evaluate: bool = True):
        sensor = begin_render(scene, sensor)
        check_scene(scene, sensor, "photonmapper")
        seed = plain_seed(seed)
        if spp == 0:
            spp = sensor.sampler().sample_count()
        self._lobes, self._media = scene_lobes(scene), scene_media(scene)
        with dr.suspend_grad():
            maps = self.build_maps(scene, seed)
            film = Film(sensor)
            block = film.new_block()
            per_pass = max(1, min(spp, MAX_LANES // (4 * film.n_pixels)))
            for first in range(0, spp, per_pass):
                count = min(per_pass, spp - first)
                L, pos = self.camera_pass(scene, film, maps, seed, first, count)
                film.put(block, pos, L, per_pixel=count)
                dr.eval(block.tensor())
            K = self.emission_samples
            if K > 1:
                # (K - 1) spp more rays for emission only, splatted with weight 0: the pixel's
                # emission is the mean of all K spp rays, the rest the mean of the spp shaded.
                extra = (K - 1) * spp
                per_pass = max(1, min(extra, MAX_LANES // film.n_pixels))
                for first in range(0, extra, per_pass):
                    count = min(per_pass, extra - first)
                    E, pos = self.emission_pass(scene, film, seed, spp + first, count)
                    film.put(block, pos, E, weight=0.0, per_pixel=count)
                    dr.eval(block.tensor())
            return film.develop(block)

    def emission_pass(self, scene, film, seed, index, count):
        """``count`` camera rays per pixel that add only the emission they see directly or
        through delta lobes, weighted 1/emission_samples (see the parameter)."""
        _, ray, beta, pos = film.camera_rays(seed, index, count)
        n = dr.width(pos)
        rng = RNG(n, seed_hash(seed, index, 0x5B))
        w = dr.opaque(mi.Float, 1.0 / self.emission_samples)
        if not self._media and not self._lobes.null:
            # One symbolic loop: 2x faster than the wavefront walk below, whose first kernel
            # stores every lane's state for the compaction (bench_photonmapper's scene).
            E = delta_chain_emission(scene, ray, beta, rng, self.camera_walk_depth(),
                                     self.hide_emitters) * w
            dr.eval(E)
            return E, pos
        E = accumulator(mi.Spectrum, n)

        def emitted(depth, si, beta, lanes, active):
            if depth > 0 or not self.hide_emitters:
                add_at(E, beta * si.emitter(scene).eval(si) * w, lanes)

        medium = sensor_medium(film.sensor, n) if self._media else None
        self.walk_delta_chain(scene, ray, beta, dr.arange(mi.UInt32, n), rng, emitted, None,
                              max_depth=self.camera_walk_depth(), medium=medium)
        dr.eval(E)
        return E, pos

    def camera_pass(self, scene, film, maps, seed, index, count):
        """``count`` camera samples per pixel: walk delta chains, shade non-delta vertices."""
        sampler, ray, beta, pos = film.camera_rays(seed, index, count)
        n = dr.width(pos)
        rng = RNG(n, seed_hash(seed, index, 0x5A))
        if self.chain_loops():
            return self.camera_stages(scene, maps, ray, beta, rng, seed, index), pos
        L = accumulator(mi.Spectrum, n)

        # Walk depth d reaches its vertex with d + 1 segments from the camera.
        w_e = dr.opaque(mi.Float, 1.0 / self.emission_samples)

        def emitted(depth, si, beta, lanes, active):
            # Emission seen directly or through delta lobes (E S* L paths), one of
            # emission_samples rays for it.
            if depth > 0 or not self.hide_emitters:
                add_at(L, beta * si.emitter(scene).eval(si) * w_e, lanes)

        def shade(depth, si, beta, lanes, medium):
            # f_r,D part: direct light, caustics, final gathering.
            left = self.segments_left(depth + 1)
            if left is None or left >= 1:
                Lv = self.shade(scene, maps, si, seed_hash(seed, index, depth), left, medium)
                add_at(L, beta * Lv, lanes)

        def in_medium(depth, value, lanes):
            add_at(L, value, lanes)

        medium = sensor_medium(film.sensor, n) if self._media else None
        self.walk_delta_chain(scene, ray, beta, dr.arange(mi.UInt32, n), rng, emitted, shade,
                              max_depth=self.camera_walk_depth(), medium=medium,
                              on_volume=in_medium, maps=maps,
                              volume_limit=lambda depth: self.segments_left(depth + 1),
                              single=self.volume_direct == "emitter")
        dr.eval(L)
        return L, pos

    def camera_stages(self, scene, maps, ray, beta, rng, seed, index):
        """The camera pass in scenes without null components or media (:meth:`chain_loops`):
        the walk through delta chains as symbolic loops, stage by stage (tracing/chains.py
        ``delta_chain_stages``), the shading of a stage's non-delta vertices in one batch
        (:meth:`shade`; under max_depth each vertex with its own photon-depth limit, as its
        walk depths differ). Returns L per camera lane."""
        n = max(dr.width(ray.o), dr.width(ray.d))
        L = accumulator(mi.Spectrum, n)
        w_e = dr.opaque(mi.Float, 1.0 / self.emission_samples)
        # Walk depth W = max_depth - 1 reaches vertices with no segment left for their light.
        drop = self._limited and self.camera_walk_depth() >= self.max_depth - 1

        def emitted(e, lanes):
            add_at(L, e * w_e, lanes)

        def shade(stage, si, beta, lanes, depth):
            # f_r,D part: direct light, caustics, final gathering; walk depth d reaches its
            # vertex with d + 1 segments from the camera.
            left = None
            if self._limited:
                left = dr.opaque(mi.UInt32, self.max_depth) - (depth + 1)
                if drop:
                    idx, keep_w = compact(left >= 1)
                    if dr.width(idx) == 0:
                        return
                    g = lambda x: dr.gather(type(x), x, idx)  # noqa: E731
                    si, beta, lanes, left = g(si), g(beta) * keep_w, g(lanes), g(left)
                dr.eval(left)
            Lv = self.shade(scene, maps, si, seed_hash(seed, index, 0x3C00 + stage), left)
            add_at(L, beta * Lv, lanes)

        delta_chain_stages(scene, ray, beta, dr.arange(mi.UInt32, n), rng,
                           self.camera_walk_depth(), self.hide_emitters, emitted, shade)
        dr.eval(L)
        return L

    def chain_loops(self) -> bool:
        """Whether delta chains (the camera pass, the final-gather rays') walk as symbolic
        loops (``delta_chain_stages``): in scenes without media or null components."""
        return self._chain_loops and not self._media and not self._lobes.null

    def walk_delta_chain(self, scene, ray, beta, lanes, rng, on_hit, on_smooth, si=None,
                         max_depth=None, medium=None, on_volume=None, maps=None,
                         volume_limit=None, single=False):
        """Follow rays through delta lobes (f_r,S: recursion), up to max_specular_depth:
        :func:`pmint.tracing.chains.walk_delta_chain`, shading every non-delta vertex and
        following its delta lobe too (Jensen's split of f_r).

        ``on_hit(depth, si, beta, lanes, active)`` sees every vertex; ``on_smooth(depth, si,
        beta, lanes, medium)`` gets compact batches of the non-delta ones (None: nothing is
        batched). ``si``: the first hit, if known.

        Scenes with media: the rays travel in ``medium`` (per lane) and every segment takes
        the transmittance of its media (:meth:`march`); ``on_volume(depth, value, lanes)``
        receives β times the beam radiance estimate of each segment (``maps``' volume map;
        photons of at most ``volume_limit(depth)`` segments, None: any); ``single``: single
        scattering by emitter sampling instead of the depth-1 photons (``volume_direct``).
        """
        segment = None
        if self._media:
            def segment(depth, ray, medium, beta, lanes, rng, channel):
                si, beta, medium = self.march(scene, maps, ray, medium, beta, lanes, rng,
                                              channel, on_volume, depth, volume_limit,
                                              single=single)
                return si, beta, medium, True
        walk_delta_chain(scene, ray, beta, lanes, rng,
                         self.max_specular_depth if max_depth is None else max_depth,
                         on_hit=on_hit, on_smooth=on_smooth, null=self._lobes.null,
                         media=self._media, medium=medium, segment=segment, si=si)

    def march(self, scene, maps, ray, medium, beta, lanes, rng, channel, on_volume=None,
              depth=0, volume_limit=None, active=True, single=False):
        """One ray through media to its next surface (tracing/media.py ``march``):
        (si, β · transmittance, medium at si). ``on_volume(depth, value, lanes)`` gets
        β times the beam radiance estimate of the way (photonmapper_media.py), plus its
        single scattering by emitter sampling if ``single``."""
        vmap = maps.get("volume_map") if maps is not None else None
        on_segment = None
        limit = None if volume_limit is None else volume_limit(depth)
        if on_volume is not None and (vmap is not None or single) and \
                (limit is None or limit >= 1):
            lim = None if limit is None else dr.opaque(mi.UInt32, limit)
            key = lanes * 0x2545F491 + dr.opaque(mi.UInt32, depth)

            def on_segment(o, d, t, med, w, act):
                Lm = beam_radiance(vmap, o, d, t, med, self.kernel, act, lim,
                                   self._media.heterogeneous, key, channel,
                                   min_depth=2 if single else 1)
                if single:
                    Lm += single_scattering(scene, o, d, t, med, act, rng.pcg, channel,
                                            self._media, self._lobes.null)
                Lm = beta * w * Lm
                dr.eval(Lm)
                on_volume(depth, Lm, lanes)
        si, w, medium = march(scene, ray, medium, rng.pcg, channel, active, self._media,
                              self._lobes.null, on_segment)
        return si, beta * w, medium

    @staticmethod
    def _deepest_photon(maps) -> int:
        """Segments of the longest photon path stored in the surface maps."""
        deepest = 0
        for name in ("global_map", "caustic_map"):
            pm = maps.get(name)
            if pm is not None and len(pm):
                deepest = max(deepest, int(dr.max(pm.depth)[0]))
        return deepest

    def limit_reach(self) -> int:
        """The smallest photon-depth limit of any estimate under max_depth (the deepest
        camera vertex, its final-gather hit, that hit's longest delta chain):
        ``max_depth - W - max_specular_depth - 2``, W the camera walk's depth. A pass
        whose photons are all at most this long is the unlimited one: every estimate
        counts every photon, and the walks (W, and the gather's chains) are as long as
        unlimited ones (W = max_specular_depth <= max_depth - 1 then)."""
        return self.max_depth - self.camera_walk_depth() - self.max_specular_depth - 2

    def cache_limits(self) -> tuple:
        """The photon-depth limits under max_depth that final-gather lookups ask of the
        irradiance cache: from :meth:`limit_reach` (the deepest camera vertex, its gather
        hit, that hit's longest delta chain), at least 1, to ``max_depth - 2`` (a camera
        ray's first hit and its gather ray). Not cut at the longest stored photon (a limit
        at or above it is E of all photons, bit for bit): their number, which the
        precomputation's kernel holds, then does not change with the seed."""
        return tuple(range(max(1, self.limit_reach()), self.max_depth - 1))

    def camera_walk_depth(self) -> int:
        """Delta bounces a camera path follows: max_specular_depth, and no more than
        max_depth allows (a non-delta vertex needs one segment left for its light)."""
        return self.max_specular_depth if self.max_depth == -1 else \
            min(self.max_specular_depth, self.max_depth - 1)

    def segments_left(self, segments: int):
        """Segments a light path may still have at a vertex ``segments`` from the camera
        (None: unlimited)."""
        return self.max_depth - segments if self._limited else None

    def estimate(self, maps, which, si, active=True, gather=False, photon_depth=None):
        """Radiance estimate of map ``which`` ('global' or 'caustic') at si (f_r,D part).

        ``gather``: a final-gather lookup: the fixed radius that holds lookup_size/4
        photons at the mean density (one grid pass instead of a k-NN search; final
        gathering averages out the extra noise). ``photon_depth``: only photons of at most
        that many segments count (max_depth).
        """
        pm = maps.get(which + "_map")
        if pm is None:
            return mi.Spectrum(0.0)
        k = self.lookup_size if which == "global" else self.caustic_lookup_size
        r_max = maps["radius_" + which]
        if gather and k > 0:
            # A quarter of lookup_size at the mean density: half the radius of a k-NN
            # estimate, so half its blur bias at edges (measured: Cornell ceiling -2.4 %
            # -> -1 %); the final gather averages the extra noise.
            r_typ = maps[which + "_map_guess"]
            r_max, k = (min(r_max, 0.5 * r_typ / 1.5) if r_typ else r_max), 0
        # Materialise the inputs: otherwise each call site fuses its own ray tracing into
        # the query kernels and compiles a new kernel (seconds each for BSDF-rich scenes).
        dr.eval(si, active)
        if isinstance(photon_depth, int) and photon_depth < 1:
            return mi.Spectrum(0.0)
        L, _ = knn_radiance(pm, maps[which + "_map_grid"], si, si.bsdf(), k,
                            r_max, self.min_photons, self.kernel, active,
                            r_guess=maps[which + "_map_guess"], max_depth=photon_depth,
                            transmission=maps["lobes"].smooth_transmission,
                            lambertian=maps["lobes"].lambertian,
                            only_lambertian=maps["lobes"].smooth_lambertian)
        return L

    def gather_estimate(self, maps, si, flags, active, photon_depth=None):
        """Outgoing radiance (non-delta lobes) at final-gather hits from the global map
        (``photon_depth``: of the photons of at most that many segments; an int, or
        ``mi.UInt32`` per lane)."""
        cache = maps.get("irradiance_cache")
        limit = None
        per_lane = photon_depth is not None and not isinstance(photon_depth, int)
        if per_lane:
            # The cache's E of each lane's limit where it holds it (cached_radiance: the
            # others are not found and take the direct estimate); below 1 no photon counts.
            active = active & (photon_depth >= 1)
            limit = photon_depth
        elif cache is not None and photon_depth is not None:
            # Under max_depth, the cache's E of that limit (cache_limits: every limit a
            # lookup asks for; at max_depth - 1, the photons' own, E of all photons; below 1
            # no photon counts: the direct estimate's zero).
            if photon_depth in cache.limits:
                limit = photon_depth
            elif photon_depth < self.max_depth - 1:
                cache = None
        if cache is None:
            return self.estimate(maps, "global", si, active, gather=True, photon_depth=photon_depth)
        glossy = mi.has_flag(flags, mi.BSDFFlags.Glossy)
        if maps["lobes"].smooth_transmission:
            # ρ/π · E is diffuse reflection: transmitting BSDFs take the direct estimate.
            glossy |= has_smooth_transmission(flags)
        if maps["lobes"].null:
            # ... and so do BSDFs with a null component (ρ would include the pass-through).
            glossy |= has_null(flags)
        dr.eval(si, active, glossy)
        L, found = cached_radiance(cache, si, si.bsdf(), active & ~glossy, limit)
        direct = active & ~found   # glossy or transmission lobes, or no cached point near
        dr.eval(L, direct)
        idx, keep_w = compact(direct)   # (>= 2 lanes: no broadcast variant of the kernels)
        if dr.width(idx):
            si_d = dr.gather(mi.SurfaceInteraction3f, si, idx)
            L_d = self.estimate(maps, "global", si_d, True, gather=True,
                                photon_depth=dr.gather(mi.UInt32, photon_depth, idx)
                                if per_lane else photon_depth)
            add_at(L, L_d * keep_w, idx)
            dr.eval(L)
        return L

    def shade(self, scene, maps, si, seed, left=None, medium=None):
        """f_r,D · L_i at camera vertices ``si`` (a compact batch).

        ``left``: segments a light path may have from these vertices (None: unlimited; an
        int, or ``mi.UInt32`` per vertex, each >= 1). ``medium``: scenes with media, the
        medium on the side the camera ray arrived from.
        """
        n = dr.width(si.p)
        if not self.final_gather:
            return self.estimate(maps, "global", si, photon_depth=left)
        out = accumulator(mi.Spectrum, n)
        # Samples of a vertex run as lanes of one batch (small batches leave cores idle),
        # in chunks of at most MAX_LANES lanes.
        per = max(self.direct_samples, self.glossy_samples, 1)
        step = max(1, MAX_LANES // per)
        for c0 in range(0, n, step):
            # The first chunk's plain arange lets Dr.Jit skip the gathers of si (an identity
            # gather); later chunks' offsets are opaque (one set of kernels for all of them).
            c = dr.arange(mi.UInt32, 0, min(n, step)) if c0 == 0 else arange(c0, min(n, c0 + step))
            si_c = dr.gather(mi.SurfaceInteraction3f, si, c)
            m_c = dr.gather(mi.MediumPtr, medium, c) if self._media else None
            left_c = dr.gather(mi.UInt32, left, c) if isinstance(left, mi.UInt32) else left
            L = self.direct(scene, si_c, seed_hash(seed, c0, 1), m_c)
            L += self.estimate(maps, "caustic", si_c, photon_depth=left_c)
            L += self.final_gathering(scene, maps, si_c, seed_hash(seed, c0, 2), left_c, m_c)
            dr.scatter(out, L, c)
            dr.eval(out)  # a scatter target must not stay dirty into the next chunk's loops
        return out

    def direct(self, scene, si, seed, medium=None):
        """Direct illumination by emitter sampling, MIS-weighted against BSDF sampling
        (through media: the shadow ray's transmittance, tracing/media.py)."""
        Nd, Ng = self.direct_samples, self.glossy_samples
        n = dr.width(si.p)
        if Nd == 0:
            return dr.zeros(mi.Spectrum, n)
        si, owner, rng = replicate(si, Nd, seed)
        bsdf = si.bsdf()
        null = self._lobes.null
        if self._media:
            medium = dr.gather(mi.MediumPtr, medium, owner)
            channel = sample_channel(rng.next_1d(), self._media.spectral)
            ds, em_w = sample_emitter_medium(scene, si, si, True, medium, rng.next_2d(),
                                             rng.pcg, channel, True, self._media, null)
        else:
            ds, em_w = sample_emitter_visible(scene, si, rng.next_2d(), null=null)
        wo = si.to_local(ds.d)
        f, pdf_b = bsdf.eval_pdf(smooth_context(), si, wo, ds.pdf > 0)
        mis = dr.select(ds.delta, 1.0, mis_power(Nd, ds.pdf, Ng, pdf_b))
        return average(dr.select(ds.pdf > 0, f * em_w * mis, 0.0), owner, n, Nd)

    def final_gathering(self, scene, maps, si, seed, left=None, medium=None):
        """BSDF-sampled rays: emitter hits are direct light (MIS), other hits the global map;
        in media a free-flight collision before the hit takes the volume map's point
        estimate instead."""
        Nd, Ng = self.direct_samples, self.glossy_samples
        n = dr.width(si.p)
        if Ng == 0:
            return dr.zeros(mi.Spectrum, n)
        si, owner, rng = replicate(si, Ng, seed)
        null = self._lobes.null
        bs, w = sample_lobes(si.bsdf(), smooth_context(), si, rng.next_1d(), rng.next_2d(), True,
                             null)
        ok = (bs.pdf > 0) & (dr.max(w, axis=0) > 0)
        wo = si.to_world(bs.wo)
        ray = spawn_ray(si, wo)
        L = dr.zeros(mi.Spectrum, dr.width(ok))
        medium_y = None
        if self._media:
            medium = after_surface(si, wo, dr.gather(mi.MediumPtr, medium, owner))
            channel = sample_channel(rng.next_1d(), self._media.spectral)
            # One free flight: a real collision before the hit takes the volume estimate
            # there (weight Tr/p, photonmapper_media.point_radiance), the others reach the
            # hit with the weight of the way (tracing/media.py walk_to_event).
            ev = walk_to_event(scene, ray, medium, rng.pcg, channel, ok, self._media, null)
            lim = None if left is None else dr.opaque(mi.UInt32, max(left - 1, 0))
            L = w * ev.weight * point_radiance(maps.get("volume_map"), ev.mei,
                                               ok & ev.scattered, lim)
            ok &= ~ev.scattered
            si_y, w, medium_y = ev.si, w * ev.weight, ev.medium
        else:
            si_y, w = intersect(scene, ray, rng, ok, null, w)
        ds = mi.DirectionSample3f(scene, si_y, si)
        pdf_e = scene.pdf_emitter_direction(si, ds, ok)
        mis = mis_power(Ng, bs.pdf, Nd, pdf_e)
        L += dr.select(ok, w * si_y.emitter(scene).eval(si_y, ok) * mis, 0.0)
        # The gather ray is one segment: the light path at its hit may have left - 1.
        if isinstance(left, mi.UInt32):
            left = dr.gather(mi.UInt32, left, owner)
            left = dr.select(left > 0, left - 1, 0)
        elif left is not None:
            left = left - 1
        L += w * self.gather(scene, maps, si_y, ray, ok & si_y.is_valid(), rng, left, medium_y)
        return average(L, owner, n, Ng)

    def gather(self, scene, maps, si, ray, active, rng, left=None, medium=None):
        """Outgoing radiance at final-gather hits ``si``: global map, through delta chains.

        ``left``: segments a light path may have from the hits (None: unlimited; an int, or
        ``mi.UInt32`` per hit: :meth:`chain_loops` only). ``medium``: scenes with media, the
        medium on the gather ray's side of the hits.
        """
        n = dr.width(si.p)
        per_lane = isinstance(left, mi.UInt32)
        if per_lane:
            active = active & (left >= 1)
        elif left is not None and left < 1:
            return dr.zeros(mi.Spectrum, n)
        bsdf = si.bsdf(ray)
        flags = bsdf.flags()
        dr.eval(si, flags)
        null = maps["lobes"].null
        smooth, delta = delta_flags(flags, active, null, self._media)
        out = self.gather_estimate(maps, si, flags, smooth, photon_depth=left)
        chain = self.max_specular_depth - 1 if left is None or per_lane else \
            min(self.max_specular_depth - 1, left - 1)
        if chain < 0 or not dr.any(delta):
            return out
        # Delta lobes at the first hit: follow the chain (compacted) and add what it finds.
        bs, w = sample_lobes(bsdf, delta_context(), si, rng.next_1d(), rng.next_2d(), delta, null)
        alive = delta & (bs.pdf > 0) & (dr.max(w, axis=0) > 0)
        wo = si.to_world(bs.wo)
        next_ray = spawn_ray(si, wo)
        if self._media:
            medium = after_surface(si, wo, medium)
            dr.eval(medium)
        dr.eval(out, alive, w, next_ray, rng.pcg.state)
        idx, keep_w = compact(alive)   # (>= 2 lanes, a pad weighted 0: no broadcast kernels)
        if dr.width(idx) == 0:
            return out
        w = dr.gather(type(w), w, idx) * keep_w
        # After a delta chain, emission is L S+ D light, which the caustic map holds.
        count_emission = maps.get("caustic_map") is None

        g = lambda x: dr.gather(type(x), x, idx)
        if self.chain_loops():
            # Under max_depth, a chain walks at most left - 1 deep (per hit), and its vertex
            # at walk depth d, d + 1 segments past the hit, counts photons of left - (d + 1).
            def smooth_vertex(stage, si_d, beta, lanes, depth):
                limit = None
                if left is not None:
                    limit = (dr.gather(mi.UInt32, left, lanes) if per_lane else
                             dr.opaque(mi.UInt32, left)) - (depth + 1)
                add_at(out, beta * self.gather_estimate(maps, si_d, si_d.bsdf().flags(), True,
                                                        limit), lanes)

            lane_walk = None
            if per_lane:
                lane_walk = dr.minimum(g(left), chain + 1) - 1   # (left >= 1 where alive)
            delta_chain_stages(scene, g(next_ray), w, idx, rng.take(idx), chain, False,
                               (lambda e, lanes: add_at(out, e, lanes)) if count_emission
                               else None, smooth_vertex, lane_walk)
        else:
            if per_lane:
                raise ValueError("PhotonMapper.gather(): per-lane `left` needs chain_loops()")
            # Chain vertex d (walk depth) lies d + 1 segments past the gather hit.
            def emitted(depth, si_d, beta, lanes, active):
                if count_emission:
                    add_at(out, beta * si_d.emitter(scene).eval(si_d), lanes)

            def smooth(depth, si_d, beta, lanes, medium_d):
                flags_d = si_d.bsdf().flags()
                limit = None if left is None else left - (depth + 1)
                add_at(out, beta * self.gather_estimate(maps, si_d, flags_d, True, limit), lanes)

            def in_medium(depth, value, lanes):
                add_at(out, value, lanes)

            self.walk_delta_chain(scene, g(next_ray), w, idx, rng.take(idx), emitted, smooth,
                                  max_depth=chain, medium=g(medium) if self._media else None,
                                  on_volume=in_medium, maps=maps,
                                  volume_limit=None if left is None else
                                  (lambda depth: left - (depth + 1)))
        dr.eval(out)
        return out

    def to_string(self):
        return (f"PhotonMapper[global_photons={self.global_photons}, "
                f"caustic_photons={self.caustic_photons}, final_gather={self.final_gather}]")
