"""photonmapper against analytic answers and Mitsuba references (issue: photonmapper)."""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from conftest import point_over_plane
from pmint.metrics import load_reference
from render_utils import cornell_regions, load_scene, primary_hits, render


def analytic_point_plane(scene, I, h, albedo, blur=0.0):
    """Pixel footprint average of L = ρ/π · I cosθ / d² on the plane z = 0.

    blur > 0 averages E over a disk of that radius first: the expectation of a
    fixed-radius density estimate, so what remains is noise alone.
    """
    p, _, valid = primary_hits(scene, sub=6)
    x, y = p[..., 0][..., None], p[..., 1][..., None]
    if blur > 0:
        rho, phi = np.meshgrid(np.linspace(0, blur, 24), np.linspace(0, 2 * math.pi, 24, endpoint=False))
        wq = (rho / rho.sum()).ravel()
        x = x + (rho * np.cos(phi)).ravel()
        y = y + (rho * np.sin(phi)).ravel()
    else:
        wq = np.ones(1)
    E = (I * h / (x * x + y * y + h * h) ** 1.5 * wq).sum(axis=-1)
    L = np.where(valid, albedo / math.pi * E, 0)
    return L.mean(axis=(2, 3)), L.std(axis=(2, 3))


@pytest.mark.parametrize("final_gather", [False, True])
def test_point_light_over_plane(final_gather):
    I, h, rho = 10.0, 1.0, 0.5
    scene = mi.load_dict(point_over_plane(I, h, rho))
    # With final gathering the photons meet no gather ray (the plane has no indirect light:
    # they all leave to the empty sky), so 2 M of them would change nothing but the time
    # (1.1 s a render; 47 s before the irradiance cache thinned the photons it reads where
    # they crowd, under the light).
    integ = {"type": "photonmapper", "final_gather": final_gather,
             "global_photons": 20_000 if final_gather else 2_000_000,
             "lookup_size": 0, "global_lookup_radius": 0.002, "min_photons": 0,
             "direct_samples": 4, "glossy_samples": 1}
    spp = 16
    img = render(scene, integ, spp=spp)[..., 0]
    if final_gather:
        # Direct light by emitter sampling of a point light is exact and the plane has no
        # indirect light: what is left is the noise of the random sample positions in each
        # pixel, std(L over the footprint) / sqrt(spp).
        ref, spread = analytic_point_plane(scene, I, h, rho)
        z = (img - ref) / (spread / math.sqrt(spp) + 1e-4 * ref)
        assert np.abs(z).max() < 4.5, z
        return
    # Fixed radius r = 0.002·R_scene: compare with the disk-averaged expectation, so only
    # photon noise is left. Photons carry Φ/N = 4πI/N, so a disk holds E·πr²·N/(4πI)
    # photons on average and the relative noise of a pixel is 1/sqrt(that).
    r = 0.002 * scene.bbox().bounding_sphere().radius
    ref, _ = analytic_point_plane(scene, I, h, rho, blur=r)
    count = ref * math.pi / rho * math.pi * r * r * 2_000_000 / (4 * math.pi * I)
    z = (img / ref - 1) * np.sqrt(count)
    assert np.abs(z).max() < 4.5, z            # 256 pixels: 4.5σ is a 0.2 % false alarm
    # Against the point value I cosθ/d² the blur bias adds < 1 % at the centre.
    point, _ = analytic_point_plane(scene, I, h, rho)
    assert abs(img[6:10, 6:10].mean() / point[6:10, 6:10].mean() - 1) < 0.02


def test_diffuse_cornell_box_regions_match_path():
    """Wall, floor and ceiling means within 3 % of the path reference.

    Measured at these settings (64², 200 K global photons, k = 120): region errors of
    0.3-1.6 %, mostly density-estimation bias at the box's edges (the test below shows it
    shrinks with more photons); the MC noise of a region mean is < 0.3 % (it holds
    ~300 pixels of 4 spp × 16 gather rays).
    """
    scene = load_scene("cornell-box", res=64)
    ref, var, _ = load_reference("cornell-box")
    integ = {"type": "photonmapper", "global_photons": 200_000, "direct_samples": 4,
             "glossy_samples": 16}
    img = render(scene, integ, spp=4)
    assert np.isfinite(img).all()
    for name, mask in cornell_regions(scene).items():
        assert mask.sum() > 30, name
        m, r = img[mask].mean(axis=0), ref[mask].mean(axis=0)
        err = np.abs(m / r - 1).max()
        assert err < 0.03, (name, m, r)


def test_density_bias_shrinks_with_more_photons():
    """Global map shown directly: region errors fall when photons grow 16x (k fixed)."""
    scene = load_scene("cornell-box", res=32)
    ref, _, _ = load_reference("cornell-box")
    ref = ref.reshape(32, 2, 32, 2, 3).mean(axis=(1, 3))
    regions = cornell_regions(scene)
    errs = []
    for n in (25_000, 400_000):
        integ = {"type": "photonmapper", "final_gather": False, "global_photons": n,
                 "lookup_size": 60}
        img = render(scene, integ, spp=4)
        errs.append(np.mean([np.abs(img[m].mean(axis=0) / ref[m].mean(axis=0) - 1).mean()
                             for m in regions.values()]))
    assert errs[1] < 0.6 * errs[0], errs


def test_no_caustic_map_without_specular_surfaces():
    scene = load_scene("cornell-box", res=8)
    integ = mi.load_dict({"type": "photonmapper", "global_photons": 10_000,
                          "glossy_samples": 1, "direct_samples": 1})
    mi.render(scene, integrator=integ, spp=1)
    assert integ.stats["caustic_photons_stored"] == 0
    assert integ.stats["caustic_paths"] == 0
    assert "no delta BSDF" in integ.stats["left_out"]["caustic_map"]
    assert integ.stats["global_photons_stored"] > 0


