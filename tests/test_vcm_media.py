"""vcm / bdpt in participating media (issue 14): the unbiased modes (bpt, pt, lt) against
Mitsuba's volpath, per 2 x 2 block and on the image mean (test_vcm.assert_unbiased: Welch
z-tests with Holm correction, the reference's variance from independent runs), on a
fog-filled Cornell box with the camera inside the fog, the same box with heterogeneous fog,
a null-bounded ball of fog and a dielectric ball filled with an hg medium. The merging modes
(vcm, bpm: merging at medium vertices in a ball) converge to volpath; stiff media stay
finite; scenes without media compile what they compiled.
"""
import numpy as np
import mitsuba as mi
import pytest

from test_media import fog_box
from test_vcm import assert_unbiased


def _ball_of(bsdf: str, phase=None, res=16) -> dict:
    """The Cornell box with a ball of fog (sigma_t 2, albedo 0.9) bounded by ``bsdf``."""
    d = mi.cornell_box()
    fog = {"type": "homogeneous", "id": "fog", "sigma_t": 2.0, "albedo": 0.9}
    if phase:
        fog["phase"] = {"type": "hg", "g": phase}
    d["fog"] = fog
    d["ball"] = {"type": "sphere", "center": [0.0, -0.45, 0.1], "radius": 0.5,
                 "bsdf": {"type": bsdf}, "interior": {"type": "ref", "id": "fog"}}
    for k in ("small-box", "large-box"):
        d.pop(k, None)
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = res
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    return d


def _spectral_fog_box(res=16) -> dict:
    """The fog box with an extinction that varies per channel (free flights sample one
    channel per sub-path, volpath's spectral MIS does the same with its own weights)."""
    d = fog_box(res=res)
    d["fog"]["sigma_t"] = {"type": "rgb", "value": [0.15, 0.3, 0.6]}
    return d


SCENES = {
    "fog box": lambda: fog_box(res=16),
    "spectral fog box": _spectral_fog_box,
    "heterogeneous fog box": lambda: fog_box(res=16, het=True),
    "null-bounded ball": lambda: _ball_of("null"),
    "dielectric ball, hg": lambda: _ball_of("dielectric", phase=0.6),
}
DEPTH = 12
_REF = {}


def _volpath_reference(name, runs=16, spp=512):
    """(scene, mean, variance of the mean, dof) of ``runs`` volpath renders (the numbers
    cached, the scene loaded anew: a scene kept alive slows every later render, conftest.py)."""
    scene = mi.load_dict(SCENES[name]())
    if name not in _REF:
        imgs = np.stack([np.array(mi.render(scene, integrator=mi.load_dict(
            {"type": "volpath", "max_depth": DEPTH}), spp=spp, seed=3000 + i))[..., :3]
            for i in range(runs)])
        _REF[name] = (imgs.mean(0), imgs.var(0, ddof=1) / runs, runs - 1)
    return (scene, *_REF[name])


#: What each mode is tested on. bpt: every scene. pt: not the dielectric ball, whose caustic
#: on the floor (L S D E) pt reaches only by hitting the light through the glass: rare bright
#: samples, and blocks that miss them come out low with a small variance (the block test's
#: premise fails; measured: 26 of 192 blocks low, the image mean right). lt: only the null
#: ball: it cannot see through the dielectric (a camera-side delta chain, as Mitsuba's
#: ptracer), and with the camera in the fog its estimate has infinite variance (a vertex at
#: distance d from the lens contributes ~1/d² in volume measure: ∫ d^-4 d² dd diverges).
CASES = [("bpt", 128, n) for n in SCENES] + \
    [("pt", 256, n) for n in ("fog box", "heterogeneous fog box", "null-bounded ball")] + \
    [("lt", 256, "null-bounded ball")]


@pytest.mark.parametrize("mode, iterations, name", CASES)
def test_unbiased_modes_agree_with_volpath(name, mode, iterations):
    scene, ref, ref_var, dof = _volpath_reference(name)
    integ = mi.load_dict({"type": "vcm", "mode": mode, "max_depth": DEPTH})
    part = integ.render_partial(scene, seed=21, iterations=iterations)
    assert integ.stats["nonfinite_dropped"] == 0
    assert_unbiased(part, ref, ref_var, dof, b=2, what=f"{mode} on {name}")


