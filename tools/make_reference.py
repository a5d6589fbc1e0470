"""Render reference images of pmint's test scenes with Mitsuba's own integrators.

    python tools/make_reference.py scenes/cornell-box.xml --spp 16384 --runs 32
    python tools/make_reference.py scenes/caustic-point.xml --integrator ptracer

A reference is the mean of ``--runs`` independent renders (seeds ``--seed``,
``--seed`` + 1, ...), each with ``--spp / --runs`` samples per pixel. The spread
of the run means gives a per-pixel estimate of the variance of the reference
mean (unbiased sample variance of the run means divided by the number of runs,
``runs - 1`` degrees of freedom), so a test can tell noise from bias
(``pmint.metrics.z_test``). Outputs, in ``--out`` (default reference_renders/):

    <scene>.exr       mean, RGB float32, ZIP compression
    <scene>.var.exr   variance of that mean, RGB float32, ZIP compression
    <scene>.mask.exr  (light tracers only) Y = 1 where the light tracer is valid
    <scene>.json      sidecar: scene file and sha256, integrator and parameters,
                      resolution, spp, runs, seeds, times, versions, machine,
                      date, relative standard error statistics, notes

A per-sample variance (as Mitsuba's own render tests use) is approximately the
variance of the mean times the total spp.

Light tracers (``ptracer``) connect every light-path vertex to the camera, so
they miss every pixel whose camera ray first meets a purely specular surface.
For them the mask marks the pixels where all of 256 stratified camera rays hit
a non-delta surface or nothing, in the pixel and in its 8 neighbours, and the
sidecar says the reference is valid there only; unless ``--fill path``
renders the other pixels with ``path`` (right where ``path`` is unbiased
there: area lights, not point lights seen through glass), and the mask then
says which integrator each pixel came from.

The default seed, 1000000, keeps reference runs uncorrelated with test renders
that use small seeds. max_depth defaults to the scene's own default (64 in
every pmint scene, effectively unlimited with Russian roulette from depth 5).
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "reference_renders"
LIGHT_TRACERS = ("ptracer",)

try:  # pmint configures LLVM before drjit loads and registers its integrators
    import pmint  # noqa: F401
except Exception as e:  # a broken working tree must not stop Mitsuba-only references
    print(f"make_reference: note: pmint not importable ({e}); using Mitsuba's integrators only",
          file=sys.stderr)

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402


# ---------------------------------------------------------------------------- helpers

def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def rel(path: Path) -> str:
    path = Path(path).resolve()
    try:
        return path.relative_to(ROOT).as_posix()
    except ValueError:
        return str(path)


def scene_defaults(path: Path) -> dict[str, str]:
    """The ``<default name=... value=...>`` entries of a Mitsuba XML scene."""
    root = ET.parse(path).getroot()
    return {d.get("name"): d.get("value") for d in root.iter("default")}


def scene_dependencies(path: Path) -> dict[str, str]:
    """sha256 of every file a scene names (meshes, textures), relative to its folder."""
    root = ET.parse(path).getroot()
    deps = {}
    for el in root.iter("string"):
        if el.get("name") == "filename":
            f = (path.parent / el.get("value")).resolve()
            deps[rel(f)] = sha256(f) if f.exists() else None
    return deps


def machine() -> dict:
    from pmint.machine import machine_info
    return {**machine_info(), "drjit_threads": dr.thread_count()}


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"],
                             capture_output=True, text=True, timeout=10)
        return (out.stdout.strip() or None) if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def write_exr(path: Path, img: np.ndarray) -> None:
    import OpenEXR
    img = np.ascontiguousarray(img, dtype=np.float32)
    name = "RGB" if img.ndim == 3 and img.shape[2] == 3 else "Y"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {name: img if name == "RGB" else img.reshape(img.shape[:2])}) as f:
        f.write(str(path))


def valid_mask(scene: mi.Scene, rays_per_axis: int = 16) -> np.ndarray:
    """1 where a light tracer can render a pixel, else 0: every one of rays_per_axis^2
    stratified camera rays through the pixel hits a surface without a delta BSDF
    component (or misses the scene), and so do those of its 8 neighbours (the
    margin catches delta slivers the rays step over at silhouettes)."""
    sensor = scene.sensors()[0]
    w, h = sensor.film().crop_size()
    k = rays_per_axis
    idx = dr.arange(mi.UInt32, w * h * k * k)
    pix, sub = idx // (k * k), idx % (k * k)
    px = mi.Float(pix % w) + (mi.Float(sub % k) + 0.5) / k
    py = mi.Float(pix // w) + (mi.Float(sub // k) + 0.5) / k
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(px / w, py / h), mi.Point2f(0.5, 0.5))
    si = scene.ray_intersect(ray)
    delta = si.is_valid() & mi.has_flag(si.bsdf().flags(), mi.BSDFFlags.Delta)
    bad = np.array(mi.Float(delta)).reshape(h, w, k * k).max(axis=2) > 0
    padded = np.pad(bad, 1)
    grown = np.zeros_like(bad)
    for dy in range(3):
        for dx in range(3):
            grown |= padded[dy:dy + h, dx:dx + w]
    return (~grown).astype(np.float32)


def error_stats(mean: np.ndarray, var: np.ndarray, mask: np.ndarray | None) -> dict:
    """Relative standard error sqrt(var)/mean over values (pixel, channel) that are
    valid and at least 1% of the image's mean value, plus that of the image mean."""
    m = mean.astype(np.float64)
    s = np.sqrt(np.maximum(var.astype(np.float64), 0.0))
    keep = m > 0.01 * m.mean() if m.mean() > 0 else np.zeros(m.shape, bool)
    if mask is not None:
        keep &= mask[..., None] > 0.5
    r = s[keep] / m[keep]
    where = "values >= 1% of the image mean" + (", valid pixels" if mask is not None else "")
    out = {"threshold": where,
           "fraction_of_values": float(keep.mean())}
    if r.size:
        out.update(median=float(np.median(r)), p95=float(np.percentile(r, 95)), max=float(r.max()))
    sel = np.ones(m.shape, bool) if mask is None else np.broadcast_to(mask[..., None] > 0.5, m.shape)
    out["image_mean"] = float(np.sqrt(var[sel].astype(np.float64).sum()) / max(m[sel].sum(), 1e-30))
    return out