def test_only_specular_scene_builds_no_map():
    scene = mi.load_dict({
        "type": "scene",
        "light": {"type": "point", "position": [0, 0, 0.2]},
        "s": {"type": "sphere", "radius": 1.0, "bsdf": {"type": "conductor"}},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 4, "height": 4}},
    })
    integ = mi.load_dict({"type": "photonmapper", "global_photons": 1000})
    img = np.array(mi.render(scene, integrator=integ, spp=1))
    assert np.isfinite(img).all()
    assert integ.stats["global_photons_stored"] == 0
    assert "non-delta" in integ.stats["left_out"]["global_map"]


def test_caustic_under_glass_sphere_matches_reference():
    """The caustic of the glass/chrome box agrees with the reference (light-traced by
    Mitsuba's ptracer where ptracer sees it, path elsewhere: see its sidecar).

    Measured: the caustic pixels (19 floor pixels brighter than 1.5x the floor median)
    come out 3-4 % darker, the blur of a sharp caustic by a k-NN estimate (caustic
    lookups of ~0.02 units against a caustic a few pixels wide); the rest of the floor
    within 0.5 %.
    """
    scene = load_scene("cornell-box-spheres", res=64)
    ref, var, info = load_reference("cornell-box-spheres")
    integ = {"type": "photonmapper", "global_photons": 200_000, "caustic_photons": 400_000,
             "direct_samples": 4, "glossy_samples": 16}
    img = render(scene, integ, spp=4)
    assert np.isfinite(img).all()
    p, n, valid = primary_hits(scene)
    # Floor pixels under the glass sphere where the caustic is brighter than its surroundings.
    floor = ((n[..., 1] > 0.99) & (np.abs(p[..., 1] + 1) < 2e-2) & valid).all(axis=(2, 3))
    lum = ref.mean(axis=2)
    caustic = floor & (lum > 1.5 * np.median(lum[floor]))
    assert caustic.sum() >= 10, "no caustic found in the reference"
    m, r = img[caustic].mean(), ref[caustic].mean()
    assert abs(m / r - 1) < 0.08, (m, r, caustic.sum())
    # The rest of the floor (diffuse light) agrees too.
    rest = floor & ~(lum > 1.2 * np.median(lum[floor]))
    assert abs(img[rest].mean() / ref[rest].mean() - 1) < 0.03


@pytest.mark.parametrize("kernel", ["cone", "epanechnikov"])
def test_kernels_are_normalised(kernel):
    """Cone and Epanechnikov kernels give the box kernel's irradiance on a smooth field."""
    scene = mi.load_dict(point_over_plane(10.0, 1.0, 0.5))
    integ = {"type": "photonmapper", "final_gather": False, "global_photons": 1_000_000,
             "lookup_size": 0, "global_lookup_radius": 0.002, "min_photons": 0}
    box = render(scene, integ, spp=4)[4:12, 4:12].mean()
    other = render(scene, {**integ, "kernel": kernel}, spp=4)[4:12, 4:12].mean()
    # Same photons: the kernels differ only in how they weight them (noise ~0.3 % over 64 px).
    assert abs(other / box - 1) < 0.02, (kernel, other, box)


def test_constant_environment_over_plane():
    """A diffuse plane (ρ = 0.5) under a constant sky of radiance 1 reflects exactly ρ·1.

    Direct light by emitter and BSDF sampling (MIS); the plane sees nothing else, so the
    image mean is 0.5 up to MC noise (< 0.5 % for 256 px x 16 spp x 4 samples).
    """
    scene = mi.load_dict({
        "type": "scene",
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": [1.0] * 3}},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale([5, 5, 1]),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5] * 3}}},
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}}},
    })
    img = render(scene, {"type": "photonmapper", "global_photons": 100_000,
                         "direct_samples": 2, "glossy_samples": 2}, spp=16)
    assert np.isfinite(img).all()
    assert abs(img.mean() / 0.5 - 1) < 0.02, img.mean()


@pytest.mark.parametrize("max_depth", [2, 3])
def test_max_depth_is_mitsubas(max_depth):
    """max_depth counts segments from the camera to the light, as Mitsuba's path does.

    max_depth 2 is direct light only (no photon counts); 3 adds one bounce (photons of
    depth 1 at final-gather hits, caustic photons of depth 2). Compared with `path` at the
    same max_depth by Cornell-box region means: direct light within 3 %; with a bounce within
    5 %: under a depth limit the irradiance cache (which mixes depths) is off and gathers
    use the fixed radius, whose edge blur measured -2.4 % to -4 % on the ceiling (lit only
    indirectly), plus ~0.5 % noise of the 512-spp reference per region.
    """
    scene = load_scene("cornell-box", res=32)
    ref = render(scene, {"type": "path", "max_depth": max_depth}, spp=512, seed=7)
    img = render(scene, {"type": "photonmapper", "max_depth": max_depth, "global_photons": 200_000,
                         "direct_samples": 2, "glossy_samples": 8}, spp=8)
    assert np.isfinite(img).all()
    for name, mask in cornell_regions(scene).items():
        m, r = img[mask].mean(axis=0), ref[mask].mean(axis=0)
        if r.max() > 1e-3:
            tol = 0.03 if max_depth == 2 else 0.05
            assert np.abs(m / np.maximum(r, 1e-6) - 1)[r > 1e-3].max() < tol, (name, m, r)
        else:
            assert m.max() < 1e-3, (name, m)


