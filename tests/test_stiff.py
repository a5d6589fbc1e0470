"""Stiff and extreme cases (issue 7): scale, light, materials, radii, sizes, bad input.

Every case runs on every integrator it applies to; vcm and bdpt join automatically once they
are registered (unknown integrators get a small default configuration). What must hold in
each: no pixel is NaN or Inf, a zero answer is exactly zero, and where an analytic answer
exists the image matches it within a tolerance derived from the noise it has.
docs/stiff_cases.md tabulates every case and what each integrator does.

The energy check is a closed diffuse sphere (radius R, albedo a) lit from inside by a point
light of intensity I (power Φ = 4πI), seen from inside. On a sphere the form factor between
two surface elements is dA/(4πR²) whatever their positions, so light reflected once or more
arrives uniformly: the flux leaving the walls after the first hit is aΦ, after the second
a²Φ, ..., and the indirect irradiance is E_ind = (aΦ + a²Φ + ...)/(4πR²) = aΦ/((1-a)4πR²)
everywhere, while the direct part E_d(x) = I cosθ/d² is not uniform (the light is off
centre). The radiance of the wall is

    L(x) = a/π · (I cosθ/d² + a I / ((1-a) R²))        (Φ = 4πI)

and a photon density estimate needs no curvature correction: a ball of radius r centred on
a sphere cuts out a cap of area exactly πr² (Archimedes).
"""
import logging
import math
import time

import mitsuba as mi
import numpy as np
import pytest

import pmint
from conftest import SCENES, diffuse
from render_utils import primary_hits



def T():
    """mi.ScalarTransform4f() of the current variant (set by the conftest fixture)."""
    return mi.ScalarTransform4f()


INTEGRATORS = [n for n in ("photonmapper", "sppm", "ppm", "vcm", "bdpt") if n in pmint.registry.PLUGINS]
KNOWN = ("photonmapper", "sppm", "ppm")
#: Key of each known integrator's photon count per pass or map.
PHOTON_KEY = {"photonmapper": "global_photons", "sppm": "photon_count", "ppm": "photon_count",
              "vcm": "light_path_count", "bdpt": "light_path_count"}
#: Small configurations; spp is camera samples (photonmapper) or iterations (sppm, ppm).
SMALL = {"photonmapper": ({"global_photons": 20_000, "caustic_photons": 20_000,
                           "direct_samples": 2, "glossy_samples": 8}, 4),
         "sppm": ({"photon_count": 20_000}, 16),
         "ppm": ({"photon_count": 20_000}, 16),
         # iterations of 4096 light paths and one eye path per pixel (a 1x1 image needs the
         # iterations: one eye path each)
         "vcm": ({"light_path_count": 4096}, 64),
         "bdpt": ({"light_path_count": 4096}, 64)}
#: Photons-only variants of the known integrators (exercise photon emission of each light).
PHOTONS_ONLY = {"photonmapper": {"final_gather": False}, "sppm": {"direct": "photons"},
                "ppm": {"direct": "photons"}}
LIGHT_POS = np.array([0.1, -0.2, 0.05])


def config(name, photons=None, **kw):
    """(plugin dict, spp) of a small render; unknown integrators: {"type": name}, spp 4."""
    if name not in SMALL:
        return {"type": name, **kw}, 4
    props, spp = SMALL[name]
    props = dict(props)
    if photons is not None:
        props[PHOTON_KEY[name]] = photons
        if name == "photonmapper":
            props["caustic_photons"] = photons
    return {"type": name, **props, **kw}, spp


def render(scene, name, photons=None, spp=None, seed=0, **kw):
    props, n = config(name, photons, **kw)
    integ = mi.load_dict(props)
    img = np.array(mi.render(scene, integrator=integ, spp=spp or n, seed=seed))
    assert np.isfinite(img).all(), f"{name}: non-finite pixels"
    assert (img >= 0).all(), f"{name}: negative pixels"
    return img, integ


def film(res):
    return {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}


def point(pos, I=1.0):
    return {"type": "point", "position": list(map(float, pos)),
            "intensity": {"type": "rgb", "value": [I] * 3}}


# ---------------------------------------------------------------------- the sphere furnace

