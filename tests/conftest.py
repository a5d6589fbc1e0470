"""Shared fixtures: pmint imported first (it sets up LLVM), variant llvm_ad_rgb."""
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