@pytest.mark.parametrize("plugin", ["bdpt", "vcm"])
@pytest.mark.parametrize("sigma,albedo", [(1e-4, 0.8), (1e3, 0.8), (5.0, 0.0), (5.0, 1.0),
                                          ("empty half", 0.8)])
def test_stiff_media_stay_finite(sigma, albedo, plugin):
    """Thin haze to nearly opaque fog, pure absorption, pure scattering, and a heterogeneous
    fog that is empty in half the box: finite images, no sample dropped as non-finite (the
    MIS quantities' T̃ and σ_t factors are clamped: vcm_media.py; dVCM with σ_t 1e3 would
    span e^±2000 otherwise); thin haze renders like the box without fog, opaque fog hides
    the walls."""
    props = {"type": plugin, "max_depth": 8, "hide_emitters": True}
    if sigma == "empty half":
        d = fog_box(res=8, het=True)
        g = np.full((8, 8, 8, 1), 1.0, dtype=np.float32)
        g[:, :, :4] = 0.0
        d["fog"]["sigma_t"]["grid"] = mi.VolumeGrid(g)
    else:
        d = fog_box(res=8, sigma=sigma, albedo=albedo)
    integ = mi.load_dict(props)
    img = np.array(mi.render(mi.load_dict(d), integrator=integ, spp=16, seed=3))[..., :3]
    assert np.isfinite(img).all() and (img >= 0).all()
    assert integ.stats["nonfinite_dropped"] == 0
    if sigma == 1e-4:
        clear = np.array(mi.render(mi.load_dict({**fog_box(res=8), "fog": {
            "type": "homogeneous", "sigma_t": 1e-9, "albedo": 0.0, "id": "fog"}}),
            integrator=mi.load_dict(props), spp=16, seed=3))[..., :3]
        assert img.mean() == pytest.approx(clear.mean(), rel=0.05)
    if sigma == 1e3:
        assert img.mean() < 1e-3


@pytest.mark.parametrize("het", [False, True], ids=["homogeneous", "heterogeneous"])
def test_no_kernel_compiled_after_the_first_iteration(het):
    from render_utils import assert_no_kernels_after_first_iteration
    import gc
    gc.collect()    # (as test_media's: instances awaiting collection change virtual calls)
    scene = mi.load_dict(fog_box(res=8, het=het))
    assert_no_kernels_after_first_iteration(scene, mi.load_dict({"type": "bdpt"}), 3)


@pytest.mark.parametrize("mode", ["vcm", "bpm"])
@pytest.mark.parametrize("name", ["fog box", "null-bounded ball"])
def test_merging_modes_converge_to_volpath(name, mode):
    """Consistent, not unbiased: the RMSE against volpath falls from 8 to 96 iterations
    (variance and the radii's bias shrink), and the image mean of 96 agrees within
    4 standard errors plus 2 % (the support matrix's bias allowance for vcm)."""
    scene, ref, ref_var, dof = _volpath_reference(name)
    rmse, part = [], None
    for n in (8, 96):
        integ = mi.load_dict({"type": "vcm", "mode": mode, "max_depth": DEPTH})
        part = integ.render_partial(scene, seed=5, iterations=n)
        rmse.append(float(np.sqrt(np.mean((part.mean() - ref) ** 2))))
        assert integ.stats["nonfinite_dropped"] == 0
        assert integ.stats["initial_volume_radius"] > 0
    assert rmse[1] < 0.6 * rmse[0], rmse
    m, v = part.mean(), part.variance()
    n_px = m.shape[0] * m.shape[1]
    se = np.sqrt(v.sum(axis=(0, 1)) / n_px ** 2 + ref_var.sum(axis=(0, 1)) / n_px ** 2)
    got, want = m.mean(axis=(0, 1)), ref.mean(axis=(0, 1))
    assert np.all(np.abs(got - want) < 4 * se + 0.02 * want), (got, want, se)