def sphere_scene(albedo=0.5, scale=1.0, shift=0.0, I=1.0, res=8):
    """Closed sphere (radius ``scale``, centre (shift, 0, 0)), light off centre, camera at
    the centre looking along +z with a 90° field of view."""
    o = np.array([shift, 0.0, 0.0])
    return mi.load_dict({
        "type": "scene",
        "light": point(LIGHT_POS * scale + o, I),
        "sphere": {"type": "sphere", "radius": scale, "center": list(o), "flip_normals": True,
                   "bsdf": diffuse([albedo] * 3)},
        "sensor": {"type": "perspective", "fov": 90, "near_clip": 1e-3 * scale,
                   "to_world": T().look_at(list(o), list(o + [0, 0, scale]), [0, 1, 0]),
                   "film": film(res)}})


def direct_irradiance(scene, light, sub=4):
    """Per pixel, the footprint average of I cosθ/d² (I = 1) at the primary hits."""
    p, n, _ = primary_hits(scene, sub=sub)
    d = light - p
    d2 = (d * d).sum(-1)
    return (np.abs((n * d).sum(-1)) / np.sqrt(d2) / d2).mean(axis=(2, 3))


def furnace_radiance(scene, a, scale=1.0, shift=0.0, I=1.0):
    """L(x) of the module docstring, per pixel."""
    E_d = direct_irradiance(scene, LIGHT_POS * scale + [shift, 0, 0]) * I
    return a / math.pi * (E_d + a * I / ((1 - a) * scale * scale))


def assert_mean_ratio(img, ref, z_max=4.5, bias=0.0, what=""):
    """The mean over pixels of img/ref is 1 within z_max standard errors (+ a stated bias).

    The standard error is the pixel scatter / sqrt(pixels): the pixels' estimates are
    independent where their search disks do not overlap (8x8 pixels span ~0.25 R on the
    wall against radii of ~0.1 R here) and their noise dominates the footprint's.
    """
    r = img[..., 0] / ref
    se = r.std(ddof=1) / math.sqrt(r.size)
    err = abs(r.mean() - 1)
    assert err < z_max * se + bias, f"{what}: mean ratio {r.mean():.4f}, std error {se:.4f}"


@pytest.mark.parametrize("scale, shift, power", [
    (1.0, 0.0, 1.0), (1e-3, 0.0, 1.0), (1e4, 0.0, 1.0), (1.0, 1e4, 1.0),
    (1.0, 0.0, 1e-6), (1.0, 0.0, 1e9)])
@pytest.mark.parametrize("name", INTEGRATORS)
def test_sphere_furnace_scale_translation_power(name, scale, shift, power):
    """Energy is neither created nor lost: scaled by 1e-3 and 1e4, moved 1e4 from the origin
    (float32 spacing there ~1e-3 against radii ~0.05: 50 spacings), powers 1e-6 .. 1e9.
    Measured: mean ratios 0.98-1.005 with standard errors ~0.004-0.007."""
    a = 0.5
    scene = sphere_scene(a, scale, shift, power)
    img, _ = render(scene, name)
    ref = furnace_radiance(scene, a, scale, shift, power)
    # A 1 % allowance for the curvature bias of the direct part's blur (d⁻² is convex) and
    # for the float32 quantisation of the far scene.
    assert_mean_ratio(img, ref, bias=0.01, what=f"{name} scale {scale} shift {shift} I {power}")


def test_far_from_origin_warns_about_position_precision(caplog):
    """At 1e5 from the origin float32 positions are 7.8e-3 apart: lookup radii of a few
    hundredths are ~10 spacings, which the integrators say (and still render finitely)."""
    scene = sphere_scene(0.5, 1.0, 1e5)
    for name in [n for n in INTEGRATORS if n in KNOWN]:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="pmint"):
            render(scene, name, photons=5_000, spp=2)
        assert "position spacings" in caplog.text, name


def cornell_spheres_moved(shift, res=16, spp=4):
    """scenes/cornell-box-spheres.xml (a 2 x 2 x 2 room, area light 0.01 below the ceiling,
    chrome and glass spheres of radius 0.3 resting 1 mm above the floor) moved by
    (shift, 0, 0): every transform gets a final translation, the sphere centres move."""
    import re
    txt = (SCENES / "cornell-box-spheres.xml").read_text()
    s = float(shift)
    txt = txt.replace("</transform>", f'<translate value="{s!r}, 0, 0"/></transform>')

    def move(m):
        x, y, z = (float(v) for v in m.group(1).split(","))
        return f'<point name="center" value="{x + s!r}, {y!r}, {z!r}"/>'

    txt = re.sub(r'<point name="center" value="([^"]+)"/>', move, txt)
    return mi.load_string(txt, res=str(res), spp=str(spp), integrator="path")


