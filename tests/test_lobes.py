"""Glossy/diffuse transmission and null lobes in photonmapper, sppm and ppm (issue 13,
"Null lobes on surfaces"; tracing/transport.py).

Each case is one object on the support matrix's cell stage (a floor under a large area
light, the camera looking down; 32² pixels): a roughdielectric sphere, a principled sphere
with spec_trans, a mask pane (opacity 0.3), a thindielectric pane and a null pane over the
floor. Region means (the image, the object's centre, the floor around it) must agree with
Mitsuba's ``path`` (max_depth -1, where a null pass counting as a bounce changes nothing)
within

    Z · sqrt(se_path² + sd_int² / RENDERS) + BIAS[plain scene, integrator]   (relative)

se_path: the standard error of path's mean over its PATH_SEEDS renders, measured here;
sd_int: the integrator's relative standard deviation of one render's region mean at these
settings, measured over 4 seeds per case (SD); BIAS: the integrator's density-estimation
bias measured the same way on the same scene without the feature (PLAIN: a smooth
dielectric sphere, a diffuse pane), the largest |rel| of its regions. Before the fix (2026-12-15, 2 seeds): roughdielectric -60 %
(photonmapper), -66 % (sppm, ppm); spec_trans -11 %, -13 %, -13 %; mask +22 % photonmapper,
+5 % sppm; thindielectric -90 % photonmapper.
"""
from __future__ import annotations


import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import pmint  # noqa: F401
from pmint import support

CASES = {
    "roughdielectric": support._sphere_on({"type": "roughdielectric", "alpha": 0.2}),
    "spec_trans": support._sphere_on({"type": "principled", "spec_trans": 0.7, "roughness": 0.3}),
    "mask": support._pane_over({"type": "mask", "opacity": 0.3, "material": support.diffuse(0.7)}),
    "thindielectric": support._pane_over({"type": "thindielectric"}),
    "null": support._pane_over({"type": "null"}),
}
#: The same scenes without the feature (for BIAS).
PLAIN = {
    "plain_sphere": support._sphere_on({"type": "dielectric"}),
    "plain_pane": support._pane_over(support.diffuse(0.7)),
}
RES = 32
PATH_SPP, PATH_SEEDS = 128, 4
SETTINGS = {
    "photonmapper": ({"type": "photonmapper", "global_photons": 200_000,
                      "caustic_photons": 200_000, "direct_samples": 4, "glossy_samples": 8,
                      "emission_samples": 8}, 4),
    "sppm": ({"type": "sppm", "photon_count": 100_000, "camera_samples": 4}, 8),
    "ppm": ({"type": "ppm", "photon_count": 100_000}, 16),
}
INTEGRATORS = tuple(SETTINGS)
REGIONS = ("image", "object", "border")
Z = 4.0
#: Renders per integrator and case (seeds 7, 8, ...): their mean is compared.
RENDERS = 2
#: Relative sd of one render's region means (image, object, border) at SETTINGS, over 4
#: seeds per case (python /tmp/lobes/noise.py, 2026-12-15; the script renders CASES and
#: PLAIN with ``render`` below and prints these two tables).
SD = {
    ('roughdielectric', 'photonmapper'): (0.0867, 0.1845, 0.0122),
    ('roughdielectric', 'sppm'): (0.0249, 0.0648, 0.0155),
    ('roughdielectric', 'ppm'): (0.0241, 0.0902, 0.0212),
    ('spec_trans', 'photonmapper'): (0.0229, 0.1821, 0.0018),
    ('spec_trans', 'sppm'): (0.0266, 0.1609, 0.0075),
    ('spec_trans', 'ppm'): (0.0329, 0.0381, 0.0112),
    ('mask', 'photonmapper'): (0.0046, 0.0131, 0.0059),
    ('mask', 'sppm'): (0.0011, 0.0098, 0.0013),
    ('mask', 'ppm'): (0.0100, 0.0344, 0.0100),
    ('thindielectric', 'photonmapper'): (0.0134, 0.0483, 0.0243),
    ('thindielectric', 'sppm'): (0.0359, 0.0595, 0.0495),
    # ppm: one fixed eye pass sees the light's reflection in the pane through one sample
    # per pixel, for good (ppm does not anti-alias): noise that iterations do not reduce.
    ('thindielectric', 'ppm'): (0.1725, 0.2974, 0.0880),
    ('null', 'photonmapper'): (0.0002, 0.0002, 0.0002),
    ('null', 'sppm'): (0.0001, 0.0002, 0.0001),
    ('null', 'ppm'): (0.0002, 0.0010, 0.0003),
}
#: Density-estimation bias on the scene without the feature: the largest |relative
#: difference| to path of PLAIN's region means (4 seeds); spheres: the smooth dielectric
#: sphere (its caustic), panes: the diffuse pane.
BIAS = {
    ("plain_sphere", "photonmapper"): 0.0586, ("plain_sphere", "sppm"): 0.0133,
    ("plain_sphere", "ppm"): 0.0376,
    ("plain_pane", "photonmapper"): 0.0094, ("plain_pane", "sppm"): 0.0007,
    ("plain_pane", "ppm"): 0.0034,
}
PLAIN_OF = {"roughdielectric": "plain_sphere", "spec_trans": "plain_sphere",
            "mask": "plain_pane", "thindielectric": "plain_pane", "null": "plain_pane"}


