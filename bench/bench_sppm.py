"""Equal-time error of ``sppm`` against Mitsuba's ``path`` (issue #4).

Run:  python bench/bench_sppm.py [--seconds 30] [--scenes cornell-box-spheres,pool]
                                 [--photons 100000] [--camera-samples 1,16]
                                 [--variant llvm_ad_rgb]

Each scene is rendered at the reference resolution (64) by both integrators for the same
wall-clock budget, in this one process, after an untimed warm-up render of each (kernel
compilation). ``sppm`` runs with ``iterations=-1, timeout=budget``; ``path`` renders chunks
of samples with distinct seeds, averaged by sample count, until the next chunk would end
past the budget. Both use the scene's max_depth (64).

Errors are against ``reference_renders/<scene>.exr``: RMSE, and RMSE with the reference's own
noise removed, sqrt(max(MSE - mean(Var[ref]), 0)) with Var[ref] the variance-of-the-mean
image beside the reference (E[(img - ref)²] = MSE(img) + Var[ref] for independent noise);
the pool reference (path, 24 K spp, SDS) has ~7 % noise per pixel, so the second figure is
the one to read there. The last column leaves out the pixels that see an emitter (reference
above 1, directly or through mirrors and glass): there SPPM's one camera sample per iteration
anti-aliases slowly, which ``camera_samples`` addresses; sppm is run once per value given.
The ratio is path's error over sppm's: above 1, sppm wins.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
try:  # Sets DRJIT_LIBLLVM_PATH to a working LLVM before drjit loads.
    import _pmint_llvm  # noqa: F401
except ImportError:
    pass

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def errors(img, ref, var):
    """(RMSE, RMSE without the reference's noise, the same without emitter pixels)."""
    e = (img - ref) ** 2
    unlit = ref.max(axis=2) <= 1.0
    mse, mse_u = float(np.mean(e)), float(np.mean(e[unlit]))
    return (mse ** 0.5, max(mse - float(np.mean(var)), 0.0) ** 0.5,
            max(mse_u - float(np.mean(var[unlit])), 0.0) ** 0.5)


def run_path(mi, dr, scene, budget):
    integ = mi.load_dict({"type": "path", "max_depth": 64})
    mi.render(scene, integrator=integ, spp=4, seed=10 ** 6)          # warm-up
    acc, spp_total, chunk, seed = None, 0, 4, 0
    t0 = time.perf_counter()
    while True:
        t = time.perf_counter()
        img = np.array(mi.render(scene, integrator=integ, spp=chunk, seed=seed), dtype=np.float64)
        dr.sync_thread()
        dt = time.perf_counter() - t
        acc = img * chunk if acc is None else acc + img * chunk
        spp_total += chunk
        seed += 1
        left = budget - (time.perf_counter() - t0)
        rate = chunk / max(dt, 1e-6)                      # samples per second
        if left <= 0 or left * rate < 1:
            break
        chunk = max(1, min(int(left * rate), int(budget * rate / 8) or 1))
    return acc / spp_total, time.perf_counter() - t0, f"{spp_total} spp"


def run_sppm(mi, dr, scene, budget, photons, camera_samples):
    props = {"type": "sppm", "photon_count": photons, "camera_samples": camera_samples,
             "max_depth": 64}
    mi.render(scene, integrator=mi.load_dict(props), spp=2, seed=10 ** 6)   # warm-up
    integ = mi.load_dict({**props, "iterations": -1, "timeout": float(budget)})
    t0 = time.perf_counter()
    img = np.array(mi.render(scene, integrator=integ), dtype=np.float64)
    dr.sync_thread()
    st = integ.stats
    return img, time.perf_counter() - t0, (f"{st['iterations']} iterations x {photons} photon "
                                           f"paths, mean radius {st['mean_radius']:.3g}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="budget per integrator and scene")
    ap.add_argument("--scenes", default="cornell-box-spheres,pool")
    ap.add_argument("--photons", type=int, default=100_000, help="sppm photon paths per iteration")
    ap.add_argument("--camera-samples", default="1,16",
                    help="sppm camera_samples values to run, comma-separated")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    args = ap.parse_args()

    import drjit as dr
    import mitsuba as mi

    import pmint  # noqa: F401  (registers sppm)
    mi.set_variant(args.variant)
    from pmint.metrics import load_reference

    print(f"bench_sppm: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"mitsuba {mi.__version__}, drjit {dr.__version__}, {args.variant}, "
          f"budget {args.seconds:g} s per integrator")
    print(f"{'scene':20s} {'integrator':10s} {'time s':>6s} {'RMSE':>9s} {'-refnoise':>9s} "
          f"{'no-emitter':>10s}  work")
    for name in args.scenes.split(","):
        ref, var, _ = load_reference(name)
        res = ref.shape[0]
        scene = mi.load_file(os.path.join(ROOT, "scenes", f"{name}.xml"), res=str(res),
                             integrator="path")
        runs = [("path", lambda scene=scene: run_path(mi, dr, scene, args.seconds))]
        for k in (int(v) for v in args.camera_samples.split(",")):
            runs.append((f"sppm K={k}", lambda k=k, scene=scene: run_sppm(
                mi, dr, scene, args.seconds, args.photons, k)))
        out = {}
        for label, fn in runs:
            img, t, work = fn()
            out[label] = errors(img, ref, var)
            print(f"{name:20s} {label:10s} {t:6.1f} " + " ".join(
                f"{e:{w}.4g}" for e, w in zip(out[label], (9, 9, 10))) + f"  {work}")
        ratio = lambda a, b: f"{a / b:.2f}" if b > 0 else "inf"
        for label, errs in out.items():
            if label != "path":
                print(f"{name:20s} ratio path/{label}: " + ", ".join(
                    f"{what} {ratio(p, s)}" for what, p, s in
                    zip(("RMSE", "-refnoise", "no-emitter"), out["path"], errs)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