def _path_ratio(shift, res):
    """Image mean of Mitsuba's ``path`` moved by ``shift`` over unmoved: its own loss to ray
    offsets of 1500 ε (1 + |p|) (0.9 units at 1e4); measured 0.943 at 1e4, 0.61 at 1e5."""
    props = {"type": "path", "max_depth": 64}
    a = render_plain(cornell_spheres_moved(0.0, res), props, 256)
    b = render_plain(cornell_spheres_moved(shift, res), props, 256)
    return b.mean() / a.mean()


def render_plain(scene, props, spp, seed=1):
    return np.array(mi.render(scene, integrator=mi.load_dict(props), spp=spp, seed=seed))


@pytest.mark.parametrize("name", INTEGRATORS)
def test_cornell_specular_spheres_moved_1e4(name):
    """The mirror/glass Cornell box moved 1e4 from the origin keeps its image mean within
    the loss of Mitsuba's ``path`` there plus 4.5 standard errors (issue 16).

    Measured (32x32, before -> after the ray offsets of pmint.tracing.rays): photonmapper
    +3.7 % -> -2.7 %, sppm +2.7 % -> -2.6 %, ppm -3.4 %, vcm +2.1 %, bdpt +2.0 %; path -5.7 %.
    (The issue's -9 %/-8 % came from its own scene; the causes were the same: Mitsuba's
    offsets of 0.9 started light photons mid-room, skipped the spheres' shadows and contact
    caustics, and put refracted rays outside the glass.) What is left is the floor under
    the glass sphere: it lies 1 mm (one float32 spacing) below the sphere, less than any
    safe offset, so rays leaving the sphere's bottom pass through the floor."""
    res = 16
    path_loss = abs(1.0 - _path_ratio(1e4, res))
    ref, _ = render(cornell_spheres_moved(0.0, res), name, seed=1)
    img, _ = render(cornell_spheres_moved(1e4, res), name, seed=1)
    ratio = img.mean() / ref.mean()
    # The two renders share their seeds; the standard error of the mean of the pixel
    # differences bounds the noise of the ratio.
    se = (img - ref).std(ddof=1) / math.sqrt(img.size) / ref.mean()
    assert abs(ratio - 1.0) < path_loss + 4.5 * se, \
        f"{name}: mean ratio {ratio:.4f} (path {1 - path_loss:.4f}, std error {se:.4f})"


@pytest.mark.parametrize("name", INTEGRATORS)
def test_cornell_specular_spheres_moved_1e5_warns(name, caplog):
    """At 1e5 float32 positions are 7.8e-3 apart, radii of a few hundredths a few spacings:
    every density estimator says so on the ``pmint`` logger (no silent loss) and renders
    finitely. bdpt has no radius; it stays within path's loss there (path: -39 %)."""
    res = 16
    with caplog.at_level(logging.WARNING, logger="pmint"):
        img, _ = render(cornell_spheres_moved(1e5, res), name, spp=2 if name in KNOWN else None,
                        photons=5_000 if name in KNOWN else None, seed=1)
    if name == "bdpt":
        ref, _ = render(cornell_spheres_moved(0.0, res), name, seed=1)
        assert abs(img.mean() / ref.mean() - 1.0) < abs(1.0 - _path_ratio(1e5, res))
    else:
        assert "position spacings" in caplog.text, name


@pytest.mark.parametrize("name", INTEGRATORS)
def test_albedo_zero_is_exactly_zero(name):
    """Albedo 0 everywhere and the point light unseen: every pixel is exactly 0."""
    img, _ = render(sphere_scene(0.0), name, photons=5_000, spp=2)
    assert (img == 0).all()


