"""Reference images: the mean of independent renders, the variance of that mean, provenance.

    pmint reference my_scene.xml -o ref.exr --time 600            # path (volpath with media)
    pmint reference scenes/caustic-point.xml -o ref.exr --integrator vcm --spp 4096
    python tools/make_reference.py scenes/cornell-box.xml --spp 16384 --runs 32   # bundled

A reference is the mean of independent passes (seeds ``seed``, ``seed`` + 1, ...), each
with the same samples per pixel: ``spp`` in all over ``runs`` passes, or as many passes as
fit in ``time_s`` seconds. The spread of the pass means gives a per-pixel estimate of the
variance of the reference mean (unbiased sample variance of the pass means divided by the
number of passes, ``runs - 1`` degrees of freedom), so a test can tell noise from bias
(``pmint.metrics.z_test``). Written beside the mean ``<stem>.exr``:

    <stem>.var.exr    variance of that mean, RGB float32, ZIP compression
    <stem>.mask.exr   (light tracers only) Y = 1 where the light tracer is valid
    <stem>.json       sidecar: scene file and sha256, integrator and parameters,
                      resolution, spp, runs, seeds, times, versions, machine,
                      date, relative standard error statistics, notes

A per-sample variance (as Mitsuba's own render tests use) is approximately the
variance of the mean times the total spp.

Light tracers (``ptracer``) connect every light-path vertex to the camera, so they miss
every pixel whose camera ray first meets a purely specular surface. For them the mask
marks the pixels where all of 256 stratified camera rays hit a non-delta surface or
nothing, in the pixel and in its 8 neighbours, and the sidecar says the reference is
valid there only; unless ``fill="path"`` renders the other pixels with ``path`` (right
where ``path`` is unbiased there: area lights, not point lights seen through glass), and
the mask then says which integrator each pixel came from.

Camera-side integrators (``path``, ``volpath``, ...) cannot sample light that leaves a
point, spot or directional light and reaches a diffuse surface only through mirrors or
glass (caustics of a delta light): :func:`reachability_warnings` says so before rendering
and names an integrator that can (``vcm``).

The default seed, 1000000, keeps reference runs uncorrelated with test renders that use
small seeds. max_depth defaults to the scene's own default (64 in every pmint scene,
effectively unlimited with Russian roulette from depth 5).
"""
from __future__ import annotations

import datetime
import hashlib
import json
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import scenes as _scenes

__all__ = ["render_reference", "render_passes", "reachability_warnings", "default_integrator",
           "registered_integrators", "valid_mask", "error_stats", "write_exr", "main",
           "tools_main", "LIGHT_TRACERS", "CAMERA_TRACERS"]

LIGHT_TRACERS = ("ptracer",)
#: Mitsuba integrators that build every path from the camera (with emitter sampling):
#: they cannot sample caustics of delta lights (point -> specular -> diffuse).
CAMERA_TRACERS = ("path", "volpath", "volpathmis", "direct", "prb", "prb_basic",
                  "prbvolpath", "direct_projective", "prb_projective")
#: Mitsuba 3.9's integrator plugins (C++ and Python), before pmint's.
MITSUBA_INTEGRATORS = ("path", "volpath", "volpathmis", "direct", "ptracer", "aov", "depth",
                       "moment", "stokes", "prb", "prb_basic", "prbvolpath",
                       "direct_projective", "prb_projective")
DEFAULT_SEED = 1_000_000


# ---------------------------------------------------------------------------- helpers

def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def rel(path: Path) -> str:
    """`path` relative to the checkout's root when it is inside it, else absolute."""
    path = Path(path).resolve()
    root = _scenes.checkout_root()
    if root is not None:
        try:
            return path.relative_to(root).as_posix()
        except ValueError:
            pass
    return str(path)


def scene_defaults(path: Path) -> dict[str, str]:
    """The ``<default name=... value=...>`` entries of a Mitsuba XML scene."""
    root = ET.parse(path).getroot()
    return {d.get("name"): d.get("value") for d in root.iter("default")}


def scene_has_media(path: Path) -> bool:
    """Whether a scene XML declares a participating medium."""
    return any(el.tag == "medium" for el in ET.parse(path).getroot().iter())


