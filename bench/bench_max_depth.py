"""photonmapper under a max_depth limit: render time with the per-limit irradiance cache
against the direct final-gather estimates, the camera pass as symbolic loops against its
wavefront walk, and against Mitsuba's ``path``, in one process.

Under a ``max_depth`` that leaves photons out, every estimate counts only photons short
enough. Since 2026-12-24 the irradiance cache then holds E per photon-depth limit
(``PhotonMapper.cache_limits``); before, final gathering fell back to a fixed-radius photon
estimate per gather hit (what ``gather_lookup=radius`` still does, so it stands in for the
old code here). Since 2026-12-24 too, the camera pass and the final-gather chains walk as
symbolic loops under a limit as well (each shaded vertex with its own photon-depth limit);
``walk`` is the wavefront walk they took before (one shading batch per walk depth, a
kernel per bounce), the integrator's ``_chain_loops`` switched off. Each configuration
renders once untimed (kernel compilation), then ``--repeats`` times taking turns; the
medians of the per-turn ratios are printed, then where one more render of each
photonmapper configuration spends its kernel time (Dr.Jit's kernel history: launches,
total, the ``--kernels`` largest).

    .venv/bin/python bench/bench_max_depth.py [--scenes cornell-box,pool] [--res 256]
                                              [--spp 4] [--max-depth 10] [--repeats 4]
"""
import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
try:  # Sets DRJIT_LIBLLVM_PATH to a working LLVM before drjit loads.
    import _pmint_llvm  # noqa: F401
except ImportError:
    pass

import pmint  # noqa: F401,E402
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def timed(scene, integ, spp, seed):
    dr.sync_thread()
    t = time.perf_counter()
    dr.eval(mi.render(scene, integrator=integ, spp=spp, seed=seed))
    dr.sync_thread()
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="cornell-box,cornell-box-spheres,pool")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=4, help="photonmapper camera samples per pixel")
    ap.add_argument("--max-depth", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--kernels", type=int, default=3, help="largest kernels listed (0: none)")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    a = ap.parse_args()
    mi.set_variant(a.variant)
    from pmint.machine import machine_line
    print(f"bench_max_depth on {machine_line()}, {a.variant}, {a.res}x{a.res}, "
          f"photonmapper {a.spp} spp, max_depth {a.max_depth}, median of {a.repeats}")
    for name in a.scenes.split(","):
        scene = mi.load_file(os.path.join(ROOT, "scenes", f"{name}.xml"), res=str(a.res))
        integ = {
            "cache": mi.load_dict({"type": "photonmapper", "max_depth": a.max_depth}),
            "radius": mi.load_dict({"type": "photonmapper", "max_depth": a.max_depth,
                                    "gather_lookup": "radius"}),
            "walk": mi.load_dict({"type": "photonmapper", "max_depth": a.max_depth}),
            "path": mi.load_dict({"type": "path", "max_depth": a.max_depth}),
        }
        integ["walk"]._chain_loops = False
        spp = {"cache": a.spp, "radius": a.spp, "walk": a.spp, "path": 1}
        for k in integ:
            timed(scene, integ[k], spp[k], 0)
        t = {k: [] for k in integ}
        for rep in range(a.repeats):
            for k in integ:
                t[k].append(timed(scene, integ[k], spp[k], rep + 1))
        pm = integ["cache"]
        lim = len(pm.stats["cache_limits"])
        rel = lambda x, y: statistics.median(p / q for p, q in zip(t[x], t[y]))  # noqa: E731
        print(f"  {name:22s} cache {statistics.median(t['cache']):6.2f} s  radius "
              f"{statistics.median(t['radius']):6.2f} s  (radius/cache {rel('radius', 'cache'):.2f}x)  "
              f"walk {statistics.median(t['walk']):6.2f} s  (walk/cache {rel('walk', 'cache'):.2f}x; "
              f"{'limited, ' + str(lim) + ' cache limits' if pm._limited else 'not limited'}); "
              f"path 1 spp {statistics.median(t['path']) * 1e3:.0f} ms: cache render = "
              f"{rel('cache', 'path'):.1f} path spp")
        for k in ("cache", "radius", "walk") if a.kernels else ():
            dr.kernel_history()
            dr.set_flag(dr.JitFlag.KernelHistory, True)
            try:
                timed(scene, integ[k], spp[k], 99)
                hist = dr.kernel_history()
            finally:
                dr.set_flag(dr.JitFlag.KernelHistory, False)
            ms = sorted(((h.get("execution_time", 0.0), h.get("size", 0), h.get("operation_count", 0))
                         for h in hist), reverse=True)
            top = ", ".join(f"{m:.0f} ms ({n} lanes, {o} ops)" for m, n, o in ms[:a.kernels])
            print(f"      {k:6s}: {len(hist)} launches, kernels {sum(m for m, _, _ in ms):.0f} ms; "
                  f"largest {top}")


if __name__ == "__main__":
    main()