@pytest.mark.parametrize("name", INTEGRATORS)
def test_albedo_one_terminates_at_the_reported_cap(name):
    """Albedo 1 in the closed sphere with max_depth -1: Russian roulette never ends a path
    (q = 1), so the safety cap of C = 1024 bounces does, and the stats report every path.

    With every depth d >= 2 uniform at I (R = 1), sppm/ppm (photons of depth 2..C, the
    direct part by emitter sampling) converge to L = (E_d + (C - 1) I)/π; the
    photonmapper's final gather adds one camera-side bounce over photons of depth 1..C:
    L = (E_d + C I)/π. Unknown integrators: finite and terminating only.
    """
    from pmint.tracing.photons import SAFETY_MAX_DEPTH as C
    scene = sphere_scene(1.0)
    t = time.perf_counter()
    img, integ = render(scene, name, photons=500, spp=1)
    assert time.perf_counter() - t < 120
    if name not in KNOWN:
        return
    paths = integ.stats.get("global_paths") if name == "photonmapper" else integ.stats["photon_paths"]
    # A path may slip out of the sphere through float32 rounding (1 of 2000 was seen).
    assert integ.stats["paths_capped"] >= 0.99 * paths > 0, integ.stats
    extra = C if name == "photonmapper" else C - 1
    ref = (direct_irradiance(scene, LIGHT_POS) + extra) / math.pi
    assert_mean_ratio(img, ref, what=name)


@pytest.mark.parametrize("alpha", [0.01, 0.99])
@pytest.mark.parametrize("mode", ["per_pixel", "global"])
@pytest.mark.parametrize("name", [n for n in ("sppm", "ppm") if n in INTEGRATORS])
def test_alpha_extremes(name, mode, alpha):
    """α = 0.01 (radius shrinks fast: noisy) and 0.99 (barely shrinks): both unbiased on
    the furnace, whose indirect light is uniform (blur costs nothing there)."""
    key = "alpha" if mode == "per_pixel" else "global_alpha"
    scene = sphere_scene(0.5)
    img, _ = render(scene, name, spp=8, radius_mode=mode, **{key: alpha})
    assert_mean_ratio(img, furnace_radiance(scene, 0.5), bias=0.01, what=f"{name} {key}={alpha}")


@pytest.mark.parametrize("name", [n for n in INTEGRATORS if n in KNOWN])
def test_tiny_radius_finds_no_photon(name):
    """A radius of 1e-7 R finds no photon anywhere: the photon part is exactly zero and the
    image is the direct light alone (emitter sampling), a/π · I cosθ/d²."""
    scene = sphere_scene(0.5)
    kw = ({"global_lookup_radius": 1e-7, "caustic_lookup_radius": 1e-7}
          if name == "photonmapper" else {"initial_radius": 1e-7})
    img, _ = render(scene, name, **kw)
    ref = 0.5 / math.pi * direct_irradiance(scene, LIGHT_POS)
    assert_mean_ratio(img, ref, bias=0.01, what=name)


@pytest.mark.parametrize("name", [n for n in INTEGRATORS if n in KNOWN])
def test_huge_radius(name):
    """A lookup radius larger than the scene: the photonmapper's k nearest photons set the
    radius anyway (the answer is unchanged); sppm/ppm's disks then hold every photon but
    are normalised by π r² > the sphere's area, so the photon part is too small: energy is
    lost, never created, and nothing is NaN."""
    scene = sphere_scene(0.5)
    ref = furnace_radiance(scene, 0.5)
    if name == "photonmapper":
        img, _ = render(scene, name, global_lookup_radius=1e3, caustic_lookup_radius=1e3)
        assert_mean_ratio(img, ref, bias=0.01, what=name)
    else:
        img, _ = render(scene, name, initial_radius=10.0)
        direct = 0.5 / math.pi * direct_irradiance(scene, LIGHT_POS)
        # (ppm's one fixed visible point per pixel is not the footprint average: means.)
        assert 0.99 * direct.mean() <= img[..., 0].mean() < ref.mean()


# ---------------------------------------------------------------------- lights over a plane

ENV = None


def lights():
    global ENV
    if ENV is None:
        ENV = mi.Bitmap(np.ones((16, 32, 3), np.float32))
    return {
        "point": point([0, 0, 1]),
        "spot": {"type": "spot", "cutoff_angle": 60, "beam_width": 55,
                 "to_world": T().look_at([0, 0, 1], [0, 0, 0], [0, 1, 0])},
        "directional": {"type": "directional", "direction": [0, 0, -1]},
        "area": {"type": "rectangle", "to_world": T().translate([0, 0, 1]) @ T().scale(0.5)
                 @ T().rotate([1, 0, 0], 180),
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1.0] * 3}}},
        "constant": {"type": "constant"},
        "envmap": {"type": "envmap", "bitmap": ENV},
    }