def test_volume_merging_layer():
    """bpm's light in the fog box comes from eye-path hits, surface merging and merging at
    medium vertices; the technique images add up to the image, and a scene without media has
    no channels for that layer."""
    props = {"type": "vcm", "mode": "bpm", "max_depth": DEPTH, "techniques": True}
    img = np.array(mi.render(mi.load_dict(fog_box(res=16)), integrator=mi.load_dict(props),
                             spp=8, seed=2))
    layers = [img[..., 3 + 3 * k: 6 + 3 * k] for k in range(5)]
    assert np.allclose(sum(layers), img[..., :3], rtol=1e-4, atol=1e-6)
    assert layers[4].mean() > 0.1 * img[..., :3].mean()    # (measured: 0.39)
    box = mi.cornell_box()
    box["sensor"]["film"]["width"] = box["sensor"]["film"]["height"] = 8
    clear = np.array(mi.render(mi.load_dict(box), integrator=mi.load_dict(props), spp=2, seed=2))
    assert clear.shape[-1] == 3 + 12       # (no medium: no volume_merging channels)


def test_no_media_no_change():
    """A scene without media takes none of vcm_media.py's paths: its light vertices keep
    their record layout (no medium fields)."""
    from pmint.integrators.vcm import LightVertices
    assert "medium" not in LightVertices().records.fields
    assert "medium" in LightVertices(media=True).records.fields


@pytest.mark.parametrize("mode", ["bpt", "vcm"])
def test_furnace_medium_sphere_of_albedo_one(mode):
    """A null-bounded sphere of albedo-1 medium under a constant environment of radiance 1:
    every pixel sees radiance 1 (energy is conserved; light paths start on the environment's
    disk in vacuum and enter the ball through its null boundary)."""
    from test_media import furnace_ball
    integ = mi.load_dict({"type": "vcm", "mode": mode, "max_depth": -1})
    part = integ.render_partial(mi.load_dict(furnace_ball()), seed=1, iterations=64)
    m, v = part.mean(), part.variance()
    assert np.isfinite(m).all() and integ.stats["nonfinite_dropped"] == 0
    se = np.sqrt(v.sum()) / m.size
    assert abs(m.mean() - 1.0) < 4 * se + (0.01 if mode == "vcm" else 0.0), (m.mean(), se)


def test_medium_without_emitter_is_black():
    d = fog_box(res=8)
    d.pop("light")
    img = np.array(mi.render(mi.load_dict(d), integrator=mi.load_dict({"type": "vcm"}), spp=2))
    assert np.isfinite(img).all() and float(np.abs(img).max()) == 0.0


def test_point_light_in_an_unbounded_medium_without_shapes():
    """No shape at all: bdpt renders it (against volpath's image mean); the merging modes,
    with no scene size to choose a radius from, ask for one by name."""
    from test_media import _infinite
    # (the light off the camera: at the camera's own position the image is infinite, the
    # single-scattering integral of I/t² diverging at t = 0)
    scene = _infinite({"type": "homogeneous", "id": "fog", "sigma_t": 1.0, "albedo": 0.5},
                      light={"type": "point", "position": [0.3, 0.2, 2.0], "intensity": 1.0,
                             "medium": {"type": "ref", "id": "fog"}})
    part = mi.load_dict({"type": "bdpt", "max_depth": 8}).render_partial(scene, seed=2,
                                                                         iterations=128)
    ref = np.stack([np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "volpath", "max_depth": 8}), spp=512, seed=s)) for s in range(8)])
    se = np.sqrt(part.variance().sum() / part.mean().size ** 2 +
                 ref.mean(axis=(1, 2, 3)).var(ddof=1) / len(ref))
    assert abs(part.mean().mean() - ref.mean()) < 4 * se, (part.mean().mean(), ref.mean(), se)
    with pytest.raises(Exception) as err:
        mi.render(scene, integrator=mi.load_dict({"type": "vcm"}), spp=1)
    assert "volume_radius" in repr(err.value) + repr(err.value.__cause__)