def default_integrator(path: Path) -> str:
    """``volpath`` for a scene with media, else ``path``."""
    return "volpath" if scene_has_media(path) else "path"


def scene_dependencies(path: Path) -> dict[str, str | None]:
    """sha256 of every file a scene names (meshes, textures), relative to the checkout."""
    return {rel(f): (sha256(f) if f.exists() else None) for f in _scenes.dependencies(path)}


def registered_integrators() -> list[str]:
    """Integrator plugin names this process can load: Mitsuba's (whose plugin files exist)
    and pmint's."""
    import mitsuba as mi
    import pmint
    plugins = Path(mi.__file__).parent / "plugins"
    python = {"prb", "prb_basic", "prbvolpath", "direct_projective", "prb_projective"}
    have = [n for n in MITSUBA_INTEGRATORS
            if n in python or any(plugins.glob(f"{n}.*")) or not plugins.is_dir()]
    return have + [n for n in pmint.INTEGRATORS if n not in have]


def machine() -> dict:
    import drjit as dr
    from .machine import machine_info
    return {**machine_info(), "drjit_threads": dr.thread_count()}


def git_commit() -> str | None:
    root = _scenes.checkout_root()
    if root is None:
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"],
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


def valid_mask(scene, rays_per_axis: int = 16) -> np.ndarray:
    """1 where a light tracer can render a pixel, else 0: every one of rays_per_axis^2
    stratified camera rays through the pixel hits a surface without a delta BSDF
    component (or misses the scene), and so do those of its 8 neighbours (the
    margin catches delta slivers the rays step over at silhouettes)."""
    import drjit as dr
    import mitsuba as mi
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


def reachability_warnings(scene, integrator: str) -> list[str]:
    """Light paths of `scene` that `integrator` cannot sample, each with the integrator to
    use instead (empty when none are known)."""
    import mitsuba as mi
    from .scene_info import scene_features
    if integrator not in CAMERA_TRACERS:
        return []
    feat = scene_features(scene)
    if not feat.has_delta:
        return []
    delta_flags = int(mi.EmitterFlags.DeltaPosition) | int(mi.EmitterFlags.DeltaDirection)
    out = []
    deltas = [e for e in scene.emitters() if int(e.flags()) & delta_flags]
    if deltas:
        kinds = sorted({str(e).split("[", 1)[0].strip() or "delta" for e in deltas})
        out.append(
            f"{integrator} cannot sample light from {len(deltas)} point/spot/directional "
            f"emitter(s) ({', '.join(kinds)}) that reaches a diffuse surface through a mirror "
            f"or glass surface (caustics of a delta light, L S+ D ... paths): the reference "
            f"would be biased (dark) there; use --integrator vcm (or ptracer with a mask)")
    small = []
    for e in scene.emitters():
        shape = e.get_shape() if hasattr(e, "get_shape") else None
        if shape is None or int(e.flags()) & delta_flags:
            continue
        a = shape.surface_area()
        area = float(a[0]) if hasattr(a, "__len__") else float(a)
        if area < 1e-3 * feat.radius ** 2:
            small.append(area)
    if small:
        out.append(
            f"{integrator}: {len(small)} small area emitter(s) (area {min(small):.3g} against "
            f"a scene radius of {feat.radius:.3g}) with mirror/glass surfaces in the scene: "
            f"light seen through them converges very slowly (fireflies); use --integrator vcm")
    return out


# ---------------------------------------------------------------------------- render

def _load(scene_path: Path, integrator: str, res: int | None, spp_run: int,
          max_depth: int | None, integrator_params: dict | None):
    """(scene, integrator object, integrator parameters) for passes of `integrator`."""
    import mitsuba as mi
    defaults = scene_defaults(scene_path)
    params = {"res": res, "spp": spp_run, "integrator": integrator, "max_depth": max_depth}
    params = {k: v for k, v in params.items() if k in defaults and v is not None}
    integ_params = {"type": integrator}
    if max_depth is not None:
        integ_params["max_depth"] = max_depth
    integ_params.update(integrator_params or {})
    scene = mi.load_file(str(scene_path), **params)
    if res is not None and "res" not in defaults:
        w, h = scene.sensors()[0].film().crop_size()
        if (w, h) != (res, res):
            raise ValueError(f"{scene_path.name} has no $res parameter: it renders {w}x{h}; "
                             f"leave out --res")
    if "integrator" in defaults and set(integ_params) <= {"type", "max_depth"}:
        integ = scene.integrator()      # as the scene's XML builds it (the bundled references)
    else:
        try:
            integ = mi.load_dict(integ_params)
        except Exception as e:
            raise ValueError(f"cannot create integrator {integrator!r} with "
                             f"{integ_params}: {e}") from e
    return scene, integ, integ_params


