"""The ``pmint`` command: ``pmint demo``, ``render SCENE -o out.exr``, ``compare``, ``info``.

The command sets up a working LLVM before anything imports drjit (see
:mod:`pmint.llvm`), so it works on machines whose default libLLVM is broken.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time


def _repo_scenes() -> pathlib.Path:
    here = pathlib.Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "scenes").is_dir():
            return parent / "scenes"
    return pathlib.Path("scenes")


DEMO_SCENE = "cornell-box-spheres.xml"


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
    name = type(integ).__name__
    if name in ("MonteCarloIntegrator", "SamplingIntegrator", "AdjointIntegrator"):
        name = str(integ).split("[", 1)[0].strip() or name   # Mitsuba's C++ plugins
    return name


def cmd_render(args) -> int:
    scene_path = pathlib.Path(args.scene)
    if not scene_path.exists():
        candidate = _repo_scenes() / args.scene
        if not candidate.exists():
            print(f"pmint: scene file not found: {args.scene}", file=sys.stderr)
            return 2
        scene_path = candidate
    mi = _setup(args.variant)
    params = {}
    if args.res:
        params["res"] = str(args.res)
    if args.integrator:
        params["integrator"] = args.integrator
    try:
        scene = mi.load_file(str(scene_path), **params)
    except Exception as e:  # Mitsuba reports XML errors with file and line
        print(f"pmint: cannot load {scene_path}: {e}", file=sys.stderr)
        return 2
    integ = scene.integrator()
    film = scene.sensors()[0].film()
    spp = args.spp or scene.sensors()[0].sampler().sample_count()
    print(f"pmint: rendering {scene_path.name} ({film.crop_size()[0]}x{film.crop_size()[1]}) "
          f"with {_integrator_name(integ)}, {spp} spp, seed {args.seed} ...", flush=True)
    t0 = time.perf_counter()
    if hasattr(integ, "callback"):   # progressive integrators: a line per iteration
        n = getattr(integ, "iterations", 0) or spp
        total = "?" if n == -1 else n

        def progress(i, snapshot, stats):
            print(f"  iteration {i}/{total}  {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
        integ.callback = progress
    image = mi.render(scene, spp=args.spp, seed=args.seed)
    import drjit as dr
    dr.eval(image)
    dr.sync_thread()
    dt = time.perf_counter() - t0
    png = _write(mi, image, pathlib.Path(args.output))
    print(f"pmint: rendered {scene_path.name} with {_integrator_name(integ)} in {dt:.2f} s "
          f"-> {args.output}, {png}")
    stats = getattr(integ, "stats", None)
    if stats:
        for k, v in stats.items():
            if k != "scene":
                print(f"  {k}: {v}")
    return 0


def cmd_demo(args) -> int:
    args.scene = DEMO_SCENE
    args.spp = args.spp or 4   # a few seconds on 2 cores at the scene's 128 x 128
    args.integrator = args.integrator or None
    return cmd_render(args)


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
    try:
        compare(args.scene, integrators, times=args.time, spp=args.spp, res=args.res or None,
                seed=args.seed, out_dir=args.output, integrator_params=params, crop=crop)
    except ValueError as e:
        print(f"pmint: {e}", file=sys.stderr)
        return 2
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
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("render", "demo"):
        sp = sub.add_parser(name, help="render a scene" if name == "render" else
                            f"render the demo scene ({DEMO_SCENE}) with photonmapper")
        if name == "render":
            sp.add_argument("scene", help="Mitsuba XML scene (path, or a name in scenes/)")
        sp.add_argument("-o", "--output", default="out/demo.exr" if name == "demo" else "out.exr",
                        help="output EXR (a tonemapped PNG is written beside it)")
        sp.add_argument("--spp", type=int, default=0, help="samples per pixel (0: the scene's)")
        sp.add_argument("--res", type=int, default=0, help="image width = height (scenes' $res)")
        sp.add_argument("--seed", type=int, default=0)
        sp.add_argument("--integrator", default=None, help="override the scene's $integrator")
    sp = sub.add_parser("compare", help="error against time of several integrators on a scene "
                        "with a reference: CSV, log-log plot, image grid")
    sp.add_argument("scene", help="scene with a reference (path, or a name in scenes/)")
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
    sp.add_argument("-o", "--output", default="out/compare", help="output folder")
    sub.add_parser("info", help="print the LLVM, Mitsuba and Dr.Jit set-up")
    args = ap.parse_args(argv)
    try:
        return {"render": cmd_render, "demo": cmd_demo, "compare": cmd_compare,
                "info": cmd_info}[args.cmd](args)
    except Exception as e:
        from .llvm import LLVMError
        if isinstance(e, LLVMError):
            print(str(e), file=sys.stderr)
            return 3
        raise


if __name__ == "__main__":
    sys.exit(main())
