"""vcm / bdpt: one core, five modes.

bpt, pt and lt are unbiased: per-block z-tests (Welch, Holm-corrected) and an image-mean
z-test against Mitsuba's path (references in reference_renders/, or rendered here with
their variance from independent runs). vcm and bpm are consistent: their error falls as
iterations grow. Technique images add up to the image; iterations are mergeable.
"""
import math

import mitsuba as mi
import numpy as np
import pytest

import pmint.registry
from conftest import diffuse
from pmint.metrics import load_reference, rmse, z_test
from render_utils import assert_no_kernels_after_first_iteration, load_scene


def merge_partials(parts):
    # imported late: pmint.integrators.* need a variant (the fixture sets it per test)
    from pmint.integrators.sppm import merge_partials as merge
    return merge(parts)


def blocks(img, b):
    """Means of b x b pixel blocks (a box-filtered image at 1/b resolution)."""
    h, w = img.shape[:2]
    return img.reshape(h // b, b, w // b, b, -1).mean(axis=(1, 3))


def block_var(var, b):
    """Variance of the block means of independent pixels."""
    h, w = var.shape[:2]
    return var.reshape(h // b, b, w // b, b, -1).sum(axis=(1, 3)) / (b * b) ** 2


def assert_unbiased(part, ref, ref_var, ref_dof, b=4, what=""):
    """Block z-test (Welch, Holm) and an image-mean z-test: |z| < 4.

    Blocks of b x b pixels rather than pixels: one pixel's estimate near the light is
    heavy-tailed (rare bright samples), so its sample variance from a few dozen iterations
    is unreliable; a block pools b² pixels' samples. Some blocks stay heavy-tailed (light
    reaching the camera via an alpha 0.05 conductor): there, too few iterations *miss* the
    rare bright samples, and the block comes out low with a small estimated variance
    (measured: |z| up to 6 in 1-2 of 768 blocks, in different blocks for different seeds,
    always low). So up to 1 % of blocks may be rejected, only on the low side; a block
    significantly too bright fails, and so does any bias of the whole image (1 % is ~5σ
    in the image-mean test at these sample counts)."""
    m, v = part.mean(), part.variance()
    bm, bv, rm, rv = blocks(m, b), block_var(v, b), blocks(ref, b), block_var(ref_var, b)
    res = z_test(bm, bv, rm, rv, img_dof=part.count - 1, ref_dof=ref_dof, pass_fraction=0.99)
    assert res.passed, f"{what}: {res}"
    z = (bm - rm) / np.sqrt(bv + rv + 1e-12)
    z_crit = -_normal_quantile(0.01 / (2 * z.size))      # Bonferroni, two-sided
    assert not (z > z_crit).any(), f"{what}: blocks too bright: max z {z.max():.2f}"
    n_px = m.shape[0] * m.shape[1]
    z = (m.mean(axis=(0, 1)) - ref.mean(axis=(0, 1))) / np.sqrt(
        v.sum(axis=(0, 1)) / n_px ** 2 + ref_var.sum(axis=(0, 1)) / n_px ** 2)
    assert np.all(np.abs(z) < 4), f"{what}: image-mean z = {z}, ratio " \
        f"{m.mean(axis=(0, 1)) / ref.mean(axis=(0, 1))}"
    assert np.isfinite(m).all()


def _normal_quantile(p):
    """Φ^-1(p) by bisection on erfc (p small)."""
    lo, hi = -40.0, 0.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if 0.5 * math.erfc(-mid / math.sqrt(2)) < p:
            lo = mid
        else:
            hi = mid
    return lo


def integrator(mode, **kw):
    return mi.load_dict({"type": "vcm", "mode": mode, **kw})


# ---------------------------------------------------------------------- registration, input

def test_registered():
    assert {"vcm", "bdpt"} <= set(pmint.registry.PLUGINS)
    assert mi.load_dict({"type": "bdpt"}).mode == "bpt"
    for mode in ("vcm", "bpt", "bpm", "lt", "pt"):
        assert integrator(mode).mode == mode


@pytest.mark.parametrize("props, match", [
    ({"type": "vcm", "mode": "ppm"}, "'mode' must be one of"),
    ({"type": "vcm", "mode": 3}, "'mode' must be one of"),
    ({"type": "bdpt", "mode": "vcm"}, "'mode' of bdpt is 'bpt'"),
    ({"type": "vcm", "connections": 0}, "'connections' must be"),
    ({"type": "vcm", "radius": -1.0}, "'radius' must be"),
    ({"type": "vcm", "radius_alpha": 1.0}, "'radius_alpha' must be"),
    ({"type": "vcm", "light_path_count": -5}, "'light_path_count' must be"),
    ({"type": "vcm", "max_depth": 0}, "'max_depth' must be"),
    ({"type": "vcm", "heuristic": "max"}, "'heuristic' must be one of"),
    ({"type": "vcm", "radius": float("nan")}, "'radius' must be finite"),
    ({"type": "vcm", "iterations": -1}, "needs a timeout"),
    ({"type": "vcm", "radious": 0.1}, "unknown parameter"),
])
def test_bad_parameters(props, match):
    with pytest.raises(Exception, match=match):
        mi.load_dict(props)


@pytest.mark.parametrize("sensor", ["orthographic", "thinlens"])
def test_unsupported_sensor(sensor):
    scene = mi.load_dict({
        "type": "scene", "plane": {"type": "rectangle"},
        "light": {"type": "constant"},
        "sensor": {"type": sensor, "film": {"type": "hdrfilm", "width": 4, "height": 4},
                   **({"aperture_radius": 0.1, "focus_distance": 2} if sensor == "thinlens" else {}),
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])}})
    # (mi.render wraps it in a RuntimeError whose message says "see above")
    with pytest.raises(ValueError, match="sensor .* is not supported"):
        integrator("bpt").render(scene, spp=1)