def scene_of(case: str) -> mi.Scene:
    d, _ = support.cell_stage([{**CASES, **PLAIN}[case]], res=RES)
    return mi.load_dict(d)


def render(scene, name: str, seed: int) -> np.ndarray:
    if name == "path":
        props, spp = {"type": "path", "max_depth": -1}, PATH_SPP
    else:
        props, spp = SETTINGS[name]
    img = mi.render(scene, integrator=mi.load_dict(props), spp=spp, seed=seed)
    return np.array(img)[..., :3]


def region_means(img: np.ndarray) -> np.ndarray:
    q = RES // 4
    centre = np.zeros(img.shape[:2], bool)
    centre[q:RES - q, q:RES - q] = True
    inner = np.zeros_like(centre)
    inner[3 * RES // 8:5 * RES // 8, 3 * RES // 8:5 * RES // 8] = True
    return np.array([img.mean(), img[inner].mean(), img[~centre].mean()])


_REF: dict = {}


def reference(case: str):
    """(scene, mean, standard error) of path's region means over PATH_SEEDS renders (the
    numbers cached, the scene loaded anew: a scene kept alive slows every later render in
    the process, see conftest.py)."""
    if case not in _REF:
        scene = scene_of(case)
        m = np.array([region_means(render(scene, "path", s)) for s in range(PATH_SEEDS)])
        _REF[case] = (m.mean(0), m.std(0, ddof=1) / np.sqrt(PATH_SEEDS))
    return (scene_of(case), *_REF[case])


@pytest.mark.parametrize("name", INTEGRATORS)
@pytest.mark.parametrize("case", list(CASES))
def test_lobes_against_path(case, name):
    scene, ref, se = reference(case)
    got = np.mean([region_means(render(scene, name, 7 + i)) for i in range(RENDERS)], axis=0)
    rel = got / ref - 1.0
    sd = np.array(SD[case, name]) / np.sqrt(RENDERS)
    tol = Z * np.sqrt(np.square(se / ref) + np.square(sd)) + BIAS[PLAIN_OF[case], name]
    for r, g, t, what in zip(rel, got, tol, REGIONS):
        assert abs(r) <= t, (f"{name} {case} {what}: {g:.4f} vs path {ref[REGIONS.index(what)]:.4f}"
                             f" ({r:+.1%}, tolerance {t:.1%})")


def test_plain_scenes_keep_their_kernels():
    """The lobe checks are static: a scene without transmission or null lobes has neither."""
    from pmint.tracing.transport import scene_lobes
    assert scene_lobes(scene_of("plain_sphere")) == scene_lobes(scene_of("plain_pane"))
    lobes = scene_lobes(scene_of("plain_pane"))
    assert not lobes.smooth_transmission and not lobes.null
    assert scene_lobes(scene_of("roughdielectric")).smooth_transmission
    assert scene_lobes(scene_of("mask")).null and scene_lobes(scene_of("thindielectric")).null


def test_null_pass_is_no_bounce():
    """A photon through the null pane lands on the floor as direct light (depth 1), so
    sppm's emitter sampling (which sees through the pane) and its photons do not overlap."""
    from pmint.tracing.photons import trace_photons
    pm = trace_photons(scene_of("null"), 4096, seed=3)
    assert len(pm) > 0
    depth = np.array(pm.depth)
    assert (depth == 1).mean() > 0.5   # most records: the floor's direct light


@pytest.mark.parametrize("kind", ["sppm", "ppm"])
def test_no_kernels_compiled_after_first_iteration(kind):
    """Null passes and two-sided estimates add no kernel after iteration 1."""
    from render_utils import assert_no_kernels_after_first_iteration
    d, _ = support.cell_stage([CASES["mask"], CASES["roughdielectric"], CASES["thindielectric"]],
                              res=16)
    assert_no_kernels_after_first_iteration(
        mi.load_dict(d), mi.load_dict({"type": kind, "photon_count": 5_000}), spp=5)


def test_sample_lobes_leaves_out_the_null_component():
    """sample_lobes: the non-null lobes' integral, and pdfs that match bsdf.pdf (MIS)."""
    from pmint.estimators import delta_context, smooth_context
    from pmint.tracing.transport import sample_lobes
    n = 1 << 16
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    si.wi = dr.normalize(mi.Vector3f(0, 0.6, 0.8))
    rng = mi.PCG32(n)
    mask = mi.load_dict({"type": "mask", "opacity": 0.3, "material": support.diffuse(0.7)})
    bs, w = sample_lobes(mask, smooth_context(), si, rng.next_float32(),
                         mi.Point2f(rng.next_float32(), rng.next_float32()), True, True)
    assert abs(float(dr.mean(w[0])[0]) - 0.3 * 0.7) < 0.005
    assert not dr.any(mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null))[0]
    pdf = mask.pdf(smooth_context(), si, bs.wo)
    assert float(dr.max(dr.abs(pdf - bs.pdf))[0]) < 1e-4
    thin = mi.load_dict({"type": "thindielectric"})
    bs, w = sample_lobes(thin, delta_context(), si, rng.next_float32(),
                         mi.Point2f(rng.next_float32(), rng.next_float32()), True, True)
    R = 1.0 - float(dr.mean(thin.eval_null_transmission(si)[0])[0])
    assert abs(float(dr.mean(w[0])[0]) - R) < 1e-3


