"""Every scene in scenes/ loads with Mitsuba's path tracer without warnings and has a
complete, up-to-date, finite reference render in reference_renders/."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from pmint import metrics as M

ROOT = Path(__file__).resolve().parent.parent
SCENES = sorted((ROOT / "scenes").glob("*.xml"))
NAMES = [p.stem for p in SCENES]
REF_RES = 64

# sidecar keys every reference must have (tools/make_reference.py writes them)
REQUIRED = {
    "scene": str, "scene_file": str, "scene_sha256": str, "scene_dependencies": dict,
    "integrator": dict, "res": int, "spp_per_run": int, "runs": int, "spp_total": int,
    "seeds": list, "files": dict, "variance_dof": int, "converged": bool,
    "valid_pixels": float, "relative_std_error": dict, "wall_time_s": float,
    "mitsuba_version": str, "drjit_version": str, "variant": str, "machine": dict,
    "date": str, "notes": list,
}


@pytest.fixture(scope="module")
def mi():
    import mitsuba
    mitsuba.set_variant("llvm_ad_rgb")
    return mitsuba


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_scenes_exist():
    expected = {"cornell-box", "cornell-box-spheres", "caustic-point", "caustic-area", "pool",
                "lamp-in-glass", "torus-in-glass", "glossy", "envmap", "point-plane"}
    assert expected <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_scene_loads_and_renders_with_path(mi, name):
    """res 16, 4 spp, Mitsuba warnings turned into errors (unreferenced parameters,
    missing files, ...)."""
    logger = mi.logger()
    level = logger.error_level()
    logger.set_error_level(mi.LogLevel.Warn)
    try:
        scene = mi.load_file(str(ROOT / "scenes" / f"{name}.xml"), res=16, integrator="path")
        img = np.array(mi.render(scene, spp=4, seed=0))
    finally:
        logger.set_error_level(level)
    assert img.shape == (16, 16, 3)
    assert np.isfinite(img).all() and (img >= 0).all() and img.max() > 0


@pytest.mark.parametrize("name", NAMES)
def test_reference_sidecar_is_complete_and_current(name):
    js = ROOT / "reference_renders" / f"{name}.json"
    assert js.is_file(), f"no reference for {name}: run tools/make_reference.py scenes/{name}.xml"
    _, _, info = M.load_reference(name)
    for key, tp in REQUIRED.items():
        assert key in info, f"{name}.json lacks {key!r}"
        assert isinstance(info[key], tp) or (tp is float and isinstance(info[key], int)), \
            f"{name}.json: {key!r} is {type(info[key]).__name__}, expected {tp.__name__}"
    assert info["scene"] == name and info["scene_file"] == f"scenes/{name}.xml"
    assert info["res"] == REF_RES
    assert info["integrator"].get("type")
    assert info["runs"] >= 2 and info["variance_dof"] == info["runs"] - 1
    assert info["spp_total"] == info["spp_per_run"] * info["runs"]
    assert len(info["seeds"]) == info["runs"] == len(set(info["seeds"]))
    assert {"cpu", "cores"} <= set(info["machine"])
    assert {"mean", "variance"} <= set(info["files"])
    for key, fname in info["files"].items():
        assert (js.parent / fname).is_file(), f"{name}.json names {key} {fname}, which is missing"
    # a reference describes the scene as it is now
    assert info["scene_sha256"] == sha256(ROOT / info["scene_file"]), \
        f"scenes/{name}.xml changed since its reference was rendered: re-render it"
    for dep, digest in info["scene_dependencies"].items():
        assert digest == sha256(ROOT / dep), f"{dep} changed since the {name} reference"
    if not info["converged"]:
        assert info["notes"] and "valid_mask" in info["files"]


@pytest.mark.parametrize("name", NAMES)
def test_reference_images_are_finite_and_non_negative(name):
    mean, var, info = M.load_reference(name)
    assert mean.shape == var.shape == (REF_RES, REF_RES, 3)
    assert mean.dtype == var.dtype == np.float32
    assert np.isfinite(mean).all() and np.isfinite(var).all()
    assert (mean >= 0).all() and (var >= 0).all()
    assert mean.max() > 0 and var.max() > 0
    valid = M.reference_mask(name)
    assert valid.shape == (REF_RES, REF_RES) and valid.any()
    assert valid.mean() == pytest.approx(info["valid_pixels"], abs=1e-6)


def test_reference_folder_is_small():
    total = sum(p.stat().st_size for p in (ROOT / "reference_renders").iterdir() if p.is_file())
    assert total < 10 * 2 ** 20


def test_point_plane_reference_matches_the_analytic_answer():
    """L = rho/pi * I h / d^3 averaged over each pixel (see scenes/point-plane.xml):
    checks the scene, the reference tool and the EXR round trip together."""
    mean, var, info = M.load_reference("point-plane")
    k = 8                                    # sub-pixel samples per axis
    t = (np.arange(REF_RES * k) + 0.5) / (REF_RES * k) * 4 - 2
    x, z = np.meshgrid(t, t)
    d = np.sqrt(1 + x * x + z * z)
    exact = (0.5 / np.pi * 10 / d ** 3).reshape(REF_RES, k, REF_RES, k).mean((1, 3))
    exact = np.repeat(exact[..., None], 3, axis=2)
    # the midpoint quadrature error of `exact` is ~1e-5 relative, far below the noise
    worst = float(np.max(np.abs(mean / exact - 1)))
    assert worst < 0.005, f"largest relative deviation {worst:.4f}"
    res = M.z_test(mean, var, exact, np.zeros_like(exact), img_dof=info["variance_dof"])
    assert res.passed, str(res)