def cam_height(kind):
    """Camera height: under the area light (at z = 1), which would hide the plane's centre."""
    return 0.9 if kind == "area" else 3.0


def plane_scene(light, res=8, height=3.0):
    return mi.load_dict({
        "type": "scene", "light": light,
        "plane": {"type": "rectangle", "to_world": T().scale([5, 5, 1]), "bsdf": diffuse([0.5] * 3)},
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": T().look_at([0, 0, height], [0, 0, 0], [0, 1, 0]),
                   "film": film(res)}})


def rect_irradiance(x, y, h, half):
    """Irradiance at (x, y, 0) from a Lambertian square of radiance 1 and half-size ``half``
    facing down at height h: the corner formula summed over four signed sub-rectangles."""
    def corner(a, b):  # rectangle [0, a] x [0, b] seen from below its corner, signs kept
        A, B = np.abs(a) / h, np.abs(b) / h
        F = (A / np.sqrt(1 + A * A) * np.arctan(B / np.sqrt(1 + A * A))
             + B / np.sqrt(1 + B * B) * np.arctan(A / np.sqrt(1 + B * B))) / (2 * math.pi)
        return np.sign(a) * np.sign(b) * F
    F = sum(corner(sx * half - x, sy * half - y) * sx * sy * 1.0
            for sx in (-1, 1) for sy in (-1, 1))
    return math.pi * np.abs(F)


def light_reference(kind, scene):
    """Per-pixel radiance of the plane (ρ = 0.5) under each light, footprint-averaged."""
    p, _, _ = primary_hits(scene, sub=4)
    x, y = p[..., 0], p[..., 1]
    if kind in ("point", "spot"):     # the spot's beam (55°) covers the view (< 49°)
        E = 1.0 / (x * x + y * y + 1.0) ** 1.5
    elif kind == "directional":
        E = np.ones_like(x)
    elif kind == "area":
        E = rect_irradiance(x, y, 1.0, 0.5)
    else:                             # constant / uniform envmap of radiance 1: E = π
        E = np.full_like(x, math.pi)
    return (0.5 / math.pi * E).mean(axis=(2, 3))


@pytest.mark.parametrize("photons_only", [False, True])
@pytest.mark.parametrize("kind", ["point", "spot", "directional", "area", "constant", "envmap"])
@pytest.mark.parametrize("name", INTEGRATORS)
def test_every_light_type_over_a_plane(name, kind, photons_only):
    """The plane sees only direct light. Default settings sample the emitter (noise: the
    footprint and the emitter samples); photons-only settings estimate it from photons,
    whose count sets the noise: the image mean's relative error is about 1/sqrt(n) with n
    the photons landing in the view (E_mean · A_view · N/Φ_total per pass; photons_only
    runs use 40 000 per pass)."""
    if photons_only and name not in PHOTONS_ONLY:
        pytest.skip("photons-only mode of a known integrator")
    scene = plane_scene(lights()[kind], height=cam_height(kind))
    ref = light_reference(kind, scene)
    extra = PHOTONS_ONLY[name] if photons_only else {}
    photons = 40_000 if photons_only else None
    img, integ = render(scene, name, photons=photons, **extra)
    if not photons_only:
        assert_mean_ratio(img, ref, bias=0.005, what=f"{name} {kind}")
        return
    from pmint.tracing.emission import emitter_powers
    half = cam_height(kind) * math.tan(math.radians(15))
    passes = 1 if name == "photonmapper" else SMALL[name][1] * 0.5   # α keeps ~half
    n = ref.mean() * math.pi / 0.5 * (2 * half) ** 2 * 40_000 / emitter_powers(scene).total
    sigma = 1 / math.sqrt(n * passes)
    err = abs(img[..., 0].mean() / ref.mean() - 1)
    assert err < 4.5 * sigma + 0.01, (name, kind, img.mean(), ref.mean(), sigma)


# ---------------------------------------------------------------------- exact zeros

def cam(origin, target, res=8, up=(0, 0, 1)):
    return {"type": "perspective", "fov": 40, "to_world": T().look_at(origin, target, list(up)),
            "film": film(res)}