def test_emission_samples_only_change_the_emission():
    """emission_samples K adds K - 1 emission-only rays per camera sample: pixels that see no
    emitter are unchanged (same rays, same shading), the pixels that see the light directly
    or through the mirror and glass spheres are closer to the reference (their error is the
    anti-aliasing of the light edge), and their mean stays where it was (unbiased)."""
    scene = load_scene("cornell-box-spheres", res=32)
    ref64, var64, _ = load_reference("cornell-box-spheres")
    ref = ref64.reshape(32, 2, 32, 2, 3).mean(axis=(1, 3))
    base = {"type": "photonmapper", "global_photons": 20_000, "caustic_photons": 40_000,
            "direct_samples": 1, "glossy_samples": 1}
    one = render(scene, {**base, "emission_samples": 1}, spp=16, seed=3)
    many = render(scene, {**base, "emission_samples": 16}, spp=16, seed=3)
    lit = ref.max(axis=2) > 1.0
    assert lit.sum() >= 10
    # (a few pixels below the reference's threshold still see a sliver of the light: there
    # the extra rays find emission the first one missed)
    same = np.isclose(many, one, rtol=1e-5, atol=1e-6).all(axis=2)[~lit]
    assert same.mean() > 0.99, same.mean()
    err = lambda img: np.sqrt(((img[lit] - ref[lit]) ** 2).mean())
    assert err(many) < 0.6 * err(one), (err(many), err(one))
    assert abs(many[lit].mean() / ref[lit].mean() - 1) < 0.05
    with pytest.raises(Exception, match="'emission_samples' must be"):
        mi.load_dict({**base, "emission_samples": 0})


def test_same_seed_gives_the_same_image():
    """Renders at one seed are bit-identical. The (K - 1) spp emission-only rays per pixel
    were splatted lane by lane: atomic adds into one pixel from two threads, in an order
    that changed from run to run (before the fix 13 of 15 renders like these differed,
    by 3.8e-6, and this test failed in 5 of 5 runs; Film.put now sums a pixel's samples
    first under a box filter). A race: on a one-core machine it would pass either way."""
    scene = load_scene("cornell-box-spheres", res=64)
    it = mi.load_dict({"type": "photonmapper", "global_photons": 50_000,
                       "caustic_photons": 20_000, "emission_samples": 2})
    first = np.array(mi.render(scene, integrator=it, spp=8, seed=3))
    for _ in range(10):
        assert np.array_equal(np.array(mi.render(scene, integrator=it, spp=8, seed=3)), first)


@pytest.mark.parametrize("rfilter", ["box", "gaussian"])
def test_film_put_of_runs_per_pixel_is_the_lane_by_lane_splat(rfilter):
    """Film.put(per_pixel=n) (a pixel's n samples summed, then one splat: box filter) gives
    the image of splatting every lane, weights included; other filters splat every lane."""
    from pmint.integrators.common import Film
    sensor = mi.load_dict({"type": "perspective",
                           "film": {"type": "hdrfilm", "width": 6, "height": 4,
                                    "rfilter": {"type": rfilter}}})
    film = Film(sensor)
    _, _, _, pos = film.camera_rays(0, 1, 5)
    n = dr.width(pos.x)
    value = mi.Spectrum(mi.Float(np.linspace(0.1, 3.0, n, dtype=np.float32)),
                        mi.Float(np.linspace(2.0, 0.5, n, dtype=np.float32)), 0.25)
    out = []
    for per_pixel in (1, 5):
        block = film.new_block()
        film.put(block, pos, value, per_pixel=per_pixel)
        film.put(block, pos, value * 0.5, weight=0.0, per_pixel=per_pixel)
        out.append(np.array(block.tensor()))
    assert np.allclose(out[0], out[1], rtol=1e-6, atol=1e-6)
    assert out[0][..., -1].min() > 0


def test_sum_runs_refuses_lanes_that_are_not_whole_runs():
    from pmint.integrators.common import sum_runs
    with pytest.raises(ValueError, match="not runs of 4"):
        sum_runs([mi.Float(np.ones(10, dtype=np.float32))], 10, 4)



@pytest.mark.parametrize("sampler", ["stratified", "ldsampler", "multijitter"])
def test_passes_of_any_sample_count_with_a_sampler_that_rounds_counts(sampler):
    """A pass of 7 rays per pixel (the (K - 1) spp emission-only rays of K = 8 at 1 spp)
    under a sensor sampler that takes only some counts (squares, powers of two) has exactly
    7 rays per pixel, each in its own pixel (it raised Mitsuba's "sample_count should be a
    multiple of samples_per_wavefront"; the support matrix renders such sensors)."""
    import drjit as dr
    from pmint.integrators.common import Film
    sensor = mi.load_dict({"type": "perspective", "sampler": {"type": sampler, "sample_count": 4},
                           "film": {"type": "hdrfilm", "width": 5, "height": 3,
                                    "rfilter": {"type": "box"}}})
    _, ray, _, pos = Film(sensor).camera_rays(0, 3, 7)
    assert dr.width(ray.o) == 7 * 15
    pix = np.floor(np.array(pos)).astype(int)          # (2, n): the pixel of each ray
    assert (pix[1] * 5 + pix[0] == np.repeat(np.arange(15), 7)).all()


