"""Participating media (issue 13): the transport layer (tracing/media.py), volume photons
(tracing/photons.py) and sppm/ppm with volume visible points (integrators/sppm_media.py).

Analytic checks first (energy of the volume photons in an infinite medium, transmittance,
free-flight survival), then the integrators against Mitsuba's ``volpath`` with tolerances
from the measured spread over seeds, error falling with iterations, a furnace, and stiff
media (no NaN). The analytic single-scattering check is in test_media_analytic.py.
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from scipy import stats

import pmint  # noqa: F401
from pmint.tracing import media as M
from pmint.tracing.photons import trace_photons

def T():
    return mi.ScalarTransform4f()


def _grid_medium(value, scale, size=100.0, res=4, empty_half=False):
    g = np.full((res, res, res, 1), value, dtype=np.float32)
    if empty_half:
        g[:, :, : res // 2] = 0.0          # empty space in half the grid (x < centre)
    return {"type": "heterogeneous", "id": "fog", "scale": scale, "albedo": 0.5,
            "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(g),
                        "to_world": T().translate([-size / 2] * 3).scale(size)}}


def _infinite(medium: dict, light=None) -> mi.Scene:
    """A point light in an unbounded medium (the sensor's too), no surfaces."""
    ref = {"type": "ref", "id": "fog"}
    return mi.load_dict({
        "type": "scene", "fog": medium,
        "sensor": {"type": "perspective", "medium": ref,
                   "film": {"type": "hdrfilm", "width": 4, "height": 4}},
        "light": light or {"type": "point", "position": [0, 0, 0], "intensity": 1.0, "medium": ref}})


# ---------------------------------------------------------------------- photon tracer
@pytest.mark.parametrize("kind", ["homogeneous", "heterogeneous"])
def test_volume_photon_energy_in_an_infinite_medium(kind):
    """Σ Φ_p of the volume photons = Φ a / (1 - a) (the scattered flux Φ σ_s Tr/p, a
    geometric series of scatterings), mean depth 1 / (1 - a)."""
    sigma, albedo = 2.0, 0.5
    med = ({"type": "homogeneous", "id": "fog", "sigma_t": sigma, "albedo": albedo}
           if kind == "homogeneous" else _grid_medium(1.0, sigma))
    scene = _infinite(med)
    n = 100_000
    pm = trace_photons(scene, n, seed=3)
    assert len(pm) == 0 and pm.volume is not None
    flux = np.array(pm.volume.flux)[0]
    depth = np.array(pm.volume.depth)
    # Russian roulette with q = albedo keeps every record's flux at Φ a / N: the noise is
    # in the number K of records per path, geometric with var K = a / (1 - a)².
    expected = 4 * math.pi * albedo / (1 - albedo)
    total = flux.sum()
    se = flux.mean() * math.sqrt(n * albedo / (1 - albedo) ** 2)
    assert abs(total - expected) < 4 * se, (total, expected, se)
    assert np.allclose(flux, 4 * math.pi * albedo / n, rtol=0.02)
    assert depth.mean() == pytest.approx(1.0 / (1.0 - albedo), rel=0.02)
    assert np.isfinite(flux).all()


def test_no_volume_map_without_media():
    scene = mi.load_dict(mi.cornell_box())
    assert not M.scene_media(scene)
    pm = trace_photons(scene, 1000, seed=1)
    assert pm.volume is None and len(pm) > 0


def test_area_light_emits_into_its_shapes_exterior_medium():
    scene = mi.load_dict({"type": "scene", "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 1.0},
                          "light": {"type": "sphere", "emitter": {"type": "area"},
                                    "exterior": {"type": "ref", "id": "fog"}},
                          "pt": {"type": "point", "position": [3, 0, 0]}})
    med = M.emitter_media(scene)
    kinds = sorted(type(m).__name__ if m is not None else "None" for m in med)
    assert kinds == ["Medium", "None"], kinds


# ---------------------------------------------------------------------- transmittance, free flight
def _rays(n, d=(1.0, 0.0, 0.0)):
    o = dr.zeros(mi.Point3f, n)
    return o, dr.zeros(mi.Vector3f, n) + mi.Vector3f(*d)


@pytest.mark.parametrize("kind", ["homogeneous", "heterogeneous"])
def test_transmittance_is_exp_minus_sigma_t_d(kind):
    sigma = 1.5
    med = ({"type": "homogeneous", "id": "fog", "sigma_t": sigma, "albedo": 0.5}
           if kind == "homogeneous" else _grid_medium(1.0, sigma))
    scene = _infinite(med)
    media = M.scene_media(scene)
    n = 1 << 16
    o, d = _rays(n)
    dist = mi.Float(np.linspace(0.01, 3.0, n).astype(np.float32))
    pcg = mi.PCG32(n)
    medium = M.sensor_medium(scene.sensors()[0], n)
    tr = np.array(M.transmittance(scene, o, d, dist, medium, pcg, dr.zeros(mi.UInt32, n), True,
                                  media, False))[0]
    exact = np.exp(-sigma * np.array(dist))
    if kind == "homogeneous":
        assert np.allclose(tr, exact, rtol=1e-5, atol=1e-7)
    else:
        # ratio tracking with a majorant equal to σ_t: exact too (σ_n = 0 stops at the
        # first collision, tr 0 or 1 per lane) -> unbiased, compare in bins
        b = 16
        got, want = tr.reshape(b, -1).mean(1), exact.reshape(b, -1).mean(1)
        se = np.sqrt(want * (1 - want) / (n // b)) + 1e-9
        assert (np.abs(got - want) < 5 * se).all(), (got, want)


def test_ratio_tracking_through_empty_space():
    """A grid medium whose half along the ray is empty: Tr = exp(-σ d_filled)."""
    sigma = 2.0
    scene = _infinite(_grid_medium(1.0, sigma, size=4.0, res=8, empty_half=True))
    media = M.scene_media(scene)
    assert media.heterogeneous
    n = 1 << 16
    o = dr.zeros(mi.Point3f, n) + mi.Point3f(-1.9, 0.1, 0.1)
    d = dr.zeros(mi.Vector3f, n) + mi.Vector3f(1.0, 0.0, 0.0)
    pcg = mi.PCG32(n)
    medium = M.sensor_medium(scene.sensors()[0], n)
    tr = np.array(M.transmittance(scene, o, d, mi.Float(3.0), medium, pcg, dr.zeros(mi.UInt32, n),
                                  True, media, False))[0]
    # empty for x < 0 (trilinear ramp over one voxel: 0.25 wide from x = -0.25 to 0.25)
    want = math.exp(-sigma * 1.1)
    assert tr.mean() == pytest.approx(want, rel=0.03)


def test_free_flight_survival_and_weights():
    """P(reach the surface at distance t) = exp(-σ_t t) with weight Tr/p = 1 (gray)."""
    sigma, t = 0.7, 1.3
    scene = _infinite({"type": "homogeneous", "id": "fog", "sigma_t": sigma, "albedo": 0.9})
    n = 1 << 18
    o, d = _rays(n)
    ray = mi.Ray3f(o, d)
    medium = M.sensor_medium(scene.sensors()[0], n)
    mei, scattered, w = M.free_flight(medium, ray, mi.Float(t), mi.PCG32(n), dr.zeros(mi.UInt32, n),
                                      True, False)
    sc, w = np.array(scattered), np.array(w)[0]
    p = math.exp(-sigma * t)
    assert (1 - sc.mean()) == pytest.approx(p, abs=5 * math.sqrt(p * (1 - p) / n))
    assert np.allclose(w[~sc], 1.0, rtol=1e-5)
    assert np.allclose(w[sc], 1.0 / sigma, rtol=1e-5)
    ts = np.array(mei.t)[sc]
    assert (ts < t).all() and (ts >= 0).all()


# ---------------------------------------------------------------------- sppm / ppm vs volpath
def fog_box(res=16, sigma=0.3, albedo=0.8, het=False, hg=None) -> dict:
    d = mi.cornell_box()
    fog = {"type": "homogeneous", "sigma_t": sigma, "albedo": albedo, "id": "fog"}
    if het:
        g = np.full((8, 8, 8, 1), 1.0, dtype=np.float32)
        g[:, :, :4] = 0.1                          # thin in one half
        fog = {"type": "heterogeneous", "id": "fog", "scale": 2 * sigma, "albedo": albedo,
               "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(g),
                           "to_world": T().translate([-1.0, -1.0, -1.0]).scale(2.0)}}
    if hg is not None:
        fog["phase"] = {"type": "hg", "g": hg}
    d["fog"] = fog
    d["sensor"]["medium"] = {"type": "ref", "id": "fog"}
    d["light"]["exterior"] = {"type": "ref", "id": "fog"}
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = res
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    return d


def _means(scene, props, seeds, spp=None):
    """Image means of ``seeds`` independent renders."""
    out = []
    for s in range(seeds):
        integ = mi.load_dict(props)
        img = np.array(mi.render(scene, integrator=integ, seed=s, spp=spp or 0))[..., :3]
        assert np.isfinite(img).all()
        out.append(img.mean())
    return np.array(out)


def _iteration_means(scene, props, seeds=2, blocks=None):
    """Global radius mode: the image mean of every iteration (independent given its index:
    x_i = i m_i - (i - 1) m_(i-1) from the running means m_i), over ``seeds`` renders. Their
    spread also holds the change of the expectation with the radius: conservative.
    ``blocks`` b: per iteration the b x b block means (iterations x b²) instead."""
    out = []
    for s in range(seeds):
        integ = mi.load_dict({**props, "radius_mode": "global"})
        m = []

        def keep(i, snap, st):
            img = np.array(snap(), dtype=np.float64)[..., :3].mean(axis=-1)
            if blocks is None:
                m.append([img.mean()])
            else:
                h, w = img.shape
                m.append(img.reshape(blocks, h // blocks, blocks, w // blocks).mean(axis=(1, 3)).ravel())
        integ.callback = keep
        mi.render(scene, integrator=integ, seed=s)
        m = np.array(m)
        k = np.arange(1, len(m) + 1)[:, None]
        out.extend(k * m - np.concatenate([np.zeros((1, m.shape[1])), (k * m)[:-1]]))
    out = np.array(out)
    return out[:, 0] if blocks is None else out


_REF = {}


def _volpath(key, scene, depth):
    if key not in _REF:
        _REF[key] = _means(scene, {"type": "volpath", "max_depth": depth, "hide_emitters": True},
                           16, spp=512)
    return _REF[key]


#: Per comparison (a t-test on means with the Welch-Satterthwaite degrees of freedom).
MEDIA_ALPHA = 1e-3


def _agree(ref, got, bias):
    """(difference, tolerance, description): t(1 - α/2, ν) · se + bias · |ref|."""
    v_r, v_g = ref.var(ddof=1) / len(ref), got.var(ddof=1) / len(got)
    se = math.sqrt(v_r + v_g)
    dof = (v_r + v_g) ** 2 / (v_r ** 2 / (len(ref) - 1) + v_g ** 2 / (len(got) - 1))
    t = stats.t.ppf(1 - MEDIA_ALPHA / 2, dof)
    diff = abs(got.mean() - ref.mean())
    return diff, t * se + bias * abs(ref.mean()), f"{got.mean():.5g} vs {ref.mean():.5g} " \
        f"(rel {got.mean() / ref.mean() - 1:+.2%}, se {se / ref.mean():.2%}, t {t:.2f})"


#: Relative bias of the image mean at settings like those below (16 iterations of 50 K photon
#: paths at 16x16), measured over 16 seeds on 2026-12-15 against volpath (16 x 2048 spp):
#: homogeneous fog box -1.9 % (se 1.0 %) in the global mode, -1.9 % (0.7 %) with
#: direct=photons, ppm -2.6 % (2.8 %); heterogeneous +0.2 % (1.1 %), hg -1.9 % (1.1 %).
#: Photon density in a ball that reaches through a wall is underestimated there (the ball's
#: volume outside the medium holds no photons): a bias that shrinks with the radius. The
#: single-scattering case below: direct=emitter +0.15 % (0.55 %), direct=photons -0.2 %
#: (0.8 %; +2.4 % with the bounding-box radius used before the pilot pass).
MEDIA_BIAS = 0.03


@pytest.mark.parametrize("case", ["homogeneous", "heterogeneous", "hg"])
def test_sppm_agrees_with_volpath_in_a_fog_box(case):
    d = fog_box(res=24, het=case == "heterogeneous", hg=0.6 if case == "hg" else None)
    scene = mi.load_dict(d)
    ref = _volpath(case + "24", scene, 6)
    # 2 x 40 independent iterations: the image mean's standard error ~2 %
    got = _iteration_means(scene, {"type": "sppm", "max_depth": 6, "photon_count": 30_000,
                                   "iterations": 40, "hide_emitters": True}, seeds=2)
    diff, tol, desc = _agree(ref, got, MEDIA_BIAS)
    assert diff <= tol, desc


def test_ppm_and_photon_direct_agree_with_volpath():
    """Per-pixel statistics (ppm; sppm with direct=photons, where the volume photons carry
    single scattering too): 8 independent renders each (standard error of the image mean
    ~2-3 %, so this catches errors of ~15 % and more: the global-mode test above is the
    sharp one)."""
    scene = mi.load_dict(fog_box())
    ref = _volpath("homogeneous", scene, 6)
    for props in ({"type": "ppm", "photon_count": 30_000, "iterations": 12},
                  {"type": "sppm", "photon_count": 30_000, "iterations": 12, "direct": "photons"}):
        got = _means(scene, {**props, "max_depth": 6, "hide_emitters": True}, 8)
        diff, tol, desc = _agree(ref, got, MEDIA_BIAS)
        assert diff <= tol, f"{props['type']}: {desc}"


#: photonmapper (beam radiance estimate): relative bias of the image mean at the settings of
#: the test below (50 K global + 50 K volume photon paths, 24x24, 4 seeds x 2 spp), measured
#: 2026-12-21 against volpath (8 x 512 spp): homogeneous -1.6 % (se 0.4 %), heterogeneous
#: -1.2 % (0.3 %), hg -3.4 % (0.3 %; -1.8 % with 200 K photons: the spheres shrink). The
#: spheres of photons near a wall reach through it, as sppm's balls do.
PM_MEDIA_BIAS = 0.05
PM_SMALL = {"type": "photonmapper", "max_depth": 6, "global_photons": 50_000,
            "caustic_photons": 0, "volume_photons": 50_000, "hide_emitters": True}


@pytest.mark.parametrize("case", ["homogeneous", "hg"])
def test_photonmapper_agrees_with_volpath_in_a_fog_box(case):
    """(Heterogeneous media: the support matrix's gridvolume line, against volpath.)"""
    d = fog_box(res=24, het=case == "heterogeneous", hg=0.6 if case == "hg" else None)
    scene = mi.load_dict(d)
    ref = _volpath(case + "24", scene, 6)
    got = _means(scene, PM_SMALL, 4, spp=2)
    diff, tol, desc = _agree(ref, got, PM_MEDIA_BIAS)
    assert diff <= tol, desc
    integ = mi.load_dict(PM_SMALL)
    mi.render(scene, integrator=integ, spp=1)
    assert integ.stats["volume_photons_stored"] > 0 and integ.stats["volume_radius_median"] > 0


def test_volume_map_radii_are_the_brute_force_knn():
    """build_volume_map's radii (its pilot and rounds of growing radii over grids of their
    own cells) against scipy's k-d tree: the distance to the k-th nearest volume photon,
    itself included, or r_max where fewer than k lie within it; coincident photons get a
    tiny sphere. Points: a dense cluster, a sparse spread, far loners, 20 copies of one."""
    from scipy.spatial import cKDTree
    from pmint.integrators.photonmapper_media import build_volume_map
    from pmint.tracing.photons import PhotonMap
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.normal(0.5, 0.01, (20_000, 3)), rng.random((5_000, 3)),
                          rng.random((50, 3)) * 40 + 5, np.full((20, 3), 0.25)]).astype(np.float32)
    n, k, r_max = len(pts), 16, 0.08
    flux_t = mi.Float if dr.size_v(mi.Spectrum) == 1 else mi.UInt32
    pv = PhotonMap(mi.Point3f(*pts.T), dr.zeros(flux_t, n), dr.zeros(mi.UInt32, n),
                   dr.arange(mi.UInt32, n), n_paths=n)
    vm = build_volume_map(pv, k, r_max)
    # The map is in grid order; nd_code (here the input index) says where each photon came from.
    src = np.array(vm.photons.nd_code)
    got = np.empty(n)
    got[src] = np.array(vm.beams.radii)
    d = cKDTree(pts.astype(np.float64)).query(pts.astype(np.float64), k=k)[0][:, -1]
    want = np.where(d <= r_max, d, r_max)
    same = np.all(pts == pts[-1], axis=1)
    assert np.allclose(got[~same], want[~same], rtol=1e-5, atol=1e-7)
    assert np.all((got[same] > 0) & (got[same] < 1e-5))
    assert (want[~same] < r_max).mean() > 0.5 and (want == r_max).sum() > 1000   # both kinds


@pytest.mark.parametrize("het", [False, True], ids=["homogeneous", "heterogeneous"])
def test_photonmapper_compiles_no_kernel_in_a_second_render(het):
    """A second render of a media scene (another seed: other photon and sphere counts, other
    batch sizes) reuses every kernel of the first: no size or radius baked into one."""
    import gc
    gc.collect()   # (as in test_no_kernel_compiled_after_the_first_iteration)
    scene = mi.load_dict(fog_box(res=8, het=het))
    props = {**PM_SMALL, "global_photons": 10_000, "volume_photons": 10_000}
    # Compared by IR hash (as render_utils.assert_no_kernels_after_first_iteration): Dr.Jit's
    # cache_hit is also true for a kernel an earlier process left in the disk cache, so a
    # size baked into a kernel went unseen wherever an earlier run had met that size.
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        mi.render(scene, integrator=mi.load_dict(props), spp=1, seed=0)
        first = {k["hash"] for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT}
        mi.render(scene, integrator=mi.load_dict(props), spp=1, seed=1)
        new = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT
               and k["size"] > 1 and k["hash"] not in first]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert not new, [(k.get("size"), k.get("operation_count")) for k in new]


def test_photonmapper_single_scattering_converges_to_quadrature():
    """The beam radiance estimate alone (max_depth 2: camera -> one medium scattering ->
    light; no surface map in a black enclosure): the image converges to the closed-form
    single-scattering image as the volume photons grow (per-pixel RMSE falls, bias and
    noise shrink with the spheres), and its mean is within the measured bias (+2.7 % se
    1.3 % at 100 K paths, 0.0 % se 0.6 % at 400 K, 8 seeds each)."""
    import media_analytic as A
    cfg = dict(light=(1.2, 0.4, 1.2), origin=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0),
               up=(0.0, 1.0, 0.0), fov=60.0, res=12)
    exact = A.single_scatter_image(0.4, 0.5, 10.0, subpixels=8, enclosure_radius=4.0, **cfg)
    scene = mi.load_dict(A.single_scatter_scene(0.4, 0.5, 10.0, enclosure_radius=4.0, **cfg))
    rmse, means = [], []
    for n in (20_000, 200_000):
        integ = mi.load_dict({"type": "photonmapper", "max_depth": 2, "volume_photons": n,
                              "volume_direct": "photons"})
        img = np.array(mi.render(scene, integrator=integ, spp=1, seed=3), dtype=np.float64)[..., :3]
        assert np.isfinite(img).all()
        rmse.append(float(np.sqrt(np.mean((img - exact) ** 2))))
        means.append(img.mean() / exact.mean())
    # k-NN spheres: a ray crosses ~N^(1/3) of them, so the per-pixel noise falls as N^(-1/6)
    # (0.68x for 10x the photons; measured 0.73x with the bias)
    assert rmse[1] < 0.85 * rmse[0], rmse
    assert abs(means[1] - 1) < 0.04, means