ZERO_SCENES = {
    # A light in a closed two-sided box over a floor 0.5 below it, seen from outside.
    "enclosed_light": lambda: {
        "light": point([0.3, 0.2, 0.1]),
        "box": {"type": "cube", "bsdf": {"type": "twosided", "bsdf": diffuse([0.8] * 3)}},
        "floor": {"type": "rectangle", "to_world": T().translate([0, 0, -1.5]) @ T().scale(5),
                  "bsdf": diffuse([0.5] * 3)},
        "sensor": cam([3, -4, 2.5], [0, 0, 0])},
    "no_emitter": lambda: {"s": {"type": "sphere", "bsdf": diffuse([0.5] * 3)},
                           "sensor": cam([0, 0, 4], [0, 0, 0], up=(0, 1, 0))},
    "zero_power": lambda: {"light": point([0, 0, 2], 0.0),
                           "s": {"type": "sphere", "bsdf": diffuse([0.5] * 3)},
                           "sensor": cam([0, 0, 4], [0, 0, 0], up=(0, 1, 0))},
    "zero_area": lambda: {
        "light": {"type": "rectangle", "to_world": T().translate([0, 0, 2]) @ T().scale([0.0, 0.5, 1]),
                  "emitter": {"type": "area"}},
        "s": {"type": "sphere", "bsdf": diffuse([0.5] * 3)},
        "sensor": cam([0, 0, 4], [0, 0, 0], up=(0, 1, 0))},
    # Only delta BSDFs: nothing can be stored, the point light is invisible.
    "only_delta": lambda: {
        "light": point([0, 0, 0.2]),
        "s": {"type": "sphere", "radius": 1.0, "bsdf": {"type": "conductor"}},
        "g": {"type": "sphere", "radius": 0.3, "center": [0.3, 0, -0.3], "bsdf": {"type": "dielectric"}},
        "sensor": cam([0, 0, 0.5], [0, 0, -1], up=(0, 1, 0))},
    # One-sided diffuse plane (normal +z) lit from below, camera below: Mitsuba's diffuse is
    # black from behind.
    "one_sided_back": lambda: {
        "light": point([0, 0, -1]),
        "plane": {"type": "rectangle", "to_world": T().scale(5), "bsdf": diffuse([0.5] * 3)},
        "sensor": cam([0, 0, -3], [0, 0, 0], up=(0, 1, 0))},
    # Two-sided plane lit from below, camera above: light does not pass through.
    "two_sided_through": lambda: {
        "light": point([0, 0, -1]),
        "plane": {"type": "rectangle", "to_world": T().scale(5),
                  "bsdf": {"type": "twosided", "bsdf": diffuse([0.5] * 3)}},
        "sensor": cam([0, 0, 3], [0, 0, 0], up=(0, 1, 0))},
    # Thin geometry: a slab 1e-3 thick lit from above, its underside seen from below.
    "thin_slab_underside": lambda: {
        "light": point([0, 0, 1]),
        "slab": {"type": "cube", "to_world": T().scale([3, 3, 5e-4]),
                 "bsdf": {"type": "twosided", "bsdf": diffuse([0.5] * 3)}},
        "sensor": cam([0.3, 0.2, -2], [0, 0, 0], up=(0, 1, 0))},
}


@pytest.mark.parametrize("case", list(ZERO_SCENES))
@pytest.mark.parametrize("name", INTEGRATORS)
def test_zero_answer_is_exactly_zero(name, case, caplog):
    """Where no light can reach the camera the image is 0.0, not noise. (Before issue 7 the
    enclosed box leaked light round its convex edges: a photon on the inside of one face
    passed the side test of the adjacent face's outside.)"""
    scene = mi.load_dict({"type": "scene", **ZERO_SCENES[case]()})
    with caplog.at_level(logging.INFO, logger="pmint"):
        img, integ = render(scene, name, photons=10_000, spp=2)
    assert (img == 0).all(), f"{name} {case}: {np.count_nonzero(img)} non-zero values, max {img.max()}"
    if case in ("no_emitter", "zero_power", "zero_area") and name in KNOWN:
        assert "no emitter" in caplog.text or "stored no photon" in caplog.text or \
            "positive power" in caplog.text, caplog.text