# ---------------------------------------------------------------------- unbiased modes

@pytest.mark.parametrize("scene_name", ["cornell-box", "glossy"])
@pytest.mark.parametrize("mode, iterations", [("pt", 192), ("bpt", 128), ("lt", 192)])
def test_unbiased_against_path_reference(scene_name, mode, iterations):
    """The reference_renders/ references (Mitsuba path, max_depth 64, 64²)."""
    scene = load_scene(scene_name, res=64)
    ref, ref_var, info = load_reference(scene_name)
    part = integrator(mode, max_depth=64).render_partial(scene, seed=11, iterations=iterations)
    assert_unbiased(part, ref, ref_var, info["variance_dof"], what=f"{mode} on {scene_name}")


def test_bpt_environment_map_and_glass():
    """Environment emitter (light paths from a disk), glass and rough metal spheres."""
    scene = load_scene("envmap", res=64)
    ref, ref_var, info = load_reference("envmap")
    part = integrator("bpt", max_depth=64).render_partial(scene, seed=3, iterations=96)
    assert_unbiased(part, ref, ref_var, info["variance_dof"], what="bpt on envmap")


def _box_with_lights(res=32):
    """A closed diffuse box lit by a point light, a spot light, a directional light through
    an opening and a constant environment: every non-area emitter kind at once."""
    T = mi.ScalarTransform4f
    d = {
        "type": "scene",
        "floor": {"type": "rectangle", "to_world": T().translate([0, -1, 0]).rotate([1, 0, 0], -90),
                  "bsdf": diffuse([0.6, 0.6, 0.6])},
        "back": {"type": "rectangle", "to_world": T().translate([0, 0, -1]),
                 "bsdf": diffuse([0.4, 0.6, 0.3])},
        "left": {"type": "rectangle", "to_world": T().translate([-1, 0, 0]).rotate([0, 1, 0], 90),
                 "bsdf": diffuse([0.7, 0.2, 0.2])},
        "rough": {"type": "sphere", "center": [0.3, -0.6, -0.2], "radius": 0.35,
                  "bsdf": {"type": "roughconductor", "alpha": 0.3}},
        "point": {"type": "point", "position": [0.2, 0.6, 0.3],
                  "intensity": {"type": "rgb", "value": [2.0, 1.8, 1.5]}},
        "spot": {"type": "spot", "cutoff_angle": 30, "intensity": {"type": "rgb", "value": [6, 6, 8]},
                 "to_world": T().look_at(origin=[-0.5, 0.8, 0.8], target=[-0.3, -1, -0.5], up=[0, 1, 0])},
        "sun": {"type": "directional", "direction": [0.3, -1, -0.4],
                "irradiance": {"type": "rgb", "value": [0.8, 0.8, 0.7]}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [0.05, 0.07, 0.1]}},
        "sensor": {"type": "perspective", "fov": 60,
                   "to_world": T().look_at(origin=[0, 0, 3], target=[0, -0.2, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}},
    }
    return mi.load_dict(d)


def _path_reference(scene, runs=16, spp=512, max_depth=16):
    imgs = np.stack([np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "path", "max_depth": max_depth}), spp=spp, seed=1000 + i)) for i in range(runs)])
    return imgs.mean(0), imgs.var(0, ddof=1) / runs, runs - 1


@pytest.mark.parametrize("mode, iterations", [("bpt", 192), ("pt", 192)])
def test_unbiased_point_spot_directional_constant(mode, iterations):
    scene = _box_with_lights()
    ref, ref_var, dof = _path_reference(scene)
    part = integrator(mode, max_depth=16).render_partial(scene, seed=5, iterations=iterations)
    assert_unbiased(part, ref, ref_var, dof, b=2, what=f"{mode} with delta and constant emitters")


def test_light_tracing_matches_ptracer():
    """lt against Mitsuba's own light tracer (same paths: no camera-side delta chains)."""
    scene = load_scene("glossy", res=32)
    runs = 16
    imgs = np.stack([np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "ptracer", "max_depth": 64}), spp=64, seed=200 + i)) for i in range(runs)])
    part = integrator("lt", max_depth=64).render_partial(scene, seed=9, iterations=192)
    assert_unbiased(part, imgs.mean(0), imgs.var(0, ddof=1) / runs, runs - 1, b=2,
                    what="lt vs ptracer")


