"""The pmint command: demo, render, reference, compare, render-distributed, info.

SCENE is a scene file or the name of a bundled scene (``pmint.scenes.names()``), so every
command works from any directory after a plain ``pip install``.

The command sets up a working LLVM before anything imports drjit (see
:mod:`pmint.llvm`), so it works on machines whose default libLLVM is broken.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import sys
import time


DEMO_SCENE = "cornell-box-spheres"


class _QuietIterations(logging.Filter):
    """Drops the integrators' per-iteration INFO lines (the progress bar shows progress)."""

    def filter(self, record):
        return not (record.levelno <= logging.INFO and ": iteration " in record.getMessage())


class _Stderr(logging.StreamHandler):
    """Writes to the sys.stderr of the moment (tests and notebooks replace it)."""
    _pmint_cli = True

    def emit(self, record):
        self.stream = sys.stderr
        super().emit(record)


def _setup_logging(verbose: bool) -> None:
    """pmint's INFO lines (legacy parameters, maps left out) on stderr."""
    log = logging.getLogger("pmint")
    for h in [h for h in log.handlers if getattr(h, "_pmint_cli", False)]:
        log.removeHandler(h)
    h = _Stderr(sys.stderr)
    h.setFormatter(logging.Formatter("%(message)s"))
    if not verbose:
        h.addFilter(_QuietIterations())
    log.addHandler(h)
    if log.level == logging.NOTSET or log.level > logging.INFO:
        log.setLevel(logging.INFO)


def _setup(variant: str):
    import _pmint_llvm  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
    import mitsuba as mi
    import pmint  # noqa: F401  (registers the integrators)
    mi.set_variant(variant)
    return mi


def _write(mi, image, out: pathlib.Path):
    out.parent.mkdir(parents=True, exist_ok=True)
    mi.util.write_bitmap(str(out), image, write_async=False)
    png = out.with_suffix(".png")
    mi.util.write_bitmap(str(png), image, write_async=False)
    return png


def _integrator_name(integ) -> str:
    name = getattr(integ, "NAME", None) or type(integ).__name__
    if name in ("MonteCarloIntegrator", "SamplingIntegrator", "AdjointIntegrator"):
        name = str(integ).split("[", 1)[0].strip() or name   # Mitsuba's C++ plugins
    return name


def _jsonable(v):
    """Integrator stats as JSON: numbers, strings, lists and dicts; anything else as str."""
    import numpy as np
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if isinstance(v, np.generic):
        return v.item()
    try:
        a = np.asarray(v)
        if a.dtype.kind in "biuf" and a.size <= 16:
            return a.tolist() if a.ndim else a.item()
    except Exception:
        pass
    return str(v)


def _scene_integrator_type(scene_path: pathlib.Path, defaults: dict) -> str | None:
    """The plugin name of the scene's top-level <integrator> ($integrator resolved)."""
    import xml.etree.ElementTree as ET
    el = ET.parse(scene_path).getroot().find("integrator")
    if el is None:
        return None
    t = el.get("type", "")
    return defaults.get(t[1:], t) if t.startswith("$") else t


def _check_integrator(name: str) -> None:
    from .reference import registered_integrators
    names = registered_integrators()
    if name not in names:
        raise ValueError(f"integrator {name!r} is not registered; registered integrators: "
                         f"{', '.join(names)}")


def _scene_and_params(args):
    """(scene file, ``--param`` dict) of a command, or None after printing why not (a bad
    ``--param``, an unknown scene, a missing mesh or texture file)."""
    try:
        params = _plain_params(args.param)
    except ValueError as e:
        print(f"pmint: {e}", file=sys.stderr)
        return None
    from . import scenes
    try:
        scene_path = scenes.resolve(args.scene)
        scenes.check_dependencies(scene_path)
    except FileNotFoundError as e:
        print(f"pmint: {e}", file=sys.stderr)
        return None
    return scene_path, params