@pytest.mark.parametrize("name", INTEGRATORS)
def test_two_sided_lit_from_behind(name):
    """A two-sided plane lit and seen from its back: L = ρ/π · I cosθ/d² (as from the front)."""
    scene = mi.load_dict({"type": "scene", "light": point([0, 0, -1]),
                          "plane": {"type": "rectangle", "to_world": T().scale(5),
                                    "bsdf": {"type": "twosided", "bsdf": diffuse([0.5] * 3)}},
                          "sensor": {"type": "perspective", "fov": 30,
                                     "to_world": T().look_at([0, 0, -3], [0, 0, 0], [0, 1, 0]),
                                     "film": film(8)}})
    img, _ = render(scene, name)
    p, _, _ = primary_hits(scene, sub=4)
    ref = (0.5 / math.pi / (p[..., 0] ** 2 + p[..., 1] ** 2 + 1) ** 1.5).mean(axis=(2, 3))
    assert_mean_ratio(img, ref, bias=0.005, what=name)


# ---------------------------------------------------------------------- near-specular BSDFs

@pytest.mark.parametrize("name", INTEGRATORS)
def test_near_specular_rough_conductor_and_dielectric(name):
    """Rough conductor and dielectric at α = 1e-3 (f up to ~1e5) and a rough dielectric at
    0.3 over a floor: finite, and the floor beside the spheres (direct light by emitter
    sampling and the weak indirect light) is what the same scene with the delta BSDFs
    gives: the α → 0 limit."""
    def scene(rough):
        c = {"type": "roughconductor", "alpha": 1e-3} if rough else {"type": "conductor"}
        g = {"type": "roughdielectric", "alpha": 1e-3} if rough else {"type": "dielectric"}
        return mi.load_dict({
            "type": "scene", "light": point([0, 0, 3], 10.0),
            "c": {"type": "sphere", "radius": 0.4, "center": [-0.5, 0, 0.4], "bsdf": c},
            "g": {"type": "sphere", "radius": 0.4, "center": [0.5, 0, 0.4], "bsdf": g},
            "g2": {"type": "sphere", "radius": 0.3, "center": [0, 0.8, 0.3],
                   "bsdf": {"type": "roughdielectric", "alpha": 0.3}},
            "floor": {"type": "rectangle", "to_world": T().scale(3), "bsdf": diffuse([0.5] * 3)},
            "sensor": cam([0, -3, 3], [0, 0, 0], res=8)})
    rough, _ = render(scene(True), name, photons=10_000)
    smooth, _ = render(scene(False), name, photons=10_000)
    # Rows 6-7: floor in front of the spheres (no caustic, no sphere in view).
    a, b = rough[6:, :, 0].mean(), smooth[6:, :, 0].mean()
    assert a > 0 and abs(a / b - 1) < 0.03, (name, a, b)


# ---------------------------------------------------------------------- sizes

@pytest.mark.parametrize("name", INTEGRATORS)
def test_one_by_one_image(name):
    """A 1x1 image (the furnace's central pixel): finite and within 5 standard deviations of
    the analytic value (noise of one pixel: measured ~2-5 %)."""
    scene = sphere_scene(0.5, res=1)
    img, _ = render(scene, name)
    ref = furnace_radiance(scene, 0.5)
    assert img.shape[:2] == (1, 1)
    assert abs(img[0, 0, 0] / ref[0, 0] - 1) < 0.15, (img[0, 0, 0], ref[0, 0])


@pytest.mark.parametrize("name", [n for n in ("sppm",) if n in INTEGRATORS])
def test_4096_squared_image(name):
    """16.7 M pixels with 1 iteration of 1000 photons (6 s here): direct light by emitter
    sampling at every pixel, image mean against the analytic point-over-plane value."""
    scene = mi.load_dict({"type": "scene", "light": point([0, 0, 1]),
                          "plane": {"type": "rectangle", "bsdf": diffuse([0.5] * 3)},
                          "sensor": {"type": "perspective", "fov": 30,
                                     "to_world": T().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0]),
                                     "film": film(4096)}})
    img, _ = render(scene, name, photons=1_000, spp=1)
    assert img.shape == (4096, 4096, 3)
    h = 3 * math.tan(math.radians(15))
    u = (np.arange(4096) + 0.5) / 4096 * 2 * h - h
    x, y = np.meshgrid(u, u)
    ref = 0.5 / math.pi / (x * x + y * y + 1) ** 1.5
    assert abs(img[..., 0].mean() / ref.mean() - 1) < 2e-3


@pytest.mark.parametrize("name", INTEGRATORS)
def test_one_photon_per_pass(name):
    """One photon path per pass/map: finite, never below the direct light."""
    scene = sphere_scene(0.5)
    img, _ = render(scene, name, photons=1) if name in KNOWN else render(scene, name)
    direct = 0.5 / math.pi * direct_irradiance(scene, LIGHT_POS)
    assert img[..., 0].mean() >= 0.95 * direct.mean()