# ---------------------------------------------------------------------- consistent modes

@pytest.mark.parametrize("mode", ["vcm", "bpm"])
def test_consistent_modes_converge(mode):
    """Error against the reference falls as iterations grow (glass sphere: its caustic on
    the floor is L S S D, which only merging reaches; bias and variance both fall)."""
    scene = load_scene("cornell-box-spheres", res=32)
    ref64, _, _ = load_reference("cornell-box-spheres")
    ref = blocks(ref64, 2)          # box-filtered 64² -> 32² exactly
    integ = integrator(mode, max_depth=64)
    parts, errors, counts = [], [], []
    first = 0
    for n in (4, 28, 96):
        parts.append(integ.render_partial(scene, seed=21, first_iteration=first, iterations=n))
        first += n
        merged = merge_partials(parts)
        assert np.isfinite(merged.mean()).all()
        errors.append(rmse(merged.mean(), ref))
        counts.append(merged.count)
    slope = np.polyfit(np.log(counts), np.log(errors), 1)[0]
    assert errors[2] < errors[0] and slope < -0.2, (errors, slope)
    ratio = merged.mean().mean() / ref.mean()
    assert abs(ratio - 1) < 0.02, ratio    # measured 1.0006 (vcm), 1.0003 (bpm)


# ---------------------------------------------------------------------- techniques, partials

def test_technique_images_add_up():
    scene = load_scene("cornell-box-spheres", res=16)
    integ = integrator("vcm", techniques=True, max_depth=12)
    img = np.array(mi.render(scene, integrator=integ, spp=4))
    assert img.shape == (16, 16, 3 + 12)
    layers = img[..., 3:].reshape(16, 16, 4, 3)
    np.testing.assert_allclose(layers.sum(axis=2), img[..., :3], rtol=1e-4, atol=1e-5)
    assert (layers >= -1e-6).all()
    # every group is used on this scene (glass caustic: merging; walls: the others)
    assert (layers.sum(axis=(0, 1, 3)) > 0).all(), layers.sum(axis=(0, 1, 3))
    # modes switch groups off
    bpt = np.array(mi.render(scene, integrator=integrator("bpt", techniques=True, max_depth=12), spp=2))
    assert np.all(bpt[..., 3 + 6:3 + 9] == 0)              # no merging in bpt
    bpm = np.array(mi.render(scene, integrator=integrator("bpm", techniques=True, max_depth=12), spp=2))
    assert np.all(bpm[..., 3:3 + 6] == 0)                  # no light tracing or connections


def test_partials_merge_to_one_run():
    scene = load_scene("cornell-box", res=16)
    integ = integrator("vcm", max_depth=8)
    whole = integ.render_partial(scene, seed=4, first_iteration=0, iterations=6)
    a = integ.render_partial(scene, seed=4, first_iteration=0, iterations=2)
    b = integ.render_partial(scene, seed=4, first_iteration=2, iterations=4)
    merged = merge_partials([a, b])
    assert merged.count == 6
    np.testing.assert_allclose(merged.sum, whole.sum, rtol=1e-5, atol=1e-6)
    for k in whole.layers:
        np.testing.assert_allclose(merged.layers[k], whole.layers[k], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="appears twice"):
        merge_partials([a, whole])


def test_radius_schedule():
    integ = integrator("vcm", radius_alpha=0.5)
    assert integ.radius_at(0.1, 1) == pytest.approx(0.1)
    assert integ.radius_at(0.1, 16) == pytest.approx(0.1 * 16 ** -0.25)


# ---------------------------------------------------------------------- kernels, stability

@pytest.mark.parametrize("mode", ["vcm", "bpt", "lt", "bpm"])
def test_no_kernels_compiled_after_first_iteration(mode):
    scene = load_scene("cornell-box-spheres", res=16)
    assert_no_kernels_after_first_iteration(scene, integrator(mode), spp=6)


def test_grazing_and_coincident_connections_are_finite():
    """Light vertices in the corners of a box (near-coincident with eye vertices on the
    other wall) and a grazing camera: no Inf or NaN, nothing dropped, no pixel beyond what
    the estimator can produce."""
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90), "bsdf": diffuse([0.8] * 3)},
        "wall": {"type": "rectangle", "to_world": T().translate([0, 1, -1]), "bsdf": diffuse([0.8] * 3)},
        "light": {"type": "rectangle", "to_world": T().translate([0, 0.02, -0.98]).rotate([1, 0, 0], -90).scale(0.05),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [50, 50, 50]}}},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at(origin=[0, 0.03, 1.5], target=[0, 0, -1], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}}},
    })
    for mode in ("vcm", "bpt"):
        integ = integrator(mode, max_depth=8)
        img = np.array(mi.render(scene, integrator=integ, spp=16))
        assert np.isfinite(img).all()
        assert integ.stats["nonfinite_dropped"] == 0
        assert img.max() < 1e3 * max(img.mean(), 1e-6)