# ---------------------------------------------------------------------------- render

def render_runs(scene_path: Path, integrator: str, res: int, spp_run: int, runs: int,
                seed: int, max_depth: int | None):
    """Mean and variance of the mean over `runs` independent renders, and bookkeeping."""
    params = {"res": res, "spp": spp_run, "integrator": integrator}
    if max_depth is not None:
        params["max_depth"] = max_depth
    scene = mi.load_file(str(scene_path), **params)
    total = total_sq = None
    seeds, run_times = [], []
    t0 = time.perf_counter()
    for k in range(runs):
        s = seed + k
        t = time.perf_counter()
        img = np.array(mi.render(scene, seed=s, spp=spp_run), dtype=np.float64)[..., :3]
        dr.sync_thread()
        run_times.append(round(time.perf_counter() - t, 3))
        seeds.append(s)
        if not np.isfinite(img).all():
            raise RuntimeError(f"{scene_path.stem}: {integrator} run with seed {s} "
                               f"produced non-finite values")
        total = img if total is None else total + img
        total_sq = img * img if total_sq is None else total_sq + img * img
    mean = total / runs
    # unbiased sample variance of the run means, divided by runs: variance of `mean`
    var = np.maximum(total_sq / runs - mean * mean, 0.0) * runs / (runs - 1) / runs
    integrator_params = {"type": integrator}
    if max_depth is not None:
        integrator_params["max_depth"] = max_depth
    info = {"integrator": integrator_params,
            "spp_per_run": spp_run, "runs": runs, "spp_total": spp_run * runs, "seeds": seeds,
            "wall_time_s": round(time.perf_counter() - t0, 2), "run_times_s": run_times}
    return scene, mean, var, info