def render_passes(scene, integ, spp_run: int, seed: int, runs: int | None = None,
                  time_s: float | None = None, desc: str = "reference",
                  label: str = "") -> tuple[np.ndarray, np.ndarray, dict]:
    """Mean and variance of the mean over independent passes of `spp_run` spp (seeds
    seed, seed + 1, ...): `runs` passes, or as many as fit in `time_s` seconds (two at
    least). A progress bar shows the passes and the running relative standard error of
    the image mean (the noise estimate)."""
    import drjit as dr
    import mitsuba as mi
    from .progress import bar
    if (runs is None) == (time_s is None):
        raise ValueError("give the number of passes or a time budget, not both")
    total = total_sq = None
    seeds, run_times = [], []
    t0 = time.perf_counter()
    pb = bar(total=runs if runs is not None else float(time_s), desc=desc,
             unit="pass" if runs is not None else "s",
             bar_format=None if runs is not None else
             "{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}{postfix}]")
    with pb:
        k = 0
        while True:
            s = seed + k
            t = time.perf_counter()
            img = np.array(mi.render(scene, integrator=integ, seed=s, spp=spp_run),
                           dtype=np.float64)[..., :3]
            dr.sync_thread()
            dt = time.perf_counter() - t
            run_times.append(round(dt, 3))
            seeds.append(s)
            if not np.isfinite(img).all():
                raise RuntimeError(f"{label or 'reference'}: pass with seed {s} produced "
                                   f"non-finite values")
            total = img if total is None else total + img
            total_sq = img * img if total_sq is None else total_sq + img * img
            k += 1
            if k >= 2:
                m = total / k
                v = np.maximum(total_sq / k - m * m, 0.0) / (k - 1)
                pb.set_postfix_str(f"rel. std. error {np.sqrt(v.sum()) / max(m.sum(), 1e-30):.2e}")
            if runs is not None:
                pb.update(1)
                if k >= runs:
                    break
            else:
                elapsed = time.perf_counter() - t0
                pb.update(min(elapsed, time_s) - pb.n)
                # Stop when the next pass would overrun the budget (two passes at least).
                if k >= 2 and elapsed + dt > time_s:
                    break
    runs = k
    mean = total / runs
    # unbiased sample variance of the run means, divided by runs: variance of `mean`
    var = np.maximum(total_sq / runs - mean * mean, 0.0) * runs / (runs - 1) / runs
    info = {"spp_per_run": spp_run, "runs": runs, "spp_total": spp_run * runs, "seeds": seeds,
            "wall_time_s": round(time.perf_counter() - t0, 2), "run_times_s": run_times}
    return mean, var, info