def test_bpt_unbiased_with_more_light_paths_than_pixels():
    """light_path_count 4x the pixels: N_L enters the light-tracing weights (squared under the
    power heuristic), so a weight error that cancels at N_L = pixels shows here (one did:
    the eye-hit weight updated dVC with d², +5.6 % on an area light over a plane)."""
    scene = load_scene("glossy", res=32)
    ref64, var64, info = load_reference("glossy")
    part = integrator("bpt", max_depth=64, light_path_count=4 * 32 * 32).render_partial(
        scene, seed=13, iterations=96)
    assert_unbiased(part, blocks(ref64, 2), block_var(var64, 2), info["variance_dof"], b=2,
                    what="bpt with 4x light paths")


def test_many_iterations_on_a_tiny_image():
    """A 1x1 image (a closed diffuse sphere around a point light, seen from inside):
    500 iterations in one run stay finite with the radius shrinking on schedule, and
    iteration 10,000 alone (radius r_1 10000^(-1/8)) is finite and positive. (10,000 in one
    run take ~100 s here: per-iteration launch overhead; measured once, finite. 2,000 took
    22 s of the suite.)"""
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "light": {"type": "point", "position": [0.1, -0.2, 0.05]},
        "sphere": {"type": "sphere", "radius": 1.0, "flip_normals": True, "bsdf": diffuse([0.5] * 3)},
        "sensor": {"type": "perspective", "fov": 90,
                   "to_world": T().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 1, "height": 1, "rfilter": {"type": "box"}}}})
    integ = integrator("vcm", light_path_count=64, max_depth=8)
    bad = []
    integ.callback = lambda i, snap, stats: bad.append(i) if not math.isfinite(stats["radius"]) else None
    part = integ.render_partial(scene, seed=2, iterations=500)
    assert not bad and part.count == 500
    assert np.isfinite(part.mean()).all() and (part.mean() > 0).all()
    assert integ.stats["radius"] == pytest.approx(integ.stats["initial_radius"] * 500 ** -0.125)
    last = integ.render_partial(scene, seed=2, first_iteration=9999, iterations=1)
    assert np.isfinite(last.mean()).all() and (last.mean() > 0).all()
    assert integ.stats["radius"] == pytest.approx(integ.stats["initial_radius"] * 10000 ** -0.125)


# ---------------------------------------------------------------------- storage (issue #12)

def test_vertex_records_round_trip():
    """Light vertex records (one flat array of 4-float packets) give back every field
    bit for bit: positions, frames, spectra, integers, shape and BSDF pointers."""
    import drjit as dr
    from pmint.integrators.vcm import LightVertices

    def as_np(x):
        if isinstance(x, mi.Frame3f):
            return np.concatenate([as_np(x.s), as_np(x.t), as_np(x.n)])
        if isinstance(x, (mi.ShapePtr, mi.BSDFPtr)):
            x = dr.reinterpret_array(mi.UInt32, x)
        return np.array(x)

    scene = load_scene("cornell-box-spheres", res=8)
    n = 64
    rng = np.random.default_rng(3)
    o = mi.Point3f(*[mi.Float(v) for v in rng.uniform(-0.5, 0.5, (3, n))])
    d = dr.normalize(mi.Vector3f(*[mi.Float(v) for v in rng.normal(size=(3, n))]))
    si = scene.ray_intersect(mi.Ray3f(o, d))
    valid = si.is_valid()
    for partials in (False, True):
        verts = LightVertices(partials)
        verts.records.allocate(2 * n)
        rec = {**LightVertices.record(si, si.bsdf(), partials),
               "beta": mi.Spectrum(si.uv.x, 2.0, si.t), "dvcm": si.t * 3, "dvc": si.uv.y,
               "dvm": -si.t, "depth": dr.arange(mi.UInt32, n) + 7,
               "path": dr.arange(mi.UInt32, n) * 977 + 5, "rank": dr.arange(mi.UInt32, n) % 9}
        slot = dr.arange(mi.UInt32, n) * 2 + 1          # every other record
        verts.records.store(rec, slot, True)
        verts.records.count = 2 * n
        kept = tuple(k for k in rec if k in verts.records.fields)
        assert len(kept) == len(rec) - 1 and "n_s" not in kept      # the full frame instead
        back = verts.load(kept, slot)
        for k in kept:
            assert np.array_equal(as_np(rec[k]), as_np(back[k])), k
        # as an interaction, the stored BSDF evaluates as the original's
        si_l, _ = verts.interaction(slot, valid)
        v = np.array(valid)
        assert v.sum() > n // 2
        assert np.allclose(as_np(si_l.wi)[:, v], as_np(si.wi)[:, v], atol=1e-6)
        wo, ctx = mi.Vector3f(0.3, 0.2, 0.9), mi.BSDFContext()
        assert np.allclose(as_np(si.bsdf().eval(ctx, si, wo, valid)),
                           as_np(back["bsdf"].eval(ctx, si_l, wo, valid)), rtol=1e-5, atol=1e-6)
        # vertex i stored at slot_of[i], then a selection in reverse order: records whole
        verts.slot_of = slot
        i = dr.arange(mi.UInt32, n)
        assert np.array_equal(as_np(verts.load(("depth",), i)["depth"]), as_np(rec["depth"]))
        names = ("p", "depth", "sh_frame")
        again = verts.select((n - 1) - i, names).load(names, (n - 1) - i)
        for k in names:
            assert np.array_equal(as_np(again[k]), as_np(rec[k])), k


