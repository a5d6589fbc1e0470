"""Error against run time: render integrators to equal budgets and compare with a reference.

For one scene, :func:`compare` renders every integrator at every budget (seconds of wall
time, or samples per pixel / iterations), measures the error of each image against the
scene's reference (:func:`pmint.metrics.load_reference`) and writes, under ``out_dir``::

    <integrator>_<budget>.exr   every image (the errors are computed from these files)
    results.csv                 one row per image, columns :data:`CSV_COLUMNS`
    results.json                the same rows plus the integrator parameters and set-up
    error_vs_time.png           log-log RMSE, relMSE and MARE against wall time
    grid.png                    reference and integrators at the largest budget, with a
                                zoomed crop row (the equal-time figure of the papers)

    rows = compare("cornell-box-spheres", ["path", "photonmapper"], times=[5, 10, 20])

Timing. Each integrator first renders once at one sample per pixel, so that most kernels
are compiled; the backend compile time of any kernel compiled during a measured render
(Dr.Jit's kernel history) is subtracted from its wall time. A time budget is met by
integrators with a ``timeout`` (``sppm``, ``ppm``: ``iterations=-1``) directly; for the
others the samples per pixel are calibrated by short timed renders (a + b·spp fitted to
the last two of 1, 4, 16, ... spp, stopping at a quarter of the budget; a render that ends
more than :data:`TIME_TOLERANCE` off the budget is redone with its spp scaled by
budget / wall, twice at most) and the measured time of the real render is what is recorded.
"""
from __future__ import annotations

import csv
import json
import math
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import metrics
from .machine import machine_line

__all__ = ["compare", "CSV_COLUMNS", "DEFAULT_PARAMS", "reference_at", "errors",
           "box_downsample", "detail_crop", "write_csv", "read_csv", "plot_errors",
           "image_grid", "resolve_scene", "load_mask"]

#: Columns of results.csv, in order.
CSV_COLUMNS = ("scene", "integrator", "budget_kind", "budget", "spp", "wall_time_s",
               "rmse", "relmse", "mare", "image_file", "seed", "mitsuba_version", "machine")

#: A calibrated render (spp fitted to a time budget) that ends this far off its budget,
#: relatively, is rendered again with its spp scaled by budget / wall (twice at most).
TIME_TOLERANCE = 0.15

#: Parameters an integrator gets unless the caller overrides them (``integrator_params``).
#: Every integrator also gets the scene's ``$max_depth`` default, as the scene XML gives it.
DEFAULT_PARAMS: dict[str, dict] = {
    # The photonmapper's own defaults too (at equal time more spp with few shading samples
    # each anti-alias better for the same noise than Jensen's 16 and 32); named here so that
    # the comparison's records say which it used.
    "photonmapper": {"direct_samples": 1, "glossy_samples": 2},
    "sppm": {},
    "ppm": {},
    "path": {},
    "ptracer": {},
}

#: Lanes (pixels x spp) per render of Mitsuba's own integrators: more are rendered as several
#: independent renders averaged (a path-traced lane holds ~80 bytes; 2^24 lanes ~1.3 GiB).
MAX_LANES = 1 << 24

METRICS = (("rmse", "RMSE"), ("relmse", "relMSE"), ("mare", "mean abs. rel. error"))


# ---------------------------------------------------------------------------- scenes, references

def resolve_scene(scene) -> Path:
    """A scene file: `scene` itself if it exists, else the bundled scene of that name
    (:func:`pmint.scenes.resolve`); FileNotFoundError names missing mesh/texture files."""
    from . import scenes
    p = scenes.resolve(scene)
    scenes.check_dependencies(p)
    return p