def test_irradiance_cache_lookups_match_brute_force():
    """Final-gather lookups (estimators.cached_radiance: sorted into grid order, answered,
    scattered back) against numpy over the same cache points: ρ/π times the mean E of the
    points within the lookup radius whose normal is within cos > 0.7 of the viewer's side."""
    from pmint.estimators import cached_radiance
    scene = load_scene("cornell-box", res=8)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000, "caustic_photons": 0})
    cache = pm.build_maps(scene, 3)["irradiance_cache"]
    pos = cache.points()
    m = dr.width(pos)
    P = np.stack([c.numpy() for c in (pos.x, pos.y, pos.z)], 1)
    nrm = cache.normal
    N = np.stack([c.numpy() for c in (nrm.x, nrm.y, nrm.z)], 1)
    E = cache.irradiance(dr.arange(mi.UInt32, m))
    E = np.stack([E[c].numpy() for c in range(3)], 1)
    # Gather-ray hits: cosine rays from cache points, in the order they were drawn.
    rng = np.random.default_rng(4)
    n = 1500
    pick = rng.integers(0, m, n)
    o = mi.Point3f(*(mi.Float(P[pick, c] + 1e-3 * N[pick, c]) for c in range(3)))
    u = mi.Point2f(*(mi.Float(rng.random(n).astype(np.float32)) for _ in range(2)))
    d = mi.Frame3f(mi.Normal3f(*(mi.Float(N[pick, c]) for c in range(3)))).to_world(
        mi.warp.square_to_cosine_hemisphere(u))
    si = scene.ray_intersect(mi.Ray3f(o, d))
    valid = si.is_valid()
    L, found = cached_radiance(cache, si, si.bsdf(), valid)
    albedo = si.bsdf().eval_diffuse_reflectance(si, valid)
    n_view = dr.mulsign(si.n, dr.dot(si.n, si.to_world(si.wi)))
    q = np.stack([c.numpy() for c in (si.p.x, si.p.y, si.p.z)], 1).astype(np.float64)
    nv = np.stack([c.numpy() for c in (n_view.x, n_view.y, n_view.z)], 1)
    A = np.stack([albedo[c].numpy() for c in range(3)], 1)
    L = np.stack([L[c].numpy() for c in range(3)], 1)
    found, valid = found.numpy(), valid.numpy()
    d2 = ((q[:, None, :] - P[None].astype(np.float64)) ** 2).sum(-1)
    r2 = np.float64(np.float32(cache.radius)) ** 2
    cos = nv @ N.T
    take = (d2 <= r2) & (cos > 0.7)
    # Leave out queries with a point at the edge of either test (float32 rounding decides).
    edge = ((np.abs(d2 / r2 - 1) < 1e-4) | (np.abs(cos - 0.7) < 1e-4)).any(1)
    ok = valid & ~edge
    cnt = take.sum(1)
    np.testing.assert_array_equal(found[ok], cnt[ok] > 0)
    ref = A * (take @ E) / np.maximum(cnt, 1)[:, None] / math.pi
    assert (ok & (cnt > 0)).sum() > 0.8 * n    # the lookups do find cache points
    np.testing.assert_allclose(L[ok], ref[ok], rtol=2e-5, atol=1e-7)