def test_photonmapper_single_scattering_by_emitter_sampling_is_unbiased():
    """volume_direct=emitter: single scattering along camera rays by one
    free flight and emitter sampling per segment, no photons (max_depth 2): the image mean
    agrees with the closed form within the t-test alone (8 seeds)."""
    import media_analytic as A
    cfg = dict(light=(1.2, 0.4, 1.2), origin=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0),
               up=(0.0, 1.0, 0.0), fov=60.0, res=12)
    exact = A.single_scatter_image(0.4, 0.5, 10.0, subpixels=8, enclosure_radius=4.0, **cfg)
    scene = mi.load_dict(A.single_scatter_scene(0.4, 0.5, 10.0, enclosure_radius=4.0, **cfg))
    got = _means(scene, {"type": "photonmapper", "max_depth": 2, "volume_photons": 1000,
                         "volume_direct": "emitter"}, 8, spp=16)
    want = float(exact.mean())
    se = got.std(ddof=1) / math.sqrt(len(got))
    t = stats.t.ppf(1 - MEDIA_ALPHA / 2, len(got) - 1)
    assert abs(got.mean() - want) <= t * se, \
        f"{got.mean():.5g} vs exact {want:.5g} (rel {got.mean() / want - 1:+.2%}, se {se / want:.2%})"
    assert se < 0.02 * want