def _scene_defaults(path: Path) -> dict[str, str]:
    """The ``<default name=... value=...>`` entries of a Mitsuba XML scene."""
    return {d.get("name"): d.get("value") for d in ET.parse(path).getroot().iter("default")}


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks. Exact for box-filtered films: a pixel of the coarse
    film integrates the same area as the block of fine pixels it covers."""
    if factor == 1:
        return img
    h, w = img.shape[:2]
    if h % factor or w % factor:
        raise ValueError(f"cannot box-downsample {w}x{h} by {factor}")
    return img.reshape(h // factor, factor, w // factor, factor, *img.shape[2:]).mean(axis=(1, 3))


def load_mask(path, shape) -> np.ndarray:
    """HxW booleans from a mask image (PNG, EXR, ...): True (white, > 0.5 of full scale)
    where pixels are compared, False (black) where they are excluded. `shape` (H, W) is
    the reference's; ValueError naming both sizes if they differ."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no mask file {str(path)!r}")
    if p.suffix.lower() == ".exr":
        m = metrics.load_exr(p).astype(np.float64)
    else:
        import mitsuba as mi
        a = np.array(mi.Bitmap(str(p)))
        full = float(np.iinfo(a.dtype).max) if np.issubdtype(a.dtype, np.integer) else 1.0
        m = a.astype(np.float64) / full
    if m.ndim == 3:
        m = m[..., :3].mean(axis=2) if m.shape[2] >= 3 else m[..., 0]
    if m.shape != tuple(shape):
        raise ValueError(f"mask {p} is {m.shape[1]}x{m.shape[0]}, the reference is "
                         f"{shape[1]}x{shape[0]}: they must have the same resolution")
    return m > 0.5