def render_reference(scene_path: Path, res: int, spp: int, runs: int, integrator: str,
                     max_depth: int | None, seed: int, out: Path, note: str | None,
                     fill: str | None = None, fill_spp: int | None = None) -> dict:
    if runs < 2:
        raise ValueError("--runs must be >= 2 (the variance is estimated across runs)")
    for what, n in (("--spp", spp), ("--fill-spp", fill_spp)):
        if n is not None and (n < runs or n % runs):
            raise ValueError(f"{what} ({n}) must be a positive multiple of --runs ({runs})")
    if fill and integrator not in LIGHT_TRACERS:
        raise ValueError(f"--fill only applies to light tracers ({', '.join(LIGHT_TRACERS)})")
    defaults = scene_defaults(scene_path)
    if "max_depth" not in defaults:
        max_depth = None
    elif max_depth is None:
        max_depth = int(defaults["max_depth"])

    name = scene_path.stem
    print(f"{name}: {integrator}, {res}x{res}, {runs} x {spp // runs} spp, max_depth {max_depth}",
          flush=True)
    scene, mean, var, info = render_runs(scene_path, integrator, res, spp // runs, runs, seed,
                                         max_depth)
    out.mkdir(parents=True, exist_ok=True)
    files = {"mean": f"{name}.exr", "variance": f"{name}.var.exr"}
    notes = [note] if note else []
    mask = None      # where the reference is valid (None: everywhere)
    fill_info = None
    if integrator in LIGHT_TRACERS:
        traced = valid_mask(scene)
        if traced.min() == 1.0:
            if fill:
                print(f"{name}: {integrator} can render every pixel, --fill not needed", flush=True)
        elif fill:
            files["source_mask"] = f"{name}.mask.exr"
            write_exr(out / files["source_mask"], traced)
            fill_spp = fill_spp or spp
            print(f"{name}: filling {1 - traced.mean():.1%} of pixels with {fill}, "
                  f"{runs} x {fill_spp // runs} spp", flush=True)
            _, f_mean, f_var, fill_info = render_runs(scene_path, fill, res, fill_spp // runs,
                                                      runs, seed + runs, max_depth)
            sel = traced[..., None] > 0.5
            mean = np.where(sel, mean, f_mean)
            var = np.where(sel, var, f_var)
            fill_info["pixels"] = float(1 - traced.mean())
            notes.append(f"pixels where source_mask is 1 come from {integrator}, the others "
                         f"(camera rays meeting a delta surface first, which a light tracer "
                         f"cannot render) from {fill}; both are unbiased where used")
        else:
            mask = traced
            files["valid_mask"] = f"{name}.mask.exr"
            write_exr(out / files["valid_mask"], mask)
            notes.append(f"{integrator} cannot render pixels whose camera rays first hit a delta "
                         f"(specular) surface: the reference is valid only where valid_mask is 1 "
                         f"({float(mask.mean()):.1%} of pixels)")
    write_exr(out / files["mean"], mean)
    write_exr(out / files["variance"], var)

    sidecar = {
        "scene": name,
        "scene_file": rel(scene_path),
        "scene_sha256": sha256(scene_path),
        "scene_dependencies": scene_dependencies(scene_path),
        "integrator": info.pop("integrator"),
        "res": res,
        **{k: info[k] for k in ("spp_per_run", "runs", "spp_total", "seeds")},
        "files": files,
        "variance": "variance of the mean image: unbiased sample variance of the run means / runs",
        "variance_dof": runs - 1,
        "converged": mask is None,
        "valid_pixels": float(mask.mean()) if mask is not None else 1.0,
        "relative_std_error": error_stats(mean, var, mask),
        "wall_time_s": round(info["wall_time_s"] + (fill_info or {}).get("wall_time_s", 0), 2),
        "run_times_s": info["run_times_s"],
        "fill": fill_info,
        "mitsuba_version": mi.__version__,
        "drjit_version": dr.__version__,
        "variant": mi.variant(),
        "llvm_version": ".".join(map(str, dr.detail.llvm_version())),
        "machine": machine(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        "command": " ".join([rel(Path(sys.argv[0]))] + sys.argv[1:]),
        "notes": notes,
    }
    (out / f"{name}.json").write_text(json.dumps(sidecar, indent=2) + "\n")
    e = sidecar["relative_std_error"]
    print(f"{name}: {sidecar['wall_time_s']:.1f} s, relative std error median "
          f"{e.get('median', float('nan')):.4f}, p95 {e.get('p95', float('nan')):.4f}, "
          f"image mean {e['image_mean']:.5f}", flush=True)
    return sidecar


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+", type=Path, metavar="SCENE", help="scene XML file(s)")
    ap.add_argument("--res", type=int, default=64, help="image width = height (default 64)")
    ap.add_argument("--spp", type=int, default=8192, help="total samples per pixel (default 8192)")
    ap.add_argument("--runs", type=int, default=32, help="independent runs (default 32)")
    ap.add_argument("--integrator", default="path", help="Mitsuba integrator (default path)")
    ap.add_argument("--max-depth", type=int, default=None,
                    help="override the scene's max_depth default")
    ap.add_argument("--seed", type=int, default=1_000_000, help="seed of the first run")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--fill", default=None, metavar="INTEGRATOR",
                    help="light tracers only: render the pixels they cannot (camera rays that "
                         "first meet a delta surface) with INTEGRATOR, e.g. path")
    ap.add_argument("--fill-spp", type=int, default=None,
                    help="total spp of the --fill renders (default: --spp)")
    ap.add_argument("--note", default=None, help="caveat to record in the sidecar")
    a = ap.parse_args(argv)
    mi.set_variant(a.variant)
    for scene in a.scenes:
        render_reference(scene.resolve(), a.res, a.spp, a.runs, a.integrator, a.max_depth,
                         a.seed, a.out.resolve(), a.note, a.fill, a.fill_spp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