def test_a_medium_only_the_camera_is_in_is_refused():
    """A sensor medium that no shape or emitter references: only camera paths would travel
    in it (Mitsuba's paths carry their medium), photons never; the photon integrators say
    so, naming the medium and the sensor, instead of rendering it without its light."""
    d = fog_box(res=8)
    d["light"].pop("exterior")
    scene = mi.load_dict(d)
    for name in ("photonmapper", "sppm", "ppm"):
        with pytest.raises(Exception) as err:
            mi.render(scene, integrator=mi.load_dict({"type": name}), spp=1)
        msg = repr(err.value) + repr(err.value.__cause__)
        assert "fog" in msg and "sensor" in msg and "exterior" in msg, msg


def test_photonmapper_needs_a_scene_size_in_media():
    import media_analytic as A
    cfg = dict(light=(1.2, 0.4, 1.2), origin=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0), res=4)
    scene = mi.load_dict(A.single_scatter_scene(0.4, 0.5, 10.0, **cfg))
    with pytest.raises(Exception) as err:
        mi.render(scene, integrator=mi.load_dict({"type": "photonmapper"}), spp=1)
    msg = repr(err.value) + repr(err.value.__cause__)
    assert "volume_lookup_radius" in msg, msg


def test_medium_inside_a_dielectric_against_its_reference(request):
    """scenes/glass-of-liquid.xml (a milky hg medium inside a dielectric cube, large area
    light): 4 x 4 block means of sppm (global mode, independent iterations) against the
    64² volpath reference (box-downsampled), each within t · se (Bonferroni over the
    blocks) plus MEDIA_BIAS, and the image mean within t · se plus a third of it."""
    from pmint.compare import box_downsample
    root = request.config.rootpath
    ref = np.array(mi.Bitmap(str(root / "reference_renders" / "glass-of-liquid.exr")),
                   dtype=np.float64)[..., :3].mean(axis=-1)
    ref = box_downsample(ref[..., None], 2)[..., 0]            # 32 x 32
    b = 4
    ref_blocks = ref.reshape(b, 8, b, 8).mean(axis=(1, 3)).ravel()
    scene = mi.load_file(str(root / "scenes" / "glass-of-liquid.xml"), res=32)
    x = _iteration_means(scene, {"type": "sppm", "photon_count": 100_000, "iterations": 24},
                         seeds=1, blocks=b)
    n = len(x)
    t = stats.t.ppf(1 - MEDIA_ALPHA / (2 * b * b), n - 1)
    got, se = x.mean(axis=0), x.std(axis=0, ddof=1) / math.sqrt(n)
    bad = np.abs(got - ref_blocks) > t * se + MEDIA_BIAS * ref_blocks
    assert not bad.any(), f"blocks {np.flatnonzero(bad)}: {got[bad]} vs {ref_blocks[bad]} (se {se[bad]})"
    whole = x.mean(axis=1)
    t1 = stats.t.ppf(1 - MEDIA_ALPHA / 2, n - 1)
    assert abs(whole.mean() - ref.mean()) <= t1 * whole.std(ddof=1) / math.sqrt(n) + \
        MEDIA_BIAS / 3 * ref.mean(), (whole.mean(), ref.mean())