def test_lambertian_photon_sums_match_per_photon_evaluation():
    """estimators.photon_term's shortcut for Lambertian BSDFs (f_r evaluated once per query,
    not once per photon) sums what the per-photon evaluation sums, on a box with plain,
    two-sided, textured and blended diffuse BSDFs beside a rough plastic (not diffuse-only:
    evaluated per photon either way); a diffuse-only BSDF whose value depends on the
    directions (a normal map) turns the shortcut off for the scene."""
    from pmint.estimators import photon_radiance
    from pmint.search.grid import HashGrid
    from pmint.tracing.photons import trace_photons
    from pmint.tracing.transport import scene_lobes
    d = mi.cornell_box()
    d["white"] = {"type": "twosided", "id": "white", "bsdf": {
        "type": "diffuse", "reflectance": {"type": "checkerboard"}}}
    d["green"] = {"type": "blendbsdf", "id": "green", "weight": 0.3,
                  "bsdf_0": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.1, 0.6, 0.1]}},
                  "bsdf_1": {"type": "diffuse"}}
    d["large-box"]["bsdf"] = {"type": "roughplastic", "alpha": 0.3}
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = 24
    scene = mi.load_dict(d)
    assert scene_lobes(scene).lambertian
    pm = trace_photons(scene, 50_000, seed=3)
    grid = HashGrid(pm.position, 0.1)
    sensor = scene.sensors()[0]
    n = 24 * 24
    idx = dr.arange(mi.UInt32, n)
    uv = mi.Point2f((mi.Float(idx % 24) + 0.5) / 24, (mi.Float(idx // 24) + 0.5) / 24)
    ray, _ = sensor.sample_ray(0.0, 0.5, uv, mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    ok = si.is_valid()
    a, ca = photon_radiance(pm, grid, si, si.bsdf(), 0.1, active=ok, lambertian=False)
    b, cb = photon_radiance(pm, grid, si, si.bsdf(), 0.1, active=ok, lambertian=True)
    a, b = np.array(a), np.array(b)
    assert np.array_equal(np.array(ca), np.array(cb)) and a.max() > 0
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-7 * a.max())
    assert not scene_lobes(scene).smooth_lambertian           # the rough plastic
    # Lambertian or delta-only BSDFs (glass, mirror): no per-photon evaluation at all.
    d["large-box"]["bsdf"] = {"type": "dielectric"}
    d["small-box"]["bsdf"] = {"type": "conductor"}
    scene = mi.load_dict(d)
    assert scene_lobes(scene).smooth_lambertian
    pm = trace_photons(scene, 50_000, seed=4)
    grid = HashGrid(pm.position, 0.1)
    si = scene.ray_intersect(ray)
    ok = si.is_valid()           # (glass and mirror hits too: they sum nothing either way)
    a, ca = photon_radiance(pm, grid, si, si.bsdf(), 0.1, active=ok, lambertian=False)
    b, cb = photon_radiance(pm, grid, si, si.bsdf(), 0.1, active=ok, lambertian=True,
                            only_lambertian=True)
    a, b = np.array(a), np.array(b)
    assert np.array_equal(np.array(ca), np.array(cb)) and a.max() > 0
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-7 * a.max())
    d["white"] = {"type": "normalmap", "id": "white", "bsdf": {"type": "diffuse"},
                  "normalmap": {"type": "bitmap", "raw": True, "bitmap": mi.Bitmap(
                      np.full((2, 2, 3), [0.6, 0.5, 0.9], dtype=np.float32))}}
    lobes = scene_lobes(mi.load_dict(d))
    assert not lobes.lambertian and not lobes.smooth_lambertian