def _sphere_scene(bsdf, texture=False):
    """A unit sphere with ``bsdf`` (and beside it, with ``texture``, a second one whose
    diffuse reflectance is a checkerboard) under a point light."""
    d = {"type": "scene", "s": {"type": "sphere", "bsdf": bsdf},
         "l": {"type": "point", "position": [0, 0, 4]}}
    if texture:
        d["t"] = {"type": "sphere", "center": [3, 0, 0], "bsdf": {
            "type": "diffuse", "reflectance": {"type": "checkerboard"}}}
    return mi.load_dict(d)


ANISO = {"type": "roughconductor", "distribution": "ggx", "alpha_u": 0.05, "alpha_v": 0.5}


def test_vertex_layout_keeps_what_the_scene_s_bsdfs_read():
    """A light vertex record keeps the shading frame's tangents only for anisotropic BSDFs,
    uv / prim_index / shape only for textures that vary over the surface (the shape also
    for merging through transmissive lobes), everything for bump maps and for BSDFs written
    in Python: the Cornell box's record is 24 floats, not 32."""
    import drjit as dr
    from pmint.integrators.vcm import LightVertices, _vertex_geometry
    from pmint.support import bitmap_texture

    class PyBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.m_flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            self.m_components = [self.m_flags]

        def to_string(self):
            return "PyBSDF"
        # (never rendered; harmless should a render trace it while the scene is alive)

        def eval(self, ctx, si, wo, active=True):
            return mi.Spectrum(0.0)

        def pdf(self, ctx, si, wo, active=True):
            return mi.Float(0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return mi.Spectrum(0.0), mi.Float(0.0)

        def sample(self, ctx, si, s1, s2, active=True):
            return dr.zeros(mi.BSDFSample3f), mi.Spectrum(0.0)
    mi.register_bsdf("pmint_test_py_bsdf", lambda props: PyBSDF(props))
    iso = {"type": "roughconductor", "alpha": 0.2}
    cases = [
        (_sphere_scene(diffuse([0.5, 0.5, 0.5])), False, False, ("p", "n", "n_s", "wi")),
        (_sphere_scene(iso), False, False, ("p", "n", "n_s", "wi")),
        (_sphere_scene(iso), False, True, ("p", "n", "n_s", "wi", "shape")),
        (_sphere_scene(ANISO), False, False, ("p", "n", "sh_frame", "wi")),
        (_sphere_scene({"type": "twosided", "material": ANISO}), False, False,
         ("p", "n", "sh_frame", "wi")),
        (_sphere_scene(iso, texture=True), False, False,
         ("p", "n", "n_s", "wi", "shape", "uv", "prim_index")),
        (_sphere_scene({"type": "twosided", "material": {"type": "pmint_test_py_bsdf"}}),
         False, False, ("p", "n", "sh_frame", "wi", "shape", "uv", "prim_index")),
        (_sphere_scene(diffuse([0.5, 0.5, 0.5])), True, False,
         ("p", "n", "sh_frame", "wi", "shape", "uv", "prim_index")),
        # a bump map that the caller's partials test missed: its frame is perturbed
        (_sphere_scene({"type": "twosided", "material": {
            "type": "bumpmap", "arbitrary": bitmap_texture("bump"), "bsdf": diffuse([0.5] * 3)}}),
         False, False, ("p", "n", "sh_frame", "wi", "shape", "uv", "prim_index")),
    ]
    for scene, partials, trans, want in cases:
        assert _vertex_geometry(scene, partials, trans) == want
    del cases, scene     # (Dr.Jit traces the BSDFs alive in the process into later renders)
    box = load_scene("cornell-box", res=8)
    geometry = _vertex_geometry(box, False, False)
    assert LightVertices(geometry=geometry).records.stride == 24
    assert LightVertices().records.stride == 32
    assert set(LightVertices().geometry) == set(LightVertices.GEOMETRY)


def test_stats_report_the_bytes_of_a_light_vertex():
    """96 B of record and 16 B of camera splat per stored vertex on the Cornell box; the
    record alone where nothing splats (mode bpm), the splat alone where no vertex is stored
    (mode lt), none in mode pt."""
    box = load_scene("cornell-box", res=8)
    for mode, want in (("bpt", 112), ("vcm", 112), ("bpm", 96), ("lt", 16), ("pt", 0)):
        integ = mi.load_dict({"type": "vcm", "mode": mode, "max_depth": 4})
        mi.render(box, integrator=integ, spp=1)
        assert integ.stats["light_vertex_bytes"] == want, mode


def _layout_cases():
    from pmint import support
    return [pytest.param(e.key, id=e.key) for e in support.table()
            if e.category in ("bsdf", "texture", "spectrum") and e.cell is not None
            and e.status("vcm")[0] == support.SUPPORTED]


def _record_eval_gap(scene, n=4096):
    """(max |f_record - f_hit|, max f, max |pdf gap|, max pdf, hits): the BSDFs of light
    vertices stored with the scene's layout and evaluated at the interaction rebuilt from
    the record (Importance mode, as a connection asks), against the original hits of rays
    cast down over the scene's bounding box."""
    import drjit as dr
    from pmint.integrators.vcm import (LightVertices, _has_smooth_transmission,
                                       _reads_uv_partials, _vertex_geometry)
    partials = _reads_uv_partials(scene)
    geometry = _vertex_geometry(scene, partials, _has_smooth_transmission(scene))
    bb = scene.bbox()
    rng = np.random.default_rng(11)
    u = rng.random((2, n))
    o = mi.Point3f(mi.Float(bb.min.x + u[0] * (bb.max.x - bb.min.x)),
                   mi.Float(bb.min.y + u[1] * (bb.max.y - bb.min.y)), mi.Float(bb.max.z + 1.0))
    d = dr.normalize(mi.Vector3f(*[mi.Float(v) for v in rng.normal(scale=0.2, size=(2, n))],
                                 mi.Float(-1.0)))
    si = scene.ray_intersect(mi.Ray3f(o, d))
    bsdf = si.bsdf()
    valid = si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
    verts = LightVertices(partials, geometry=geometry)
    verts.records.allocate(n)
    rec = {k: dr.zeros(tp, n) for k, tp in verts.records.fields.items()}
    rec.update(LightVertices.record(si, bsdf, partials))
    idx = dr.arange(mi.UInt32, n)
    verts.records.store(rec, idx, True)
    verts.records.count = n
    si_l, back = verts.interaction(idx, valid, ("bsdf",))
    wo = dr.normalize(mi.Vector3f(*[mi.Float(v) for v in rng.normal(size=(3, n))]))
    ctx = mi.BSDFContext(mi.TransportMode.Importance)
    f0, p0 = bsdf.eval_pdf(ctx, si, si.to_local(wo), valid)
    f1, p1 = back["bsdf"].eval_pdf(ctx, si_l, si_l.to_local(wo), valid)
    v = np.array(valid)
    f0, f1 = np.array(f0)[:, v], np.array(f1)[:, v]
    p0, p1 = np.array(p0)[v], np.array(p1)[v]
    return (float(np.abs(f1 - f0).max()), float(np.abs(f0).max()),
            float(np.abs(p1 - p0).max()), float(p0.max()), int(v.sum()))


@pytest.mark.parametrize("key", _layout_cases())
def test_light_vertex_layout_evaluates_every_bsdf_as_its_interaction(key):
    """For every BSDF, texture and spectrum line of the support matrix that vcm renders: the
    light vertex record the scene's layout keeps (_vertex_geometry) rebuilds an interaction
    at which the vertex's BSDF evaluates (f and pdf) as at the original hit, within float
    rounding. (A mesh_attribute texture, which says it does not vary over the surface, lost
    its uv and primitive here: 2 % off.)"""
    from pmint import support
    d, _ = support.cell_stage([support.find(key).cell])
    df, f_max, dp, p_max, hits = _record_eval_gap(mi.load_dict(d))
    assert hits > 512 and f_max > 0
    assert df <= 1e-4 * f_max, f"{key}: f differs by {df:.3g} of {f_max:.3g}"
    assert dp <= 1e-3 * p_max, f"{key}: pdf differs by {dp:.3g} of {p_max:.3g}"


def test_a_bump_map_inside_an_instance_keeps_its_partials():
    """A bump map in an instance's shape group: light vertices keep dp_du and dp_dv (the
    scene's top-level shapes alone missed it, and its vertices evaluated to 0), and the
    image is the one without the instance."""
    from pmint.integrators.vcm import _reads_uv_partials
    from pmint.support import bitmap_texture
    bsdf = {"type": "bumpmap", "arbitrary": bitmap_texture("bump"), "scale": 0.5,
            "bsdf": {"type": "roughplastic"}}

    def scene(instanced):
        d = {"type": "scene", "l": {"type": "point", "position": [0, 0, 3],
                                    "intensity": {"type": "rgb", "value": [10, 10, 10]}},
             "floor": {"type": "rectangle", "bsdf": diffuse([0.5] * 3),
                       "to_world": mi.ScalarTransform4f().translate([0, 0, -1]).scale(3)},
             "sensor": {"type": "perspective", "to_world": mi.ScalarTransform4f().look_at(
                 origin=[0, -4, 2], target=[0, 0, -0.3], up=[0, 0, 1]),
                 "film": {"type": "hdrfilm", "width": 16, "height": 16,
                          "rfilter": {"type": "box"}}}}
        if instanced:
            d["grp"] = {"type": "shapegroup", "s": {"type": "sphere", "bsdf": bsdf}}
            d["inst"] = {"type": "instance", "shapegroup": {"type": "ref", "id": "grp"}}
        else:
            d["s"] = {"type": "sphere", "bsdf": bsdf}
        return mi.load_dict(d)
    inst = scene(True)
    assert _reads_uv_partials(inst)
    df, f_max, _, _, hits = _record_eval_gap(inst)
    assert hits > 512 and df <= 1e-4 * f_max, (df, f_max)
    imgs = [np.array(mi.render(scene(i), integrator=mi.load_dict({"type": "bdpt", "max_depth": 4}),
                               spp=4, seed=1)) for i in (False, True)]
    assert np.allclose(imgs[1], imgs[0], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("aniso", [False, True])
def test_compact_vertex_frame_evaluates_isotropic_bsdfs_as_the_full_one(aniso):
    """Without tangents a stored vertex's frame is rebuilt around its shading normal: an
    isotropic BSDF evaluates there as at the original interaction (a rotation about n), an
    anisotropic one does not, which is why its scenes keep the frame."""
    import drjit as dr
    from pmint.integrators.vcm import LightVertices
    bsdf = ANISO if aniso else {"type": "roughconductor", "distribution": "ggx", "alpha": 0.2}
    scene = _sphere_scene(bsdf)
    n = 256
    rng = np.random.default_rng(5)
    o = mi.Point3f(*[mi.Float(v) for v in rng.normal(size=(3, n)) * 3.0])
    si = scene.ray_intersect(mi.Ray3f(o, dr.normalize(-o)))
    valid = si.is_valid()
    assert dr.all(valid)
    verts = LightVertices(geometry=("p", "n", "n_s", "wi"))
    verts.records.allocate(n)
    rec = {k: dr.zeros(tp, n) for k, tp in verts.records.fields.items()}
    rec.update(LightVertices.record(si, si.bsdf(), False))
    verts.records.store(rec, dr.arange(mi.UInt32, n), True)
    verts.records.count = n
    si_l, back = verts.interaction(dr.arange(mi.UInt32, n), valid, ("bsdf",))
    wo_world = dr.normalize(si.n + mi.Vector3f(*[mi.Float(v) for v in rng.normal(size=(3, n)) * 0.5]))
    ctx = mi.BSDFContext()
    f0 = np.array(si.bsdf().eval(ctx, si, si.to_local(wo_world), valid))
    f1 = np.array(back["bsdf"].eval(ctx, si_l, si_l.to_local(wo_world), valid))
    assert (f0 > 0).mean() > 0.5
    close = np.allclose(f1, f0, rtol=1e-4, atol=1e-6)
    assert close != aniso


@pytest.mark.parametrize("subset", [False, True])
def test_selection_by_scatter_is_the_selection_by_gather(subset):
    """Merging's selection writes each stored record where the grid's order puts it
    (Records.place, through the vertices' ranks); it is the selection that gathers them
    through slot_of, word for word: of every vertex, and of a subset (media scenes select
    the surface vertices apart from the medium ones)."""
    import drjit as dr
    from pmint.integrators.vcm import LightVertices
    n = 1000
    rng = np.random.default_rng(7)
    slot_of = rng.permutation(n).astype(np.uint32)         # vertex i is stored at slot_of[i]
    rank = np.empty(n, np.uint32)
    rank[slot_of] = np.arange(n, dtype=np.uint32)
    verts = LightVertices()
    verts.records.allocate(n)
    vals = {"p": mi.Point3f(*[mi.Float(rng.normal(size=n)) for _ in range(3)]),
            "beta": mi.Spectrum(*[mi.Float(rng.random(n)) for _ in range(3)]),
            "dvcm": mi.Float(rng.random(n)), "depth": mi.UInt32(rng.integers(0, 9, n)),
            "path": mi.UInt32(np.arange(n)), "rank": mi.UInt32(rank)}
    rec = {k: dr.zeros(tp, n) for k, tp in verts.records.fields.items()}
    rec.update(vals)
    verts.records.store(rec, dr.arange(mi.UInt32, n), True)
    verts.records.count = n
    verts.slot_of = mi.UInt32(slot_of)
    keep = rng.permutation(n)[:n // 3] if subset else rng.permutation(n)
    order = mi.UInt32(keep.astype(np.uint32))
    names = ("wi", "n", "p", "beta", "dvcm", "dvm", "depth")
    by_gather = verts.select(order, names)
    verts.rank = mi.UInt32(rank)
    by_scatter = verts.select(order, names)
    assert by_scatter.stride == by_gather.stride == 16 and len(by_scatter) == len(keep)
    assert np.array_equal(np.array(by_scatter.data).view(np.uint32),
                          np.array(by_gather.data).view(np.uint32))
    back = by_scatter.load(("p", "depth"), dr.arange(mi.UInt32, len(keep)))
    src = slot_of[keep]
    assert np.array_equal(np.array(back["depth"]), np.array(vals["depth"])[src])
    assert np.array_equal(np.array(back["p"]), np.array(vals["p"])[:, src])


@pytest.mark.parametrize("mode, max_depth, scene_name", [
    ("vcm", 12, "pool"), ("bpt", 12, "pool"), ("vcm", 4, "pool"), ("lt", 12, "cornell-box")])
def test_buffer_regrowth_gives_the_same_image(mode, max_depth, scene_name, monkeypatch):
    """A light vertex buffer that overflows is grown and the light pass traced again: the
    image is the one a large enough buffer gives, and the same seed gives the same image,
    bit for bit; max_depth 4 ends the sub-paths before Russian roulette. Mode lt stores no
    vertex, but its splats go to the buffer too (on the Cornell box: light tracing sees
    nothing through the pool's water)."""
    from pmint.integrators.vcm import VCM
    scene = load_scene(scene_name, res=24)
    retraced = []

    def run():
        integ = integrator(mode, max_depth=max_depth)
        img = np.array(mi.render(scene, integrator=integ, spp=2, seed=7))
        retraced.append(integ.stats["passes_retraced"])
        return img

    monkeypatch.setattr(VCM, "INITIAL_CAPACITY", 0.5)
    small = run()
    monkeypatch.setattr(VCM, "INITIAL_CAPACITY", 16)
    large, again = run(), run()
    assert retraced[0] >= 1 and retraced[1:] == [0, 0], retraced
    np.testing.assert_array_equal(small, large)
    np.testing.assert_array_equal(again, large)
    assert small.mean() > 0


@pytest.mark.parametrize("mode", ["vcm", "bpt", "lt"])
def test_same_seed_gives_the_same_image(mode):
    """Renders at one seed are bit-identical. The light tracer's splats into shared pixels
    were float atomic adds from two threads, in an order that changed from run to run (6
    of 6 re-renders like these differed, by 1-2 ulp, before they became fixed-point sums:
    vcm._add_in_any_order; mode lt, which stores no vertex, added them inside its loop
    until 2026-12-24, and 4 of 4 re-renders differed). A race: on a one-core machine it
    would pass either way."""
    scene = load_scene("cornell-box-spheres", res=64)
    integ = integrator(mode)
    first = np.array(mi.render(scene, integrator=integ, spp=4, seed=3))
    for _ in range(4):
        np.testing.assert_array_equal(np.array(mi.render(scene, integrator=integ, spp=4,
                                                         seed=3)), first)


@pytest.mark.parametrize("magnitude", [1e-25, 1.0, 1e30])
def test_sums_in_any_order_are_the_same_and_accurate(magnitude):
    """_add_in_any_order: the same sums, bit for bit, whatever the order of the adds (lanes
    permuted), and each pixel within its bound of the float64 sum (u/2 per add, u =
    2^(ceil log2 max + ceil log2 n - 62)) and two float32 roundings, over values spanning
    10^-12 to 1 of the largest and at any overall scale (above float32's denormals, which
    the kernels flush to zero, as they did in the float adds); zeros add nothing."""
    import drjit as dr
    from pmint.integrators.vcm import _add_in_any_order
    rng = np.random.default_rng(5)
    n, pixels = 200_000, 300
    vals = (magnitude * 10.0 ** rng.uniform(-12, 0, (3, n))).astype(np.float32)
    pix = rng.integers(0, pixels + 20, n).astype(np.uint32)     # some beyond: masked off
    keep = pix < pixels

    def add(order, values):
        target = mi.Color3f(dr.full(mi.Float, 0.5 * magnitude, pixels))
        _add_in_any_order(target, [mi.Float(v[order]) for v in values], mi.UInt32(pix[order]),
                          mi.Bool(keep[order]), n)
        return np.array(target).T                               # (pixels, 3)

    a = add(np.arange(n), vals)
    b = add(rng.permutation(n), vals)
    np.testing.assert_array_equal(a, b)
    ref = np.stack([np.bincount(pix[keep], v[keep].astype(np.float64), pixels) for v in vals],
                   axis=1) + 0.5 * magnitude
    u = 2.0 ** (math.ceil(math.log2(vals[:, keep].max())) + math.ceil(math.log2(n)) - 62)
    bound = np.bincount(pix[keep], minlength=pixels)[:, None] * u / 2 + \
        np.abs(ref) * 2.0 ** -23                                 # and float32's roundings
    assert np.all(np.abs(a - ref) <= bound)
    zero = add(np.arange(n), np.zeros_like(vals))
    np.testing.assert_array_equal(zero, np.float32(0.5 * magnitude))