def test_volume_error_falls_with_iterations():
    """Per-pixel mode, photons only (the volume estimate carries single scattering too): the
    RMSE against volpath falls from 4 to 32 iterations (bias and variance shrink)."""
    d = fog_box(albedo=0.95)
    scene = mi.load_dict(d)
    ref = np.mean([np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "volpath", "max_depth": 6, "hide_emitters": True}), spp=1024, seed=s))
        for s in range(4)], axis=0)
    rmse = []
    for n in (4, 32):
        integ = mi.load_dict({"type": "sppm", "max_depth": 6, "photon_count": 20_000,
                              "iterations": n, "direct": "photons", "hide_emitters": True})
        img = np.array(mi.render(scene, integrator=integ, seed=7))
        rmse.append(float(np.sqrt(np.mean((img - ref) ** 2))))
        assert integ.stats["volume_photons_stored"] > 0
    assert rmse[1] < 0.7 * rmse[0], rmse


def furnace_ball() -> dict:
    """A null-bounded sphere of albedo-1 medium under a constant environment of radiance 1
    (every pixel sees radiance 1)."""
    return {"type": "scene",
            "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 2.0, "albedo": 1.0},
            "ball": {"type": "sphere", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"}},
            "env": {"type": "constant", "radiance": 1.0},
            "sensor": {"type": "perspective", "fov": 30,
                       "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 12, "height": 12, "rfilter": {"type": "box"}}}}


def test_furnace_medium_sphere_of_albedo_one():
    """A null-bounded sphere of albedo-1 medium under a constant environment: every pixel
    sees the environment's radiance (energy is conserved), in both radius modes."""
    scene = mi.load_dict(furnace_ball())
    integ = mi.load_dict({"type": "photonmapper", "volume_photons": 200_000})
    img = np.array(mi.render(scene, integrator=integ, spp=2, seed=1))[..., :3]
    assert np.isfinite(img).all()
    # measured -2.4 % at 100 K paths: spheres that reach out of the ball
    assert img.mean() == pytest.approx(1.0, abs=0.03), ("photonmapper", img.mean())
    for mode in ("per_pixel", "global"):
        integ = mi.load_dict({"type": "sppm", "max_depth": -1, "photon_count": 100_000,
                              "iterations": 8, "radius_mode": mode})
        img = np.array(mi.render(scene, integrator=integ, seed=1))[..., :3]
        assert np.isfinite(img).all()
        assert img.mean() == pytest.approx(1.0, abs=0.03), (mode, img.mean())


STIFF_PROPS = {"sppm": ({"type": "sppm", "max_depth": 6, "photon_count": 20_000,
                         "iterations": 4, "hide_emitters": True}, 0),
               "photonmapper": ({"type": "photonmapper", "max_depth": 6, "global_photons": 20_000,
                                 "caustic_photons": 0, "volume_photons": 20_000,
                                 "hide_emitters": True}, 1)}


@pytest.mark.parametrize("name", list(STIFF_PROPS))
@pytest.mark.parametrize("sigma,albedo", [(1e-4, 0.8), (1e3, 0.8), (5.0, 0.0), (5.0, 1.0)])
def test_stiff_media_stay_finite(sigma, albedo, name):
    """Thin haze to nearly opaque fog, pure absorption and pure scattering: finite images;
    thin haze renders like the box without fog, opaque fog hides the walls."""
    props, spp = STIFF_PROPS[name]
    scene = mi.load_dict(fog_box(res=8, sigma=sigma, albedo=albedo))
    img = np.array(mi.render(scene, integrator=mi.load_dict(props), spp=spp))[..., :3]
    assert np.isfinite(img).all() and (img >= 0).all()
    if sigma == 1e-4:
        clear = np.array(mi.render(mi.load_dict({**fog_box(res=8), "fog": {
            "type": "homogeneous", "sigma_t": 1e-9, "albedo": 0.0, "id": "fog"}}),
            integrator=mi.load_dict(props), spp=spp))[..., :3]
        assert img.mean() == pytest.approx(clear.mean(), rel=0.05)
    if sigma == 1e3:
        # walls 3.9 units away behind 1e3 extinction: only the fog right at the camera
        assert img.mean() < 1e-3


def test_medium_without_emitter_and_heterogeneous_empty_regions():
    """A medium that no light reaches renders black without warnings of NaN; a grid with
    empty regions renders finite."""
    d = fog_box(res=8, het=True)
    d.pop("light")
    scene = mi.load_dict(d)
    integ = mi.load_dict({"type": "sppm", "max_depth": 6, "photon_count": 10_000, "iterations": 2})
    img = np.array(mi.render(scene, integrator=integ))
    assert np.isfinite(img).all() and float(np.abs(img[..., :3]).max()) == 0.0


# ---------------------------------------------------------------------- analytic single scattering
@pytest.mark.parametrize("direct", ["emitter", "photons"])
def test_sppm_single_scattering_matches_quadrature(direct):
    """A point light in a homogeneous medium seen along camera rays at max_depth 2 (camera ->
    one medium scattering -> light), inside a black sphere (a scene size for the automatic
    radii): the image mean against the closed-form in-scattering integral of
    tests/media_analytic.py (with pmint's exact shadow distances: shadow_epsilon 0).
    ``direct=emitter``: emitter sampling at the volume visible points, unbiased: t-test over
    the seeds; ``direct=photons``: the volume photons' density estimate, biased by the
    kernel: t-test plus the measured bias allowance MEDIA_BIAS."""
    import media_analytic as A
    cfg = dict(light=(1.2, 0.4, 1.2), origin=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0),
               up=(0.0, 1.0, 0.0), fov=60.0, res=12)
    R = 4.0
    exact = A.single_scatter_image(0.4, 0.5, 10.0, subpixels=8, enclosure_radius=R, **cfg)
    scene = mi.load_dict(A.single_scatter_scene(0.4, 0.5, 10.0, enclosure_radius=R, **cfg))
    props = {"type": "sppm", "max_depth": 2, "photon_count": 50_000, "iterations": 16,
             "direct": direct}
    got = _iteration_means(scene, props)
    want = float(exact.mean())
    se = got.std(ddof=1) / math.sqrt(len(got))
    t = stats.t.ppf(1 - MEDIA_ALPHA / 2, len(got) - 1)
    bias = 0.0 if direct == "emitter" else MEDIA_BIAS
    assert abs(got.mean() - want) <= t * se + bias * want, \
        f"{got.mean():.5g} vs exact {want:.5g} (rel {got.mean() / want - 1:+.2%}, se {se / want:.2%})"


def test_automatic_radius_needs_a_scene_size():
    """No shapes (a light in an unbounded medium): the automatic radii have no scale; the
    error names the parameters to set."""
    import media_analytic as A
    cfg = dict(light=(1.2, 0.4, 1.2), origin=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0), res=4)
    scene = mi.load_dict(A.single_scatter_scene(0.4, 0.5, 10.0, **cfg))
    with pytest.raises(Exception) as err:
        mi.render(scene, integrator=mi.load_dict({"type": "sppm", "iterations": 1}))
    msg = repr(err.value) + repr(err.value.__cause__)
    assert "initial_radius" in msg and "volume_radius" in msg, msg
    img = mi.render(scene, integrator=mi.load_dict({"type": "sppm", "iterations": 1,
                                                    "initial_radius": 0.1, "volume_radius": 0.1}))
    assert np.isfinite(np.array(img)).all()


@pytest.mark.parametrize("het", [False, True], ids=["homogeneous", "heterogeneous"])
def test_no_kernel_compiled_after_the_first_iteration(het):
    """Media scenes too: the iterations after the first reuse its kernels (the wavefront's
    changing size and the shrinking radii are not baked into them)."""
    import gc
    # Scenes of earlier tests still awaiting collection would leave the process during the
    # render, and every virtual call over a class (emitters, media) is traced for the
    # instances alive: a kernel would recompile for that, not for this render.
    gc.collect()
    scene = mi.load_dict(fog_box(res=8, het=het))
    # (By IR hash, not cache_hit, which a kernel in the disk cache also passes.)
    from render_utils import assert_no_kernels_after_first_iteration
    assert_no_kernels_after_first_iteration(
        scene, mi.load_dict({"type": "sppm", "photon_count": 20_000}), spp=3)