def _cache_inputs(scene_dict_or_scene, photons, seed):
    """The photon map, its grid and the cache points as precompute_irradiance draws them."""
    from pmint.estimators import _is_cache_point, density_radius
    scene = (mi.load_dict(scene_dict_or_scene) if isinstance(scene_dict_or_scene, dict)
             else scene_dict_or_scene)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": photons, "caustic_photons": 0})
    maps = pm.build_maps(scene, seed)
    photon_map, grid = maps["global_map"], maps["global_map_grid"]
    n = len(photon_map)
    idx = dr.compress(_is_cache_point(dr.arange(mi.UInt32, n), 4))
    p = photon_map.gather_position(idx)
    n_o = photon_map.gather_normal(idx)
    k = max(pm.lookup_size // 4, 8)
    r = min(maps["radius_global"], density_radius(n, pm.stats["scene"].smooth_area, k, 1.0))
    return photon_map, grid, p, n_o, r, k


def _np3(v):
    return np.stack([np.asarray(c, dtype=np.float64) for c in (v.x, v.y, v.z)], 1)


def test_dense_cache_points_read_thinned_photons_exactly():
    """Where photons crowd (a point light 1 above a plane: 1600x the mean density under it),
    the irradiance cache's points read one photon in 4^j (estimators.dense_levels), scaled
    by the map's photon count over the count read: against a brute-force sum over the same
    photons (not cache points, kept at the point's level, same side, normal within 60°),
    and with levels that bound the photons a point reads (the precompute's cost: a lamp in
    a shade took 29 s of a 30 s render)."""
    from scipy.spatial import cKDTree
    from conftest import point_over_plane
    from pmint.estimators import (DENSE_FACTOR, _is_cache_point, _kept_at_level,
                                  cache_irradiance, dense_levels)
    photons, grid, p, n_o, r, k = _cache_inputs(point_over_plane(10.0, 1.0, 0.5), 400_000, 5)
    level = dense_levels(p, r, k, 4)
    assert len(np.bincount(level)) >= 4 and (np.bincount(level)[:4] >= 500).all(), \
        np.bincount(level)
    E = cache_irradiance(photons, grid, p, n_o, r, k, 4)
    E = np.asarray(E[0], dtype=np.float64)
    n = len(photons)
    X, WI, N = _np3(photons.points()), _np3(photons.wi), _np3(photons.normal)
    phi = np.asarray(photons.flux[0], dtype=np.float64)
    j = dr.arange(mi.UInt32, n)
    free = ~np.asarray(_is_cache_point(j, 4))
    kept = [free] + [free & np.asarray(_kept_at_level(j, lv)) for lv in range(1, level.max() + 1)]
    # Scaled by the map's photon count over the count of the photons read (a level keeps
    # 4^-j of the free photons within binomial noise; 3/4 of all are free, within 0.5 %).
    scale = [n / kl.sum() for kl in kept]
    assert np.allclose(scale, 4.0 / 3.0 * 4.0 ** np.arange(len(kept)), rtol=0.1)
    P, NO = _np3(p), _np3(n_o)
    r2 = np.float64(np.float32(r)) ** 2
    rng = np.random.default_rng(0)
    pick = np.concatenate([rng.choice(np.flatnonzero(level == lv), min(150, (level == lv).sum()),
                                      replace=False) for lv in np.unique(level)])
    tree = cKDTree(X)
    read = np.zeros(len(pick))
    for t, i in enumerate(pick):
        cand = np.array(tree.query_ball_point(P[i], 1.001 * r))
        d2 = ((X[cand] - P[i]) ** 2).sum(1)
        take = (WI[cand] @ NO[i] > 0) & (N[cand] @ NO[i] > 0.5) & kept[level[i]][cand]
        # float32 rounding decides photons within 1e-4 of the edge: E lies between the sums
        # without and with them.
        lo, hi = (phi[cand[take & (d2 <= r2 * (1 + e))]].sum() * scale[level[i]] /
                  (math.pi * r2) for e in (-1e-4, 1e-4))
        read[t] = (take & (d2 <= r2)).sum()
        assert lo * (1 - 2e-5) - 1e-9 <= E[i] <= hi * (1 + 2e-5) + 1e-9, (i, level[i], E[i], lo, hi)
    dense = level[pick] > 0
    # A dense point's ball holds about 2k to 8k photons of its level where the density is
    # even across its cell of 2r; the count averages over the cell, so near the peak (the
    # light's height is 1.4 r) some hold more: up to 13k at this seed, 17k at 100 K paths.
    assert read[dense].max() <= 2 * DENSE_FACTOR * k, read[dense].max()
    assert np.median(read[dense]) >= 1.5 * k


def test_dense_cache_points_estimate_the_disk_average_under_a_point_light(monkeypatch):
    """Thinning is Russian roulette on photons, so a thinned estimate's expectation is the
    fixed-radius one's. (1) Every point's estimate within 5.5σ of E averaged over its disk
    of radius r, here from I h / (ρ² + h²)^{3/2}, σ its photon count's Poisson noise
    (equal-flux photons: the plane's photons all arrive straight from the light). (2) Given
    the photons, the sum of the thinned estimates over a level's points against the sum of
    the unthinned ones (every photon read), within 4.5σ of the thinning's own noise: photon
    j enters that sum with weight a_j (the points whose ball holds it) and is kept with
    probability 1/w, so Var = Σ a_j² (w - 1)."""
    from scipy.spatial import cKDTree
    from conftest import point_over_plane
    import pmint.estimators as est
    I, h, paths = 10.0, 1.0, 100_000
    photons, grid, p, n_o, r, k = _cache_inputs(point_over_plane(I, h, 0.5), paths, 7)
    level = est.dense_levels(p, r, k, 4)
    E = np.asarray(est.cache_irradiance(photons, grid, p, n_o, r, k, 4)[0], dtype=np.float64)
    P = _np3(p)
    rho, phi = np.meshgrid((np.arange(48) + 0.5) / 48 * r, np.arange(48) / 48 * 2 * math.pi)
    w = (rho / rho.sum()).ravel()
    x = P[:, :1] + (rho * np.cos(phi)).ravel()
    y = P[:, 1:2] + (rho * np.sin(phi)).ravel()
    E_avg = (I * h / (x * x + y * y + h * h) ** 1.5 * w).sum(1)
    # Photons carry 4πI / paths; a point reads 3/4 (not cache points) / 4^j of those in its disk.
    count = E_avg * math.pi * r * r * paths / (4 * math.pi * I) * 0.75 / 4.0 ** level
    ok = (np.abs(P[:, :2]).max(1) < 50 - 2 * r) & (count > 30)
    z = (E / E_avg - 1) * np.sqrt(count)
    assert ok.sum() > 5000 and (ok & (level >= 2)).sum() > 500
    assert np.abs(z[ok]).max() < 5.5, np.abs(z[ok]).max()

    monkeypatch.setattr(est, "DENSE_FACTOR", float("inf"))
    assert not est.dense_levels(p, r, k, 4).any()
    E_all = np.asarray(est.cache_irradiance(photons, grid, p, n_o, r, k, 4)[0], dtype=np.float64)
    n = len(photons)
    j = dr.arange(mi.UInt32, n)
    free = ~np.asarray(est._is_cache_point(j, 4))
    X, phi_j = _np3(photons.points()), np.asarray(photons.flux[0], dtype=np.float64)
    tree, rng = cKDTree(X), np.random.default_rng(1)
    for lv in range(1, level.max() + 1):
        pts = np.flatnonzero(level == lv)
        pts = rng.choice(pts, min(400, len(pts)), replace=False)
        kept = free & np.asarray(est._kept_at_level(j, lv))
        wl = free.sum() / kept.sum()
        a = np.zeros(n)
        for i in pts:
            c = np.array(tree.query_ball_point(P[i], r), dtype=np.int64)
            a[c[free[c]]] += phi_j[c[free[c]]] * n / free.sum() / (math.pi * r * r)
        sd = math.sqrt((a * a).sum() * (wl - 1))
        d = E[pts].sum() - E_all[pts].sum()
        assert abs(d) < 4.5 * sd, (lv, d / sd)


def test_cache_irradiance_per_photon_depth_limit():
    """Under max_depth the irradiance cache holds, beside E of all photons, E_m of the
    photons of at most m segments for each limit a final-gather lookup asks for
    (PhotonMapper.cache_limits): each E_m against a brute-force sum over the same photons
    (not cache points, same side, normal within 60°, depth <= m), E itself and E_m of a
    limit no photon reaches bit for bit the cache without limits, and the photonmapper
    builds its cache with those limits."""
    from scipy.spatial import cKDTree
    from pmint.estimators import _is_cache_point, cache_irradiance
    scene = load_scene("cornell-box", res=8)
    photons, grid, p, n_o, r, k = _cache_inputs(scene, 60_000, 3)
    limits = (1, 2, 3, 5, 1000)
    E_all = cache_irradiance(photons, grid, p, n_o, r, k, 4)
    out = cache_irradiance(photons, grid, p, n_o, r, k, 4, limits)
    assert len(out) == len(limits) + 1
    for c in range(3):
        np.testing.assert_array_equal(np.asarray(out[0][c]), np.asarray(E_all[c]))
        np.testing.assert_array_equal(np.asarray(out[-1][c]), np.asarray(E_all[c]))
    out, limits = out[:-1], limits[:-1]
    n = len(photons)
    X, WI, N = _np3(photons.points()), _np3(photons.wi), _np3(photons.normal)
    phi = np.asarray(photons.flux[0], dtype=np.float64)
    depth = np.asarray(photons.depth)
    assert (depth > 5).sum() > 0.05 * n      # every limit leaves photons out
    free = ~np.asarray(_is_cache_point(dr.arange(mi.UInt32, n), 4))
    scale = n / free.sum()
    P, NO = _np3(p), _np3(n_o)
    r2 = np.float64(np.float32(r)) ** 2
    tree = cKDTree(X)
    pick = np.random.default_rng(0).choice(dr.width(p), 300, replace=False)
    for m, E_m in zip(limits, out[1:]):
        E_m = np.asarray(E_m[0], dtype=np.float64)
        assert (E_m[pick] < np.asarray(E_all[0])[pick]).mean() > 0.5
        for i in pick:
            cand = np.array(tree.query_ball_point(P[i], 1.001 * r))
            d2 = ((X[cand] - P[i]) ** 2).sum(1)
            take = (WI[cand] @ NO[i] > 0) & (N[cand] @ NO[i] > 0.5) & free[cand] & \
                (depth[cand] <= m)
            lo, hi = (phi[cand[take & (d2 <= r2 * (1 + e))]].sum() * scale / (math.pi * r2)
                      for e in (-1e-4, 1e-4))
            assert lo * (1 - 2e-5) - 1e-9 <= E_m[i] <= hi * (1 + 2e-5) + 1e-9, (m, i, E_m[i], lo, hi)
    with pytest.raises(ValueError, match="limits"):
        cache_irradiance(photons, grid, p, n_o, r, k, 4, (0,))

    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000, "caustic_photons": 0,
                       "max_depth": 6})
    maps = pm.build_maps(scene, 1)
    cache = maps["irradiance_cache"]
    assert pm._limited and pm.stats["cache_limits"] == cache.limits
    assert cache.limits == tuple(range(max(1, pm.limit_reach()), 5)) == (1, 2, 3, 4)
    m = len(cache)
    assert dr.width(cache.level_codes) == 5 * m
    assert cache.deepest == int(dr.max(maps["global_map"].depth)[0]) <= 5
    np.testing.assert_array_equal(np.asarray(cache.level_codes)[4 * m:],
                                  np.asarray(cache.irradiance_code))