def cmd_render(args) -> int:
    found = _scene_and_params(args)
    if found is None:
        return 2
    scene_path, params = found
    mi = _setup(args.variant)
    from .reference import scene_defaults
    defaults = scene_defaults(scene_path)
    load = {}
    if args.res:
        if "res" not in defaults:
            print(f"pmint: --res: {scene_path.name} has no $res parameter", file=sys.stderr)
            return 2
        load["res"] = str(args.res)
    if args.integrator:
        try:
            _check_integrator(args.integrator)
        except ValueError as e:
            print(f"pmint: {e}", file=sys.stderr)
            return 2
        if "integrator" in defaults:
            load["integrator"] = args.integrator
    try:
        scene = mi.load_file(str(scene_path), **load)
    except Exception as e:  # Mitsuba reports XML errors with file and line
        print(f"pmint: cannot load {scene_path}: {e}", file=sys.stderr)
        return 2
    integ = scene.integrator()
    integ_type = args.integrator or _scene_integrator_type(scene_path, defaults)
    if params or args.time or (args.integrator and "integrator" not in defaults):
        # An integrator of its own: the scene's max_depth default, then --param, --time.
        spec = {"type": integ_type}
        if "max_depth" in defaults:
            spec["max_depth"] = int(defaults["max_depth"])
        spec.update(params)
        if args.time:
            spec.update(timeout=float(args.time), iterations=-1)
        try:
            integ = mi.load_dict(spec)
        except Exception as e:
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else repr(e)
            if args.time and ("timeout" in msg or "iterations" in msg):
                msg += (f" (--time needs an integrator with a 'timeout' parameter: sppm, ppm, "
                        f"vcm, bdpt; {integ_type} has none)")
            print(f"pmint: cannot create integrator {integ_type!r} with {spec}: {msg}",
                  file=sys.stderr)
            return 2
    film = scene.sensors()[0].film()
    spp = args.spp or scene.sensors()[0].sampler().sample_count()
    name = _integrator_name(integ)
    w, h = (int(v) for v in film.crop_size())
    budget = f"{args.time:g} s" if args.time else f"{spp} spp"
    print(f"pmint: rendering {scene_path.name} ({w}x{h}) with {name}, {budget}, "
          f"seed {args.seed} ...", flush=True)
    from .progress import bar
    t0 = time.perf_counter()
    pb = None
    if hasattr(integ, "callback"):   # progressive integrators: a bar over the iterations
        n = getattr(integ, "iterations", 0) or spp
        if args.time:
            pb = bar(total=float(args.time), desc=name, unit="s",
                     bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.0f} s "
                                "[{elapsed}<{remaining}{postfix}]")
        else:
            pb = bar(total=None if n == -1 else n, desc=name, unit="it")

        def progress(i, snapshot, stats):
            if args.time:
                pb.update(min(time.perf_counter() - t0, float(args.time)) - pb.n)
                pb.set_postfix_str(f"iteration {i}")
            else:
                pb.update(i - pb.n)
        integ.callback = progress
    try:
        image = mi.render(scene, integrator=integ, spp=args.spp, seed=args.seed)
        import drjit as dr
        dr.eval(image)
        dr.sync_thread()
    finally:
        if pb is not None:
            pb.close()
    dt = time.perf_counter() - t0
    out = pathlib.Path(args.output)
    png = _write(mi, image, out)
    stats = getattr(integ, "stats", None) or {}
    js = out.with_suffix(".json")
    js.write_text(json.dumps(_jsonable({
        "scene_file": str(scene_path.resolve()), "integrator": name, "params": params,
        "spp": args.spp or spp, "time_budget_s": args.time or None, "seed": args.seed,
        "variant": mi.variant(), "resolution": [w, h], "wall_time_s": round(dt, 3),
        "files": {"image": out.name, "png": png.name},
        "stats": {k: v for k, v in stats.items() if k != "scene"},
    }), indent=2) + "\n")
    print(f"pmint: rendered {scene_path.name} with {name} in {dt:.2f} s "
          f"-> {out}, {png}, {js}")
    for k, v in stats.items():
        if k != "scene":
            print(f"  {k}: {v}")
    return 0


def cmd_demo(args) -> int:
    args.scene = DEMO_SCENE
    args.spp = args.spp or 32   # ~5 s on 2 cores at the scene's 128 x 128
    args.integrator = args.integrator or None
    return cmd_render(args)