def test_2_26_photons_refused_before_tracing():
    """2^26 photon paths whose records exceed the budget are refused from the pilot of the
    first 16 K paths, before the pass is traced (tracing them all takes minutes)."""
    from pmint.tracing.photons import trace_photons
    scene = sphere_scene(0.9)
    t = time.perf_counter()
    with pytest.raises(MemoryError, match="n_paths=67108864"):
        trace_photons(scene, 1 << 26, memory_budget=1 << 30)
    assert time.perf_counter() - t < 20


@pytest.mark.parametrize("name", [n for n in INTEGRATORS if n in KNOWN])
def test_2_26_photons_through_the_integrator_name_the_parameter(name, monkeypatch):
    from pmint.tracing import photons
    monkeypatch.setattr(photons, "_default_budget", lambda: 1 << 30)
    scene = sphere_scene(0.9)
    raised(MemoryError, PHOTON_KEY[name], lambda: render(scene, name, photons=1 << 26, spp=1))


# ---------------------------------------------------------------------- bad input

def raised(exc_type, match, fn):
    """fn() raises exc_type matching ``match``, itself or as the cause of the error
    mi.render raises (it wraps an integrator's exception in a RuntimeError "see above")."""
    import re
    with pytest.raises(Exception) as info:
        fn()
    e = info.value
    while e is not None and not (isinstance(e, exc_type) and re.search(match, str(e))):
        e = e.__cause__ or e.__context__
    assert e is not None, f"no {exc_type.__name__} matching {match!r} in {info.value!r}"


def xml_integrator(name, body):
    return mi.load_string(f'<integrator version="3.0.0" type="{name}">{body}</integrator>')


@pytest.mark.parametrize("name", INTEGRATORS)
def test_bad_input_names_the_parameter(name):
    key = PHOTON_KEY.get(name, "max_depth")
    cases = [
        (f'<string name="{key}" value="many"/>', key),          # wrong type in XML
        (f'<float name="{key}" value="2.5"/>', key),            # non-integer count
        (f'<integer name="{key}" value="-7"/>', key),           # negative count
        ('<string name="no_such_parameter" value="x"/>', "no_such_parameter"),
    ]
    if name in KNOWN:
        mode, rk = (("kernel", "global_lookup_radius") if name == "photonmapper"
                    else ("radius_mode", "initial_radius"))
        cases += [(f'<string name="{mode}" value="bogus"/>', mode),
                  (f'<float name="{rk}" value="nan"/>', rk),
                  (f'<float name="{rk}" value="inf"/>', rk)]
    for body, word in cases:
        with pytest.raises(Exception, match=word):
            xml_integrator(name, body)


@pytest.mark.parametrize("name", INTEGRATORS)
def test_unsupported_sensors_and_films(name):
    """A film with sample_border, a sensor index past the end, a sensor that is not one:
    each a clear error."""
    integ = mi.load_dict(config(name)[0])
    d = {"type": "scene", "light": point([0, 0, 1]), "s": {"type": "sphere"}}
    bad_film = mi.load_dict({**d, "sensor": {"type": "perspective", "film": {
        "type": "hdrfilm", "width": 4, "height": 4, "sample_border": True}}})
    raised(Exception, "sample_border", lambda: mi.render(bad_film, integrator=integ, spp=1))
    raised(Exception, "sensor index 3", lambda: integ.render(bad_film, sensor=3, spp=1))
    with pytest.raises(Exception, match="sensor"):
        integ.render(mi.load_dict(d), sensor=object())


def test_unsupported_variants_refused_for_every_integrator():
    import subprocess
    import sys
    code = f"""
import pmint, mitsuba as mi
for v in ('scalar_rgb', 'llvm_ad_spectral'):
    mi.set_variant(v)
    for n in {INTEGRATORS!r}:
        try:
            mi.load_dict({{'type': n}})
            print('ACCEPTED', v, n)
        except Exception as e:
            print('REFUSED', v, n, 'scalar' in str(e) or 'spectral' in str(e))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith(("REFUSED", "ACCEPTED"))]
    assert len(lines) == 2 * len(INTEGRATORS), r.stdout + r.stderr
    assert all(ln.startswith("REFUSED") and ln.endswith("True") for ln in lines), lines