def test_cache_lookup_per_lane_limits():
    """cache_lookup with a photon-depth limit per query (the photonmapper's stages mix walk
    depths in one batch) gives each lane what the lookup of its limit alone gives, bit for
    bit; a limit at or above the deepest photon is E of all photons, and a lane whose limit
    the cache lacks (0) finds nothing (an int one raises)."""
    from pmint.estimators import cache_lookup
    scene = load_scene("cornell-box", res=8)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000, "caustic_photons": 0,
                       "max_depth": 7})
    maps = pm.build_maps(scene, 2)
    cache = maps["irradiance_cache"]
    assert cache.limits == (1, 2, 3, 4, 5) and cache.deepest == 6
    q = cache.points()
    nq = cache.normal
    n = dr.width(q)
    choices = np.array([0, 1, 2, 3, 4, 5, 6, 9])
    lim_np = choices[np.random.default_rng(1).integers(0, len(choices), n)]
    E, w = cache_lookup(cache, q, nq, True, mi.UInt32(lim_np.astype(np.uint32)))
    E, w = np.asarray(E), np.asarray(w)
    assert (w[lim_np == 0] == 0).all() and (E[:, lim_np == 0] == 0).all()
    for m in (1, 2, 3, 4, 5, 6, 9):
        E_m, w_m = cache_lookup(cache, q, nq, True, m if m in cache.limits else None)
        sel = lim_np == m
        assert sel.sum() > 100
        np.testing.assert_array_equal(E[:, sel], np.asarray(E_m)[:, sel])
        np.testing.assert_array_equal(w[sel], np.asarray(w_m)[sel])
        assert (w[sel] > 0).mean() > 0.9
    E_1 = np.asarray(cache_lookup(cache, q, nq, True, 1)[0])
    assert (E_1[0] < np.asarray(cache_lookup(cache, q, nq, True, None)[0])[0]).mean() > 0.5
    with pytest.raises(ValueError, match="photon-depth limit 0"):
        cache_lookup(cache, q, nq, True, 0)


def test_cache_points_at_mean_density_read_every_photon():
    """The Cornell box's photons (mean density within a factor ~3) meet no thinning: the
    irradiance cache is the one fixed-radius pass, as before dense levels existed."""
    from pmint.estimators import dense_levels
    _, _, p, _, r, k = _cache_inputs(load_scene("cornell-box", res=8), 100_000, 2)
    assert not dense_levels(p, r, k, 4).any()


def test_cache_irradiance_of_no_point_and_of_a_tiny_map():
    """No cache point gives an empty result; in a map of 6 photons at one spot, under 40
    cache points (dense against k = 1: level 2) the level keeps photon 1 (read, scaled 6x),
    under 160 (level 3) none (then every photon that is not a cache point is read)."""
    from conftest import point_over_plane
    import pmint.estimators as est
    from pmint.search.grid import HashGrid
    photons, grid, p, n_o, r, k = _cache_inputs(point_over_plane(10.0, 1.0, 0.5), 2_000, 1)
    assert dr.width(est.cache_irradiance(photons, grid, mi.Point3f(), mi.Normal3f(), r, k, 4)) == 0
    branches = set()
    size = 6
    for m in (40, 160):
        few = photons.take(dr.arange(mi.UInt32, size))
        few.position = dr.zeros(mi.Point3f, size)
        g = HashGrid(few.position, 2 * r, index=False)
        few = few.in_grid_order(g)
        q, n_q = dr.zeros(mi.Point3f, m), mi.Normal3f(0.0, 0.0, 1.0) + dr.zeros(mi.Normal3f, m)
        level = est.dense_levels(q, r, 1, 4)
        assert (level == level[0]).all() and level[0] == (2 if m == 40 else 3)
        j = dr.arange(mi.UInt32, size)
        read = ~np.asarray(est._is_cache_point(j, 4))
        kept = read & np.asarray(est._kept_at_level(j, int(level[0])))
        branches.add(bool(kept.any()))
        read = kept if kept.any() else read
        E = np.asarray(est.cache_irradiance(few, g, q, n_q, r, 1, 4)[0])
        ref = np.asarray(few.flux[0])[read].sum() * size / read.sum() / (math.pi * r * r)
        np.testing.assert_allclose(E, ref, rtol=1e-5)
    assert branches == {True, False}