def cmd_reference(args) -> int:
    found = _scene_and_params(args)
    if found is None:
        return 2
    scene_path, params = found
    _setup(args.variant)
    from .reference import render_reference, DEFAULT_SEED
    spp = None if args.time else (args.spp or 1024)
    passes = args.passes or (min(16, spp) if spp else 16)
    if spp is not None and spp % passes:
        spp = max(spp // passes, 1) * passes
    try:
        render_reference(scene_path, args.output, spp=spp, runs=passes,
                         integrator=args.integrator, res=args.res or None,
                         max_depth=args.max_depth,
                         seed=DEFAULT_SEED if args.seed is None else args.seed,
                         note=args.note, fill=args.fill, time_s=args.time,
                         spp_per_pass=args.pass_spp or None, integrator_params=params,
                         say=lambda m: print(f"pmint reference: {m}", file=sys.stderr,
                                             flush=True),
                         command=" ".join(["pmint"] + sys.argv[1:]))
    except (ValueError, FileNotFoundError) as e:
        print(f"pmint: {e}", file=sys.stderr)
        return 2
    return 0


def _param_value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def _integrator_params(items) -> dict:
    """``["photonmapper.glossy_samples=4", ...]`` -> {"photonmapper": {"glossy_samples": 4}}."""
    out: dict = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        name, dot, param = key.partition(".")
        if not (sep and dot and name and param):
            raise ValueError(f"--param {item!r}: expected INTEGRATOR.NAME=VALUE")
        out.setdefault(name, {})[param] = _param_value(value)
    return out


def cmd_compare(args) -> int:
    try:
        params = _integrator_params(args.param)
        crop = tuple(int(v) for v in args.crop.split(",")) if args.crop else None
        if crop is not None and len(crop) != 4:
            raise ValueError(f"--crop {args.crop!r}: expected X,Y,W,H")
    except ValueError as e:
        print(f"pmint: {e}", file=sys.stderr)
        return 2
    _setup(args.variant)
    from .compare import compare, resolve_scene
    try:
        resolve_scene(args.scene)
    except FileNotFoundError as e:
        print(f"pmint: {e}", file=sys.stderr)
        return 2
    integrators = [s.strip() for s in args.integrators.split(",") if s.strip()]
    if (args.address or args.workers) and not args.ray:
        print("pmint: --address and --workers need --ray", file=sys.stderr)
        return 2
    ray_kw = {"executor": "ray", "address": args.address, "workers": args.workers or None} \
        if args.ray else {}
    try:
        for n in integrators:
            _check_integrator(n)
        compare(args.scene, integrators, times=args.time, spp=args.spp, res=args.res or None,
                seed=args.seed, out_dir=args.output, integrator_params=params, crop=crop,
                reference=args.reference, mask=args.mask, **ray_kw)
    except (ValueError, ImportError, FileNotFoundError) as e:
        print(f"pmint: {e}", file=sys.stderr)
        return 2
    return 0


def _plain_params(items) -> dict:
    """``["photon_count=5000", ...]`` -> {"photon_count": 5000}."""
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not (sep and key):
            raise ValueError(f"--param {item!r}: expected NAME=VALUE")
        out[key] = _param_value(value)
    return out


def cmd_render_distributed(args) -> int:
    try:
        params = _plain_params(args.param)
    except ValueError as e:
        print(f"pmint: {e}", file=sys.stderr)
        return 2
    mi = _setup(args.variant)
    try:
        from . import distributed
    except ImportError as e:
        print(f"pmint: {e}", file=sys.stderr)
        return 2
    scene_params = {"res": args.res} if args.res else None
    from .progress import bar
    pb = bar(total=None, desc="render-distributed", unit="chunk")

    def progress(ev):       # a bar over the chunks; worker deaths as lines
        if ev["event"] == "done":
            seed, start, n = ev["key"]
            if pb.total != ev["total"]:
                pb.total = ev["total"]
            pb.set_postfix_str(f"iterations {start}-{start + n - 1} on worker {ev['worker']}")
            pb.update(ev["done"] - pb.n)
        else:
            pb.write(f"  worker {ev['worker']} died ({ev['error']}); re-running {ev['key']}",
                     file=sys.stderr)

    try:
        integ = distributed.integrator_spec(args.integrator, params) if args.integrator else None
        print(f"pmint: distributed render of {args.scene} with "
              f"{args.integrator or 'the scene integrator'}, iterations {args.first_iteration}-"
              f"{args.first_iteration + args.iterations - 1} of seed {args.seed}, "
              f"{args.workers or 'auto'} workers"
              f"{' at ' + args.address if args.address else ' (local Ray cluster)'} ...",
              flush=True)
        with distributed.RenderPool(args.scene, integ, workers=args.workers or None,
                                    cpus_per_worker=args.cpus_per_worker, variant=args.variant,
                                    scene_params=scene_params, address=args.address) as pool:
            r = pool.render(args.iterations, seed=args.seed, first_iteration=args.first_iteration,
                            chunk=args.chunk or None, output=args.output, progress=progress)
    except distributed.NotSplittableError as e:
        pb.close()
        print(f"pmint: {e}\n(on the command line: --param radius_mode=global)", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, TypeError, ImportError) as e:
        pb.close()
        print(f"pmint: {e}", file=sys.stderr)
        return 2
    pb.close()
    png = pathlib.Path(r.files["image"]).with_suffix(".png")
    mi.util.write_bitmap(str(png), r.mean().astype("float32"), write_async=False)
    hosts = sorted({c["host"] for c in r.chunks})
    print(f"pmint: {r.iterations} iterations ({len(r.chunks)} chunks on "
          f"{len({(c['host'], c['pid']) for c in r.chunks})} workers, {', '.join(hosts)}; "
          f"{len(r.deaths)} workers died) in {r.wall_s:.2f} s")
    for k, v in r.files.items():
        print(f"  {k}: {v}")
    print(f"  {png}")
    return 0


def cmd_info(args) -> int:
    import _pmint_llvm
    print("DRJIT_LIBLLVM_PATH =", os.environ.get("DRJIT_LIBLLVM_PATH"))
    print("working LLVM candidates:", _pmint_llvm.candidates())
    mi = _setup(args.variant)
    import drjit as dr
    import pmint
    print("mitsuba", mi.__version__, "drjit", dr.__version__, "LLVM", dr.detail.llvm_version())
    print("integrators:", ", ".join(pmint.INTEGRATORS))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pmint", description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")
    ap.add_argument("-v", "--verbose", action="store_true",
                    help="also print the integrators' per-iteration log lines")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def variant_arg(sp):   # also after the command: pmint render --variant llvm_ad_mono ...
        sp.add_argument("--variant", default=argparse.SUPPRESS,
                        help="Mitsuba variant (default llvm_ad_rgb)")

    for name in ("render", "demo"):
        sp = sub.add_parser(name, help="render a scene" if name == "render" else
                            f"render the demo scene ({DEMO_SCENE}) with photonmapper")
        if name == "render":
            sp.add_argument("scene", help="Mitsuba XML scene (a path, or the name of a "
                                          "bundled scene, e.g. cornell-box)")
        sp.add_argument("-o", "--output", default="out/demo.exr" if name == "demo" else "out.exr",
                        help="output EXR (a tonemapped PNG and a JSON of the integrator's "
                             "stats are written beside it)")
        sp.add_argument("--spp", type=int, default=0, help="samples per pixel (0: the scene's)")
        sp.add_argument("--res", type=int, default=0, help="image width = height (scenes' $res)")
        sp.add_argument("--seed", type=int, default=0)
        sp.add_argument("--integrator", default=None, help="override the scene's integrator")
        sp.add_argument("--param", action="append", metavar="NAME=VALUE",
                        help="integrator parameter, typed like the XML: 5 integer, 0.5 float, "
                             "true/false boolean, else string (repeatable)")
        sp.add_argument("--time", type=float, default=None, metavar="S",
                        help="render for S seconds (integrators with 'timeout': sppm, ppm, "
                             "vcm, bdpt)")
        variant_arg(sp)
    sp = sub.add_parser("reference", help="render a reference (mean, variance, JSON "
                        "provenance) of any scene, for pmint compare --reference")
    sp.add_argument("scene", help="Mitsuba XML scene (a path, or a bundled scene's name)")
    sp.add_argument("-o", "--output", required=True, help="output EXR of the mean "
                    "(<stem>.var.exr, <stem>.json beside it)")
    sp.add_argument("--integrator", default=None,
                    help="any registered integrator (default: path, or volpath when the "
                         "scene has media)")
    budget = sp.add_mutually_exclusive_group()
    budget.add_argument("--time", type=float, default=None, metavar="S",
                        help="render independent passes for S seconds")
    budget.add_argument("--spp", type=int, default=0, metavar="N",
                        help="total samples per pixel (default 1024), in --passes passes")
    sp.add_argument("--passes", type=int, default=0,
                    help="independent passes with --spp (default 16; 2 at least)")
    sp.add_argument("--pass-spp", type=int, default=0,
                    help="samples per pixel of each pass with --time (default 16)")
    sp.add_argument("--res", type=int, default=0, help="image width = height (scenes' $res)")
    sp.add_argument("--max-depth", type=int, default=None,
                    help="override the scene's max_depth default")
    sp.add_argument("--seed", type=int, default=None, help="seed of the first pass "
                    "(default 1000000, away from the small seeds of test renders)")
    sp.add_argument("--param", action="append", metavar="NAME=VALUE",
                    help="integrator parameter (repeatable)")
    sp.add_argument("--fill", default=None, metavar="INTEGRATOR",
                    help="light tracers only: render the pixels they cannot with INTEGRATOR")
    sp.add_argument("--note", default=None, help="caveat to record in the sidecar")
    variant_arg(sp)
    sp = sub.add_parser("compare", help="error against time of several integrators on a scene "
                        "with a reference: CSV, log-log plot, image grid")
    sp.add_argument("scene", help="scene (a path, or a bundled scene's name: those have "
                                  "references)")
    sp.add_argument("--integrators", default="path,photonmapper",
                    help="comma-separated plugin names (default path,photonmapper)")
    budget = sp.add_mutually_exclusive_group(required=True)
    budget.add_argument("--time", type=float, nargs="+", metavar="S", help="wall-time budgets (s)")
    budget.add_argument("--spp", type=int, nargs="+", metavar="N",
                        help="samples per pixel (iterations for sppm/ppm)")
    sp.add_argument("--res", type=int, default=0,
                    help="image width = height: the reference's (0, default) or a divisor of it")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--param", action="append", metavar="INTEGRATOR.NAME=VALUE",
                    help="integrator parameter, e.g. photonmapper.glossy_samples=4 (repeatable)")
    sp.add_argument("--crop", default=None, metavar="X,Y,W,H",
                    help="zoomed region of the grid in pixels (default: where the reference "
                         "has most detail)")
    sp.add_argument("--reference", default=None, metavar="REF.exr",
                    help="compare with this EXR (any renderer's; its .json sidecar is read "
                         "when present) instead of the bundled reference")
    sp.add_argument("--mask", default=None, metavar="MASK.png|exr",
                    help="leave the black pixels of this image out of the errors")
    sp.add_argument("-o", "--output", default="out/compare", help="output folder")
    variant_arg(sp)
    sp.add_argument("--ray", action="store_true",
                    help="render the grid's cells as tasks on Ray workers (pmint[ray])")
    sp.add_argument("--address", default=None,
                    help="with --ray: join this Ray cluster (default: start a local one)")
    sp.add_argument("--workers", type=int, default=0,
                    help="with --ray: worker actors (default: the cluster's CPUs)")
    sp = sub.add_parser("render-distributed",
                        help="one render split into ranges of iterations over Ray workers "
                             "(sppm/ppm with radius_mode=global, vcm, bdpt; pmint[ray])")
    sp.add_argument("scene", help="Mitsuba XML scene (path, or a name in scenes/)")
    sp.add_argument("--integrator", default=None,
                    help="plugin name (default: the scene's integrator), e.g. sppm with "
                         "--param radius_mode=global")
    sp.add_argument("--param", action="append", metavar="NAME=VALUE",
                    help="integrator parameter, e.g. photon_count=100000 (repeatable)")
    sp.add_argument("--iterations", type=int, required=True, help="global iterations in all")
    sp.add_argument("--first-iteration", type=int, default=0,
                    help="first global iteration index (continue an earlier run)")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--workers", type=int, default=0,
                    help="worker actors (default: the cluster's CPUs / --cpus-per-worker, "
                         "or its GPUs for a cuda variant)")
    sp.add_argument("--cpus-per-worker", type=int, default=1,
                    help="CPUs (LLVM threads) per worker (default 1)")
    sp.add_argument("--chunk", type=int, default=0,
                    help="iterations per task (default: about 4 tasks per worker)")
    sp.add_argument("--res", type=int, default=0, help="image width = height (scenes' $res)")
    sp.add_argument("--address", default=None,
                    help="join this Ray cluster ('auto', 'host:6379', 'ray://host:10001'); "
                         "default: start a local one on this machine")
    sp.add_argument("-o", "--output", default="out.exr",
                    help="output EXR; <stem>.variance.exr, <stem>.json (and a PNG) beside it")
    variant_arg(sp)
    variant_arg(sub.add_parser("info", help="print the LLVM, Mitsuba and Dr.Jit set-up"))
    args = ap.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return {"render": cmd_render, "demo": cmd_demo, "compare": cmd_compare,
                "reference": cmd_reference, "render-distributed": cmd_render_distributed,
                "info": cmd_info}[args.cmd](args)
    except Exception as e:
        from .llvm import LLVMError
        if isinstance(e, LLVMError):
            print(str(e), file=sys.stderr)
            return 3
        refusal = _refusal(e)
        if refusal is not None:   # a scene feature the integrator does not handle
            print(f"pmint: {refusal}", file=sys.stderr)
            return 2
        raise


def _refusal(exc):
    """The UnsupportedScene in ``exc``'s chain (``mi.render`` re-raises an integrator's
    exception as the cause of a RuntimeError of its custom operation), or None."""
    from .support import UnsupportedScene
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, UnsupportedScene):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


if __name__ == "__main__":
    sys.exit(main())