def reference_at(scene, res: int | None = None, reference=None,
                 mask=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(reference image, valid-pixel mask, sidecar) of `scene` at `res` x `res` (None: the
    reference's own resolution), box-downsampled from the stored reference. A coarse pixel
    is valid when all the fine pixels it covers are.

    `reference`: an EXR file (any renderer's) instead of the scene's bundled reference; its
    sidecar (``<stem>.json`` beside it, as :mod:`pmint.reference` writes) is read when
    present, including its valid-pixel mask. `mask`: an image file whose black pixels are
    left out of the errors (:func:`load_mask`), combined with the reference's own mask."""
    name = Path(scene).stem
    if reference is None:
        from . import scenes
        js = scenes.reference(scene)
        if js is None:
            raise FileNotFoundError(
                f"no bundled reference for scene {name!r} (bundled: "
                f"{', '.join(sorted(p.stem for p in scenes.references_dir().glob('*.json')))}); "
                f"make one with `pmint reference {scene} -o ref.exr` and pass --reference ref.exr")
        ref, _, info = metrics.load_reference(js)
        valid = metrics.reference_mask(js)
    else:
        ref_path = Path(reference)
        ref = metrics.load_exr(ref_path)
        if ref.ndim == 2:
            ref = np.repeat(ref[..., None], 3, axis=2)
        ref = ref[..., :3]
        metrics._image(ref, f"reference {ref_path}")
        js = ref_path.with_name(ref_path.name[:-4] + ".json") \
            if ref_path.name.lower().endswith(".exr") else None
        info = json.loads(js.read_text()) if js is not None and js.is_file() else {}
        vm = info.get("files", {}).get("valid_mask")
        valid = (metrics.load_exr(js.parent / vm) > 0.5) if vm else \
            np.ones(ref.shape[:2], bool)
        info = {**info, "reference_file": str(ref_path)}
    if mask is not None:
        valid = valid & load_mask(mask, ref.shape[:2])
    h, w = ref.shape[:2]
    if res is not None and res != w and (h != w or w % res):
        raise ValueError(f"res={res}: the reference of {name} is {w}x{h}; render at {w} "
                         f"or at a divisor of it" if h == w else
                         f"res={res}: the reference of {name} is {w}x{h}: render at that "
                         f"size (res applies to square references)")
    res = res or w
    f = w // res
    ref = box_downsample(ref.astype(np.float64), f)
    valid = box_downsample(valid.astype(np.float64), f) == 1.0
    if not valid.any():
        raise ValueError(f"the mask leaves no pixel of the reference of {name} to compare")
    return ref, valid, info


def errors(img, ref: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """RMSE, relMSE and mean absolute relative error of `img` against `ref` over the pixels
    where `mask` is true (pmint.metrics' definitions and eps)."""
    a = np.asarray(img, np.float64)[..., :3][mask]
    b = np.asarray(ref, np.float64)[..., :3][mask]
    return {"rmse": metrics.rmse(a, b), "relmse": metrics.relmse(a, b),
            "mare": metrics.mean_abs_rel_error(a, b)}


# ---------------------------------------------------------------------------- rendering

def _make_integrator(mi, name: str, params: dict):
    try:
        return mi.load_dict({"type": name, **params})
    except Exception as e:
        raise ValueError(f"cannot create integrator {name!r} with {params}: {e}") from e


def _progressive(integ) -> bool:
    """pmint's progressive integrators stop on their own ``timeout``."""
    return hasattr(integ, "timeout") and hasattr(integ, "iterations")


def _timed_render(mi, scene, integ, spp: int, seed: int, split: bool = False):
    """(image HxWxC float32, wall time without kernel compilation, compile time) in s.
    `split`: render more than MAX_LANES lanes (pixels x spp) as the spp-weighted mean of
    renders with independent seeds (exact for unbiased integrators; used for Mitsuba's)."""
    import drjit as dr
    n_px = int(np.prod(scene.sensors()[0].film().crop_size()))
    per = max(MAX_LANES // n_px, 1)
    chunks = [min(per, spp - i) for i in range(0, spp, per)] if split and spp > per else [spp]
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()            # drop earlier entries
        t0 = time.perf_counter()
        image = 0
        for i, n in enumerate(chunks):
            part = mi.render(scene, integrator=integ, spp=n, seed=seed + 7919 * i)
            image = part if len(chunks) == 1 else image + part * (n / spp)
            dr.eval(image)
        dr.sync_thread()
        wall = time.perf_counter() - t0
        history = dr.kernel_history()
    # backend_time: LLVM compilation, or loading from the disk cache (ms); ~0 on memory hits.
    compile_s = sum(k.get("backend_time", 0.0) for k in history) / 1000.0
    return np.array(image, dtype=np.float32), max(wall - compile_s, 0.0), compile_s


def _calibrate_spp(render, budget_s: float, max_spp: int) -> int:
    """spp whose render takes about `budget_s`: time 1, 4, 16, ... spp until a quarter of
    the budget (two at least), fit t = a + b·spp to the last two, solve for the budget.

    A quarter, not less: the cost per sample falls as the batches grow (pmint's integrators
    amortise per-launch costs over more lanes), so a line through small renders overrates
    it; from a tenth of the budget, ``photonmapper`` on caustic-point at 64² was given 530
    spp that took 1.6 s of a 5 s budget."""
    pts = []
    s = 1
    while True:
        pts.append((s, render(s)))
        # Two points at least: a fixed cost (a photon pass) makes t(1) alone misleading.
        if (len(pts) >= 2 and pts[-1][1] >= 0.25 * budget_s) or s >= max_spp:
            break
        s = min(4 * s, max_spp)
    (s1, t1), (s2, t2) = pts[-2] if len(pts) > 1 else (0, 0.0), pts[-1]
    b = (t2 - t1) / (s2 - s1)
    a = t2 - b * s2
    if b <= 0 or a < 0:                  # timing noise: assume time proportional to spp
        a, b = 0.0, max(t2, 1e-9) / s2
    return int(min(max(math.floor((budget_s - a) / b), 1), max_spp))


def _budget_tag(kind: str, budget) -> str:
    b = f"{budget:g}" if isinstance(budget, float) else str(budget)
    return ("t" if kind == "time" else "spp") + b.replace(".", "p")


def _integrator_params_for(name: str, defaults: dict, integrator_params: dict) -> dict:
    """:data:`DEFAULT_PARAMS`, the scene's ``max_depth`` and the caller's overrides."""
    params = dict(DEFAULT_PARAMS.get(name, {}))
    if "max_depth" in defaults:
        params["max_depth"] = int(defaults["max_depth"])
    params.update(integrator_params.get(name, {}))
    return params


class _Renderer:
    """Renders one integrator on one loaded scene to budgets; its kernels are warmed up
    once, on creation (also what a Ray worker of :mod:`pmint.distributed` runs)."""

    def __init__(self, mi, sc, integ_name: str, params: dict, seed: int):
        self.mi, self.sc, self.name, self.params = mi, sc, integ_name, params
        self.base = _make_integrator(mi, integ_name, params)
        self.progressive = _progressive(self.base)
        # Mitsuba's plugins are split into renders of MAX_LANES; pmint's batch themselves.
        self.split = not type(self.base).__module__.startswith("pmint")
        # Warm-up: compile the kernels of one sample per pixel (two iterations for the
        # progressive ones, whose second iteration compiles its own kernels).
        _timed_render(mi, sc, _make_integrator(mi, integ_name, {**params, "iterations": 2})
                      if self.progressive else self.base, 1 if not self.progressive else 0, seed)

    def render(self, kind: str, budget, seed: int, max_spp: int):
        """(image HxWxC float32, spp or iterations, wall time, compile time, parameters)."""
        mi, sc, params = self.mi, self.sc, self.params
        used = dict(params)
        if kind == "time" and self.progressive:
            used.update(iterations=-1, timeout=budget)
            integ, n_spp = _make_integrator(mi, self.name, used), 0
        elif kind == "time":
            n_spp = _calibrate_spp(
                lambda s: _timed_render(mi, sc, self.base, s, seed + 1, self.split)[1],
                budget, max_spp)
            integ = self.base
        else:
            integ, n_spp = self.base, budget
        image, wall, compile_s = _timed_render(mi, sc, integ, n_spp, seed, self.split)
        if kind == "time" and not self.progressive:
            # The calibration's line can miss (photonmapper: its photon maps' fixed cost
            # varies, and per-sample cost falls with batch size; 1.8 s and 6.9 s were seen
            # for 5 s budgets): scale the spp by budget / wall and render again, twice at most.
            for _ in range(2):
                if abs(wall / budget - 1.0) <= TIME_TOLERANCE or n_spp >= max_spp:
                    break
                n_spp = int(min(max(round(n_spp * budget / max(wall, 1e-9)), 1), max_spp))
                image, wall, compile_s = _timed_render(mi, sc, integ, n_spp, seed, self.split)
        if self.progressive:
            n_spp = int(getattr(integ, "stats", {}).get("iterations", n_spp))
        return image, n_spp, wall, compile_s, used


def compare(scene, integrators, times=None, spp=None, iterations=None, res: int | None = None,
            seed: int = 0, out_dir="out/compare", integrator_params: dict | None = None,
            crop=None, max_spp: int = 1 << 16, verbose: bool = True, executor: str = "local",
            address: str | None = None, workers: int | None = None,
            cpus_per_worker: int = 1, reference=None, mask=None) -> list[dict]:
    """Render `scene` with each of `integrators` (plugin names) at each budget and compare
    with the scene's reference; returns the rows of results.csv (dicts, :data:`CSV_COLUMNS`
    plus ``compile_s`` and ``integrator_params``).

    Budgets: ``times`` (seconds of wall time) or ``spp`` (samples per pixel; for ``sppm``
    and ``ppm`` iterations; ``iterations`` is a synonym), exactly one of them.
    ``res``: image width = height, the reference's (64) or a divisor of it (the reference
    is box-downsampled); None: the reference's. ``integrator_params``: {name: {param:
    value}} over :data:`DEFAULT_PARAMS` and the scene's ``max_depth``. ``crop``: (x, y, w,
    h) in pixels of the grid's zoomed region; None picks where the reference has most
    detail. ``max_spp`` caps calibrated spp. ``reference``: an EXR file to compare with
    instead of the scene's bundled reference (any scene, any renderer; its JSON sidecar is
    read when present); ``mask``: an image whose black pixels are excluded
    (:func:`reference_at`). The scene must render at the reference's resolution (or, with
    ``res``, at a divisor of a square reference's): a mismatch is a ValueError.

    ``executor="ray"`` renders the cells (integrator x budget) as tasks on Ray workers
    (:mod:`pmint.distributed`: ``workers`` long-lived actors of ``cpus_per_worker`` CPUs and
    LLVM threads each, on a new local cluster or the one at ``address``); each worker warms
    an integrator's kernels up once. The images come back and are written and measured here,
    into the same files, CSV, plots and grid. Wall times are then those of a worker with
    ``cpus_per_worker`` threads while the others run too: compare them with each other, not
    with a local run's.
    """
    import drjit as dr
    import mitsuba as mi
    if mi.variant() is None:
        mi.set_variant("llvm_ad_rgb")
    if isinstance(integrators, str):
        integrators = [s for s in integrators.split(",") if s]
    if not integrators:
        raise ValueError("integrators: give at least one integrator name")
    if spp is not None and iterations is not None:
        raise ValueError("give spp or iterations (synonyms), not both")
    spp = spp if spp is not None else iterations
    if (times is None) == (spp is None):
        raise ValueError("give exactly one of times=[seconds ...] or spp=[samples ...]")
    kind, budgets = ("time", [float(t) for t in times]) if times is not None \
        else ("spp", [int(s) for s in spp])
    if not budgets or any(b <= 0 for b in budgets):
        raise ValueError(f"budgets must be positive, got {budgets}")
    if executor not in ("local", "ray"):
        raise ValueError(f"executor: 'local' or 'ray', got {executor!r}")
    if executor == "local" and (address is not None or workers is not None):
        raise ValueError("address and workers apply to executor='ray'")
    integrator_params = integrator_params or {}
    unknown = set(integrator_params) - set(integrators)
    if unknown:
        raise ValueError(f"integrator_params for integrators not compared: {sorted(unknown)}")

    say = (lambda msg: print(msg, flush=True)) if verbose else (lambda msg: None)
    scene_path = resolve_scene(scene)
    name = scene_path.stem
    mask_file = mask
    ref, mask, _ = reference_at(scene_path if reference is None else name, res,
                                reference=reference, mask=mask_file)
    res = ref.shape[1]
    defaults = _scene_defaults(scene_path)
    # The scene's own integrator is replaced by each compared one (mi.render(integrator=));
    # scenes without $res / $integrator parameters (a user's own) are loaded as they are.
    load_params = {k: v for k, v in (("res", str(res)), ("integrator", "path"))
                   if k in defaults}
    try:
        sc = mi.load_file(str(scene_path), **load_params)
    except Exception as e:
        raise ValueError(f"cannot load scene {scene_path}: {e}") from e
    film_w, film_h = (int(v) for v in sc.sensors()[0].film().crop_size())
    if (film_w, film_h) != (ref.shape[1], ref.shape[0]):
        raise ValueError(f"resolution mismatch: scene {scene_path.name} renders "
                         f"{film_w}x{film_h}, the reference "
                         f"{'(' + str(reference) + ') ' if reference is not None else ''}"
                         f"is {ref.shape[1]}x{ref.shape[0]}; render the reference at the "
                         f"scene's film size")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    machine, version = machine_line(), mi.__version__
    say(f"pmint compare: {name} at {res}x{res}, {', '.join(integrators)}; "
        f"budgets ({kind}) {budgets}; seed {seed}; {machine}"
        + (f"; on Ray{' at ' + address if address else ''}" if executor == "ray" else ""))

    def add_row(integ_name, budget, image, n_spp, wall, compile_s, used, machine):
        fname = f"{integ_name}_{_budget_tag(kind, budget)}.exr"
        mi.util.write_bitmap(str(out / fname), image, write_async=False)
        # Errors of the saved file, so that results.csv is recomputable from it.
        err = errors(metrics.load_exr(out / fname), ref, mask)
        row = {"scene": name, "integrator": integ_name, "budget_kind": kind,
               "budget": budget, "spp": n_spp, "wall_time_s": wall, **err,
               "image_file": fname, "seed": seed, "mitsuba_version": version,
               "machine": machine, "compile_s": compile_s, "integrator_params": used}
        rows.append(row)
        say(f"  {integ_name:>12} {kind} {budget:g}: {n_spp} spp, {wall:.2f} s "
            f"(+{compile_s:.2f} s compile), relMSE {err['relmse']:.4g}, "
            f"RMSE {err['rmse']:.4g} -> {fname}")

    rows = []
    if executor == "ray":
        if not {"res", "integrator"} <= set(defaults):
            # pmint.distributed's workers load the scene with $res and $integrator.
            raise ValueError(f"executor='ray' needs a scene with $res and $integrator "
                             f"parameters; {scene_path.name} has "
                             f"{', '.join(sorted(defaults)) or 'none'}: compare it locally")
        from .distributed import compare_cells
        cells = [(n, _integrator_params_for(n, defaults, integrator_params), kind, budget,
                  seed, max_spp) for n in integrators for budget in budgets]
        for n in integrators:            # bad parameters fail here, before a cluster starts
            _make_integrator(mi, n, _integrator_params_for(n, defaults, integrator_params))
        results = compare_cells(str(scene_path.resolve()), res, cells, workers=workers,
                                cpus_per_worker=cpus_per_worker, address=address,
                                variant=mi.variant())
        for (integ_name, _, _, budget, _, _), r in zip(cells, results):
            # (Ray hands numpy arrays out read-only, which mi.Bitmap refuses: a copy.)
            add_row(integ_name, budget, np.array(r["image"], np.float32), r["spp"], r["wall_time_s"],
                    r["compile_s"], r["used"], r["machine"])
    else:
        from .progress import bar
        with bar(total=len(integrators) * len(budgets), desc="compare", unit="image") as pb:
            for integ_name in integrators:
                renderer = _Renderer(mi, sc, integ_name,
                                     _integrator_params_for(integ_name, defaults,
                                                            integrator_params), seed)
                for budget in budgets:
                    pb.set_postfix_str(f"{integ_name} {budget:g}")
                    add_row(integ_name, budget, *renderer.render(kind, budget, seed, max_spp),
                            machine)
                    pb.update(1)
                dr.flush_malloc_cache()

    write_csv(rows, out / "results.csv")
    plot_errors(rows, out / "error_vs_time.png")
    crop = image_grid(rows, out, out / "grid.png", ref=ref, crop=crop,
                      exclude=_background_mask(mi, sc))
    (out / "results.json").write_text(json.dumps(
        {"scene": name, "scene_file": str(scene_path), "res": res, "seed": seed,
         "reference_file": str(reference) if reference is not None else None,
         "mask_file": str(mask_file) if mask_file is not None else None,
         "budget_kind": kind, "budgets": budgets, "grid_crop_xywh": list(crop),
         "machine": machine, "mitsuba_version": version, "drjit_version": dr.__version__,
         "variant": mi.variant(), "executor": executor, "rows": rows}, indent=2))
    say(f"pmint compare: wrote {out / 'results.csv'}, {out / 'error_vs_time.png'}, "
        f"{out / 'grid.png'}")
    return rows


# ---------------------------------------------------------------------------- CSV

def write_csv(rows, path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def read_csv(path) -> list[dict]:
    """Rows of a results.csv with numbers as numbers."""
    ints, floats = {"spp", "seed"}, {"budget", "wall_time_s", "rmse", "relmse", "mare"}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ints:
            r[k] = int(r[k])
        for k in floats:
            r[k] = float(r[k])
    return rows


# ---------------------------------------------------------------------------- figures

def _plt():
    import matplotlib
    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_errors(rows, path, metrics_shown=("rmse", "relmse", "mare")) -> None:
    """Log-log error against wall time, one panel per metric, one line per integrator."""
    plt = _plt()
    labels = dict(METRICS)
    fig, axes = plt.subplots(1, len(metrics_shown), figsize=(4.2 * len(metrics_shown), 3.6),
                             squeeze=False)
    integs = list(dict.fromkeys(r["integrator"] for r in rows))
    for ax, m in zip(axes[0], metrics_shown):
        for name in integs:
            rs = sorted((r for r in rows if r["integrator"] == name),
                        key=lambda r: r["wall_time_s"])
            t = [max(r["wall_time_s"], 1e-3) for r in rs]
            ax.loglog(t, [max(r[m], 1e-12) for r in rs], "o-", label=name)
        ax.set_xlabel("wall time (s)")
        ax.set_ylabel(labels[m])
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend()
    if rows:
        r = rows[0]
        fig.suptitle(f"{r['scene']}: error against time ({r['machine']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _srgb(img: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(img, np.float64)[..., :3], 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def detail_crop(ref: np.ndarray, size: int | None = None,
                exclude: np.ndarray | None = None) -> tuple[int, int, int, int]:
    """(x, y, w, h): the size x size window (default a quarter of the width, at least 4) with
    the largest sum of gradient magnitude of the tonemapped reference's luminance, not
    counting pixels next to `exclude` (HxW bool; :func:`compare` passes the pixels that see
    an emitter or nothing, whose outlines would otherwise always win and are alike in every
    integrator's image)."""
    lum = _srgb(ref) @ np.array([0.2126, 0.7152, 0.0722])
    h, w = lum.shape
    size = min(size or max(w // 4, 4), w, h)
    gy, gx = np.gradient(lum)
    detail = np.hypot(gx, gy)
    if exclude is not None:
        e = np.pad(np.asarray(exclude, bool), 1)
        near = np.zeros_like(detail, bool)
        for dy in range(3):
            for dx in range(3):
                near |= e[dy:dy + h, dx:dx + w]
        if not near.all():
            detail[near] = 0.0
    s = np.pad(detail.cumsum(0).cumsum(1), ((1, 0), (1, 0)))   # summed-area table
    win = s[size:, size:] - s[:-size, size:] - s[size:, :-size] + s[:-size, :-size]
    y, x = np.unravel_index(int(np.argmax(win)), win.shape)
    return int(x), int(y), size, size


def _background_mask(mi, scene) -> np.ndarray:
    """HxW bool: pixels whose centre ray hits an emitter or nothing."""
    import drjit as dr
    sensor = scene.sensors()[0]
    w, h = (int(v) for v in sensor.film().crop_size())
    idx = dr.arange(mi.UInt32, w * h)
    uv = mi.Point2f((mi.Float(idx % w) + 0.5) / w, (mi.Float(idx // w) + 0.5) / h)
    ray, _ = sensor.sample_ray(0.0, 0.5, uv, mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    hit_emitter = dr.select(si.is_valid(), si.shape.is_emitter(), False)
    return np.array(hit_emitter | ~si.is_valid(), dtype=bool).reshape(h, w)


def image_grid(rows, image_dir, path, ref=None, crop=None, budget=None,
               exclude=None) -> tuple:
    """Reference and each integrator's image at `budget` (default the largest) side by
    side, with a row of nearest-neighbour zoomed crops; titles give spp, time and relMSE.
    `crop` (x, y, w, h) or None: :func:`detail_crop` (with `exclude`). Returns the crop."""
    plt = _plt()
    from matplotlib.patches import Rectangle
    budget = max(r["budget"] for r in rows) if budget is None else budget
    sel = [r for r in rows if r["budget"] == budget]
    images = [metrics.load_exr(Path(image_dir) / r["image_file"]) for r in sel]
    if ref is None:
        ref = reference_at(sel[0]["scene"], images[0].shape[1])[0]
    x, y, w, h = crop or detail_crop(ref, exclude=exclude)
    panels = [("reference", ref)] + [
        (f"{r['integrator']}\n{r['spp']} spp, {r['wall_time_s']:.2f} s\n"
         f"relMSE {r['relmse']:.3g}", img) for r, img in zip(sel, images)]
    n = len(panels)
    fig, axes = plt.subplots(2, n, figsize=(2.4 * n, 5.2), squeeze=False)
    for j, (title, img) in enumerate(panels):
        t = _srgb(img)
        axes[0][j].imshow(t, interpolation="nearest")
        axes[0][j].add_patch(Rectangle((x - 0.5, y - 0.5), w, h, fill=False, ec="yellow", lw=1))
        axes[0][j].set_title(title, fontsize=8)
        axes[1][j].imshow(t[y:y + h, x:x + w], interpolation="nearest")
        for ax in (axes[0][j], axes[1][j]):
            ax.set_xticks([])
            ax.set_yticks([])
    kind = sel[0]["budget_kind"]
    fig.suptitle(f"{sel[0]['scene']}: equal {'time' if kind == 'time' else 'spp'} "
                 f"({budget:g} {'s' if kind == 'time' else 'spp'}); crop x={x} y={y} {w}x{h}",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return x, y, w, h