def test_shading_in_chunks_covers_every_vertex_once(monkeypatch):
    """PhotonMapper.shade runs a batch's vertices in chunks of MAX_LANES / samples lanes (the
    first at a plain arange, later ones at opaque offsets: util.arange): with 8-lane chunks
    over the hits of 101 rays, each vertex gets its own estimate back, once."""
    import pmint.integrators.photonmapper as PM
    scene = load_scene("cornell-box", res=8)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 2_000, "caustic_photons": 0})
    maps = pm.build_maps(scene, 0)
    rng = np.random.default_rng(2)
    o = mi.Point3f(0.0, 0.2, 0.0) + dr.zeros(mi.Point3f, 101)   # inside the box
    d = dr.normalize(mi.Vector3f(*(mi.Float(rng.normal(size=101).astype(np.float32))
                                   for _ in range(3))))
    si = scene.ray_intersect(mi.Ray3f(o, d))
    si = dr.gather(mi.SurfaceInteraction3f, si, dr.compress(si.is_valid()))   # (the open front)
    assert dr.width(si.p) > 40
    def mark(s):
        return mi.Spectrum(s.p.x, s.p.y, s.p.z)

    def zero(s):
        return dr.zeros(mi.Spectrum, dr.width(s.p))

    monkeypatch.setattr(pm, "direct", lambda scene, s, seed, medium=None: mark(s))
    monkeypatch.setattr(pm, "estimate", lambda maps, which, s, *a, **k: zero(s))
    monkeypatch.setattr(pm, "final_gathering", lambda scene, maps, s, *a, **k: zero(s))
    monkeypatch.setattr(PM, "MAX_LANES", 8 * max(pm.direct_samples, pm.glossy_samples, 1))
    out = pm.shade(scene, maps, si, 0)
    np.testing.assert_array_equal(np.array(out), np.array(mark(si)))


@pytest.mark.parametrize("max_depth", [-1, 10])
def test_second_render_compiles_no_kernel(max_depth):
    """A second render (another seed: other photon counts, cache sizes, irradiance scale and
    walk lengths; other spp: other batch widths) reuses every kernel of the first, on a scene
    with glass, mirrors and final gathering through them: no count, size or scale is baked
    into a kernel; under max_depth 10 neither the longest photon nor the cache's levels.
    Compared by IR hash (Dr.Jit's cache_hit is also true for kernels an earlier process
    left in its disk cache)."""
    import gc
    gc.collect()
    scene = load_scene("cornell-box-spheres", res=8)
    # 40 K global photons: dense enough that the fixed radius of the gather's direct
    # estimates is the density radius, which the stored photon count (the seed) sets, not
    # the global_lookup_radius cap (at 6 K it was the cap, and a radius baked in as a
    # literal, one compile per render, went unseen).
    props = {"type": "photonmapper", "global_photons": 40_000, "caustic_photons": 6_000,
             "max_depth": max_depth}
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        mi.render(scene, integrator=mi.load_dict(props), spp=3, seed=0)
        first = {k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT}
        mi.render(scene, integrator=mi.load_dict(props), spp=5, seed=1)
        new = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT
               and k["size"] > 1 and k["hash"] not in first]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert first
    assert not new, [(k["size"], k["operation_count"]) for k in new]


def _plastic_floor_room():
    """A smooth plastic floor (diffuse and delta lobes: Jensen's split shades it and follows
    its specular lobe) in front of a diffuse wall and under an area light, a glass sphere on it."""
    T = mi.ScalarTransform4f
    diffuse = lambda v: {"type": "diffuse", "reflectance": {"type": "rgb", "value": v}}
    return mi.load_dict({
        "type": "scene",
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(2.0),
                  "bsdf": {"type": "plastic", "diffuse_reflectance": {"type": "rgb",
                                                                      "value": [0.5, 0.3, 0.2]}}},
        "wall": {"type": "rectangle", "to_world": T().translate([0, 1, -2]).scale(2.0),
                 "bsdf": diffuse([0.2, 0.6, 0.3])},
        "ball": {"type": "sphere", "center": [0.5, 0.4, 0.3], "radius": 0.4,
                 "bsdf": {"type": "dielectric"}},
        "light": {"type": "rectangle", "to_world": T().translate([0, 2.5, 0]).rotate(
                      [1, 0, 0], 90).scale(0.6),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 8.0}}},
        "sensor": {"type": "perspective", "fov": 50,
                   "to_world": T().look_at(origin=[0, 1.2, 4], target=[0, 0.3, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16,
                            "rfilter": {"type": "box"}}},
    })


@pytest.mark.parametrize("name,max_depth", [("plastic-floor", -1), ("cornell-box-spheres", -1),
                                            ("plastic-floor", 4), ("cornell-box-spheres", 7),
                                            ("pool", 6)])
def test_camera_stages_match_the_wavefront_walk(name, max_depth):
    """The camera pass as symbolic loops (camera_stages: to the first non-delta vertex, a
    shading batch, and on through the delta lobes of vertices that have both: the smooth
    plastic floor, in a second stage) estimates what the wavefront walk does: per-pixel means of
    the two over the same photon maps agree within their standard errors (the shading draws
    other random numbers). Under a max_depth that leaves photons out, the stages' batches
    mix walk depths, so each vertex, final-gather hit and chain vertex carries its own
    photon-depth limit (per-lane cache levels): the same estimates as the wavefront's
    batches of one limit each (max_depth 4 on the plastic floor: walk depth 3 reaches
    vertices with no segment left, which the stages drop)."""
    from pmint.integrators.common import Film
    scene = _plastic_floor_room() if name == "plastic-floor" else load_scene(name, res=16)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000,
                       "caustic_photons": 20_000, "max_depth": max_depth})
    maps = pm.build_maps(scene, 1)
    assert pm._limited == (max_depth != -1)
    film = Film(scene.sensors()[0])
    count = 1024
    out = {}
    for loops in (True, False):
        pm._chain_loops = loops
        L, _ = pm.camera_pass(scene, film, maps, 7, 0, count)
        L = np.array(L).reshape(3, film.n_pixels, count)
        out[loops] = (L.mean(-1), L.var(-1, ddof=1) / count)
    (m1, v1), (m2, v2) = out[True], out[False]
    lit = (v1 + v2) > 0
    z = (m1 - m2)[lit] / np.sqrt(v1 + v2)[lit]
    assert lit.sum() > 0.5 * lit.size
    assert np.abs(z).max() < 5.0, np.abs(z).max()
    # and the image means, within 3 standard errors
    zs = (m1 - m2).sum(axis=1) / np.sqrt((v1 + v2).sum(axis=1))
    assert np.abs(zs).max() < 3.0, zs


