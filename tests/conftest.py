"""Shared fixtures: pmint imported first (it sets up LLVM), variant llvm_ad_rgb; no test
module leaves Mitsuba objects alive (see :func:`live_instances`)."""
import gc
import pathlib

import pytest

import pmint  # noqa: F401  (before mitsuba: points Dr.Jit at a working LLVM)
import mitsuba as mi

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"
REFERENCES = ROOT / "reference_renders"


@pytest.fixture(autouse=True)
def variant_rgb():
    if mi.variant() != "llvm_ad_rgb":
        mi.set_variant("llvm_ad_rgb")
    yield


def live_instances(probe: int = 256) -> dict:
    """BSDFs, emitters and shapes alive in the process (current variant), from Dr.Jit's
    instance registry.

    Dr.Jit traces a virtual call once for every registered instance of its domain, live in
    any scene: with ten other small scenes alive, Mitsuba's own ``path`` took 7x as long per
    render and pmint's ``sppm`` 6.7x (measured 2026-12-21, cornell-box at 16²); the suite
    took 1560 s with test_lobes' cached scenes alive, 1143 s without. New instances take
    the lowest free ids, so ``probe`` fresh ones fill the holes and the largest id they get,
    minus ``probe``, counts the live ones (exact while fewer than ``probe`` ids are free).
    """
    import drjit as dr
    out = {}
    for name, plugin, ptr in (("BSDFs", "diffuse", mi.BSDFPtr), ("emitters", "point", mi.EmitterPtr),
                              ("shapes", "sphere", mi.ShapePtr)):
        fresh = [mi.load_dict({"type": plugin}) for _ in range(probe)]
        out[name] = int(max(dr.reinterpret_array(mi.UInt32, ptr(x))[0] for x in fresh)) - probe
    return out


@pytest.fixture(scope="module", autouse=True)
def no_scene_outlives_its_module(request):
    """A module's caches of numbers may stay, its scenes may not: they would slow every later
    test (see :func:`live_instances`). Fails the module's last test if any stay alive."""
    if mi.variant() != "llvm_ad_rgb":
        mi.set_variant("llvm_ad_rgb")
    gc.collect()
    before, failed = live_instances(), request.session.testsfailed
    yield
    if request.session.testsfailed > failed:
        return   # a failure's traceback holds its scene: the failure is the report
    if mi.variant() != "llvm_ad_rgb":   # count in the registry counted before
        mi.set_variant("llvm_ad_rgb")
    gc.collect()
    after = live_instances()
    left = {k: after[k] - before[k] for k in after if after[k] > before[k]}
    assert not left, (
        f"{request.module.__name__} left {left} alive (a scene kept in a module-level "
        "cache, a fixture or a stored exception's frames): cache numbers, load scenes anew")


def diffuse(rgb):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(rgb)}}


def point_over_plane(intensity=10.0, height=1.0, albedo=0.5, size=50.0):
    """A point light of intensity I at height h over a large diffuse plane (z = 0)."""
    return {
        "type": "scene",
        "light": {"type": "point", "position": [0, 0, height],
                  "intensity": {"type": "rgb", "value": [intensity] * 3}},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale([size, size, 1]),
                  "bsdf": diffuse([albedo] * 3)},
        "sensor": {"type": "perspective", "fov": 60,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}}},
    }


def closed_sphere(albedo=0.5, light="point"):
    """A point light inside a diffuse sphere seen from inside: no photon escapes."""
    return {
        "type": "scene",
        "light": {"type": "point", "position": [0.1, -0.2, 0.05],
                  "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
        "sphere": {"type": "sphere", "radius": 1.0, "flip_normals": True,
                   "bsdf": diffuse([albedo] * 3)},
    }