def render_reference(scene_path, output, spp: int | None = 8192, runs: int = 32,
                     integrator: str | None = None, res: int | None = None,
                     max_depth: int | None = None, seed: int = DEFAULT_SEED,
                     note: str | None = None, fill: str | None = None,
                     fill_spp: int | None = None, time_s: float | None = None,
                     spp_per_pass: int | None = None, integrator_params: dict | None = None,
                     say=print, command: str | None = None) -> dict:
    """Render the reference of `scene_path` into `output` (the mean's EXR; the variance,
    mask and JSON sidecar beside it) and return the sidecar.

    Budget: ``spp`` in all over ``runs`` passes, or ``time_s`` seconds of passes of
    ``spp_per_pass`` spp each (default 16). ``integrator``: any registered plugin name
    (default :func:`default_integrator`); ``integrator_params`` go to it. ``res``: the
    scene's ``$res`` (None: its default). Warnings of :func:`reachability_warnings` go to
    `say` and into the sidecar's notes."""
    import drjit as dr
    import mitsuba as mi
    scene_path = Path(scene_path).resolve()
    output = Path(output)
    if not output.name.lower().endswith(".exr"):
        raise ValueError(f"output {str(output)!r}: expected a .exr file name")
    _scenes.check_dependencies(scene_path)
    integrator = integrator or default_integrator(scene_path)
    names = registered_integrators()
    if integrator not in names:
        raise ValueError(f"integrator {integrator!r} is not registered; registered "
                         f"integrators: {', '.join(names)}")
    if time_s is not None:
        if not time_s > 0:
            raise ValueError(f"time budget must be > 0 seconds, got {time_s}")
        spp_run = spp_per_pass or 16
        fill_runs = runs
    else:
        if runs < 2:
            raise ValueError("runs must be >= 2 (the variance is estimated across runs)")
        for what, n in (("spp", spp), ("fill spp", fill_spp)):
            if n is not None and (n < runs or n % runs):
                raise ValueError(f"{what} ({n}) must be a positive multiple of the number of "
                                 f"passes ({runs})")
        spp_run = spp // runs
    if spp_run < 1:
        raise ValueError(f"samples per pass must be >= 1, got {spp_run}")
    if fill and integrator not in LIGHT_TRACERS:
        raise ValueError(f"fill only applies to light tracers ({', '.join(LIGHT_TRACERS)})")
    defaults = scene_defaults(scene_path)
    if "max_depth" not in defaults:
        max_depth = None if max_depth is None else max_depth
    elif max_depth is None:
        max_depth = int(defaults["max_depth"])

    stem = output.name[:-4]
    name = scene_path.stem
    scene, integ, integ_params = _load(scene_path, integrator, res, spp_run, max_depth,
                                       integrator_params)
    w, h = (int(v) for v in scene.sensors()[0].film().crop_size())
    notes = [note] if note else []
    for msg in reachability_warnings(scene, integrator):
        say(f"warning: {msg}")
        notes.append(f"warning: {msg}")
    budget = f"{time_s:g} s of {spp_run}-spp passes" if time_s is not None else \
        f"{runs} x {spp_run} spp"
    say(f"{name}: {integrator}, {w}x{h}, {budget}, max_depth {max_depth}")
    mean, var, info = render_passes(scene, integ, spp_run, seed,
                                    runs=None if time_s is not None else runs, time_s=time_s,
                                    desc=f"{name} {integrator}", label=name)
    out = output.parent
    out.mkdir(parents=True, exist_ok=True)
    files = {"mean": output.name, "variance": f"{stem}.var.exr"}
    mask = None      # where the reference is valid (None: everywhere)
    fill_info = None
    if integrator in LIGHT_TRACERS:
        traced = valid_mask(scene)
        if traced.min() == 1.0:
            if fill:
                say(f"{name}: {integrator} can render every pixel, fill not needed")
        elif fill:
            files["source_mask"] = f"{stem}.mask.exr"
            write_exr(out / files["source_mask"], traced)
            n_fill = (fill_spp or spp or spp_run * info["runs"])
            f_runs = fill_runs if time_s is not None else runs
            say(f"{name}: filling {1 - traced.mean():.1%} of pixels with {fill}, "
                f"{f_runs} x {max(n_fill // f_runs, 1)} spp")
            f_scene, f_integ, f_params = _load(scene_path, fill, res, max(n_fill // f_runs, 1),
                                               max_depth, None)
            f_mean, f_var, fill_info = render_passes(
                f_scene, f_integ, max(n_fill // f_runs, 1), seed + info["runs"], runs=f_runs,
                desc=f"{name} {fill} (fill)", label=name)
            fill_info = {"integrator": f_params, **fill_info}
            sel = traced[..., None] > 0.5
            mean = np.where(sel, mean, f_mean)
            var = np.where(sel, var, f_var)
            fill_info["pixels"] = float(1 - traced.mean())
            notes.append(f"pixels where source_mask is 1 come from {integrator}, the others "
                         f"(camera rays meeting a delta surface first, which a light tracer "
                         f"cannot render) from {fill}; both are unbiased where used")
        else:
            mask = traced
            files["valid_mask"] = f"{stem}.mask.exr"
            write_exr(out / files["valid_mask"], mask)
            notes.append(f"{integrator} cannot render pixels whose camera rays first hit a delta "
                         f"(specular) surface: the reference is valid only where valid_mask is 1 "
                         f"({float(mask.mean()):.1%} of pixels)")
    write_exr(out / files["mean"], mean)
    write_exr(out / files["variance"], var)

    runs_done = info["runs"]
    sidecar = {
        "scene": name,
        "scene_file": rel(scene_path),
        "scene_sha256": sha256(scene_path),
        "scene_dependencies": scene_dependencies(scene_path),
        "integrator": integ_params,
        "res": w,
        **({"height": h} if h != w else {}),
        **{k: info[k] for k in ("spp_per_run", "runs", "spp_total", "seeds")},
        **({"time_budget_s": time_s} if time_s is not None else {}),
        "files": files,
        "variance": "variance of the mean image: unbiased sample variance of the run means / runs",
        "variance_dof": runs_done - 1,
        "converged": mask is None,
        "valid_pixels": float(mask.mean()) if mask is not None else 1.0,
        "relative_std_error": error_stats(mean, var, mask),
        "wall_time_s": round(info["wall_time_s"] + (fill_info or {}).get("wall_time_s", 0), 2),
        "run_times_s": info["run_times_s"],
        "fill": fill_info,
        "mitsuba_version": mi.__version__,
        "drjit_version": dr.__version__,
        "variant": mi.variant(),
        "llvm_version": ".".join(map(str, dr.detail.llvm_version()))
        if mi.variant().startswith("llvm") else None,
        "machine": machine(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        "command": command or " ".join([rel(Path(sys.argv[0]))] + sys.argv[1:]),
        "notes": notes,
    }
    (out / f"{stem}.json").write_text(json.dumps(sidecar, indent=2) + "\n")
    e = sidecar["relative_std_error"]
    say(f"{name}: {sidecar['wall_time_s']:.1f} s, {runs_done} passes, relative std error "
        f"median {e.get('median', float('nan')):.4f}, p95 {e.get('p95', float('nan')):.4f}, "
        f"image mean {e['image_mean']:.5f} -> {output}")
    return sidecar


# ---------------------------------------------------------------------------- tools/make_reference.py

def tools_main(argv=None) -> int:
    """``tools/make_reference.py``: the bundled references, ``reference_renders/<scene>.*``."""
    import argparse
    ap = argparse.ArgumentParser(
        prog="make_reference.py",
        description="Render reference images of pmint's test scenes with Mitsuba's own "
                    "integrators (pmint.reference)")
    ap.add_argument("scenes", nargs="+", type=Path, metavar="SCENE", help="scene XML file(s)")
    ap.add_argument("--res", type=int, default=64, help="image width = height (default 64)")
    ap.add_argument("--spp", type=int, default=8192, help="total samples per pixel (default 8192)")
    ap.add_argument("--runs", type=int, default=32, help="independent runs (default 32)")
    ap.add_argument("--integrator", default="path", help="Mitsuba integrator (default path)")
    ap.add_argument("--max-depth", type=int, default=None,
                    help="override the scene's max_depth default")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the first run")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default: the checkout's reference_renders/)")
    ap.add_argument("--fill", default=None, metavar="INTEGRATOR",
                    help="light tracers only: render the pixels they cannot (camera rays that "
                         "first meet a delta surface) with INTEGRATOR, e.g. path")
    ap.add_argument("--fill-spp", type=int, default=None,
                    help="total spp of the --fill renders (default: --spp)")
    ap.add_argument("--note", default=None, help="caveat to record in the sidecar")
    a = ap.parse_args(argv)
    import mitsuba as mi
    mi.set_variant(a.variant)
    out = a.out or _scenes.references_dir()
    for scene in a.scenes:
        render_reference(scene.resolve(), out.resolve() / f"{scene.stem}.exr", spp=a.spp,
                         runs=a.runs, integrator=a.integrator, res=a.res,
                         max_depth=a.max_depth, seed=a.seed, note=a.note, fill=a.fill,
                         fill_spp=a.fill_spp)
    return 0


main = tools_main