@pytest.mark.parametrize("name", ["cornell-box-spheres", "pool"])
def test_stages_under_a_limit_equal_the_walk_without_final_gathering(name):
    """Without final gathering the shading draws no random numbers (the global and caustic
    maps' k-NN estimates at each vertex) and the delta chains draw the same ones in both
    walks, so the stages' per-lane photon-depth limits must give, lane by lane, what the
    wavefront walk's one limit per walk depth gives (max_depth 6: limits 5 down to 1 along
    the glass and water chains; walk depth 5 reaches vertices with none left), up to the
    order of float additions. An off-by-one camera limit fails it on 6-45 % of the values."""
    from pmint.integrators.common import Film
    scene = load_scene(name, res=16)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000,
                       "caustic_photons": 20_000, "max_depth": 6, "final_gather": False})
    maps = pm.build_maps(scene, 1)
    assert pm._limited
    film = Film(scene.sensors()[0])
    out = {}
    for loops in (True, False):
        pm._chain_loops = loops
        out[loops] = np.array(pm.camera_pass(scene, film, maps, 7, 0, 16)[0])
    np.testing.assert_allclose(out[True], out[False], rtol=1e-5, atol=1e-7)
    assert out[True].mean() > 0


@pytest.mark.parametrize("loops", [True, False])
def test_limit_reach_is_the_smallest_photon_depth_limit_the_shading_uses(monkeypatch, loops):
    """limit_reach (below which no stored photon may be for max_depth to limit nothing) is
    the smallest photon-depth limit any estimate of a limited camera pass asks for: the
    deepest camera vertex's final-gather hit at the end of its longest delta chain
    (max_specular_depth 2 on the glass/mirror box, where such chains occur)."""
    from pmint.integrators.common import Film
    from pmint.integrators.photonmapper import PhotonMapper
    scene = load_scene("cornell-box-spheres", res=16)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000,
                       "caustic_photons": 20_000, "max_depth": 30, "max_specular_depth": 2,
                       "gather_lookup": "radius"})
    maps = pm.build_maps(scene, 1)
    pm._limited = True        # (here the photons are short enough for it to be off)
    pm._chain_loops = loops
    seen = []
    estimate = PhotonMapper.estimate

    def spy(self, maps, which, si, active=True, gather=False, photon_depth=None):
        if isinstance(photon_depth, mi.UInt32):   # (the loops: one limit per lane)
            on = np.asarray(active & dr.full(mi.Bool, True, dr.width(photon_depth)))
            seen.extend(np.unique(np.asarray(photon_depth)[on]).tolist())
        else:
            seen.append(photon_depth)
        return estimate(self, maps, which, si, active, gather, photon_depth)
    monkeypatch.setattr(PhotonMapper, "estimate", spy)
    pm.camera_pass(scene, Film(scene.sensors()[0]), maps, 7, 0, 256)
    assert None not in seen
    assert min(seen) == pm.limit_reach() == 30 - 2 - 2 - 2


def test_a_max_depth_no_photon_reaches_limits_nothing():
    """max_depth 64 (the scenes' own) on the glass/mirror box: no stored photon is long
    enough for any estimate's limit to leave it out, so the render is the unlimited one
    (irradiance cache, symbolic loops) and says so; max_depth 12 still limits (a cache of
    per-limit irradiance, each shaded vertex with its own limit in the loops)."""
    scene = load_scene("cornell-box-spheres", res=16)
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000,
                       "caustic_photons": 20_000, "max_depth": 64})
    maps = pm.build_maps(scene, 1)
    assert not pm._limited and pm.chain_loops() and pm.segments_left(3) is None
    assert maps["irradiance_cache"] is not None
    assert "excludes no path" in pm.stats["left_out"]["depth_limits"]
    deepest = max(int(np.array(maps[m].depth).max()) for m in ("global_map", "caustic_map"))
    assert deepest <= pm.limit_reach() == 64 - 8 - 8 - 2
    pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000,
                       "caustic_photons": 20_000, "max_depth": 12})
    maps = pm.build_maps(scene, 1)
    assert pm._limited and pm.chain_loops() and pm.segments_left(3) == 9
    assert "depth_limits" not in pm.stats["left_out"]
    assert maps["irradiance_cache"].limits == pm.cache_limits() == tuple(range(1, 11))


def test_packed_irradiance_cache_renders_bit_for_bit(monkeypatch):
    """An irradiance cache whose normal codes ride in its grid's packets (HashGrid.pack,
    search.grid.PACKED_POINTS) renders what the unpacked cache renders, bit for bit, and
    keeps its points and normals readable."""
    import pmint.search.grid as G
    scene = load_scene("cornell-box-spheres", res=24)
    imgs, caches = [], []
    for packs in (True, False):
        monkeypatch.setattr(G, "PACKED_POINTS", packs)
        pm = mi.load_dict({"type": "photonmapper", "global_photons": 20_000,
                           "caustic_photons": 5_000})
        imgs.append(np.array(mi.render(scene, integrator=pm, spp=2, seed=3)))
        cache = pm.build_maps(scene, 3)["irradiance_cache"]
        assert cache.packed == packs and (cache.position is None) == packs
        caches.append([np.array(x) for x in (cache.points().x, cache.normal_codes(),
                                              cache.irradiance_code)])
    assert imgs[0].mean() > 0
    np.testing.assert_array_equal(imgs[0], imgs[1])
    for a, b in zip(*caches):
        np.testing.assert_array_equal(a, b)
