"""Photon tracing speed against Mitsuba's own ray casting, in the same process.

Prints photon paths/s and rays/s of pmint's tracer, the rate of
``scene.ray_intersect`` (its ``.p`` evaluated: Dr.Jit leaves out the fields nothing reads; the
target's baseline), of the same with every field stored, of a bare bounce (intersection, BSDF
sample, next ray), and of ``ray_intersect_preliminary`` on as many random rays, and the
ratios. Target (developers' brief): photon tracing at >= 80 % of Mitsuba's ray_intersect rate.

    .venv/bin/python bench/bench_tracing.py [--photons 2000000] [--scene cornell-box] [--history]
"""
import argparse
import pathlib
import time

import pmint  # noqa: F401  (LLVM set-up before mitsuba)
import drjit as dr
import mitsuba as mi

ROOT = pathlib.Path(__file__).resolve().parent.parent


def clock(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        dr.sync_thread()
        t = time.perf_counter()
        out = fn()
        dr.eval(out)
        dr.sync_thread()
        best = min(best, time.perf_counter() - t)
    return best, out


def random_rays(scene, n, seed=1):
    """Rays from random points inside the scene's bounding box in uniform directions."""
    rng = mi.PCG32(n, initseq=mi.UInt64(seed))
    bb = scene.bbox()
    o = bb.min + (bb.max - bb.min) * mi.Vector3f(rng.next_float32(), rng.next_float32(), rng.next_float32()) * 0.98 \
        + (bb.max - bb.min) * 0.01
    d = mi.warp.square_to_uniform_sphere(mi.Point2f(rng.next_float32(), rng.next_float32()))
    ray = mi.Ray3f(o, d)
    dr.eval(ray)
    return ray


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photons", type=int, default=2_000_000)
    ap.add_argument("--scene", default="cornell-box")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--history", action="store_true",
                    help="also print where a pass's time goes (Dr.Jit's kernel history)")
    a = ap.parse_args()
    mi.set_variant(a.variant)
    from pmint.tracing.photons import trace_photons

    scene = mi.load_file(str(ROOT / "scenes" / f"{a.scene}.xml"), res="16", integrator="path")
    # Warm-up (kernel compilation is not what we measure).
    trace_photons(scene, 10_000, seed=99)
    t_trace, pm = clock(lambda: trace_photons(scene, a.photons, seed=1).position)
    pm = trace_photons(scene, a.photons, seed=1)
    n_rays = pm.n_rays
    ray = random_rays(scene, n_rays)
    scene.ray_intersect(random_rays(scene, 1000))
    t_full, _ = clock(lambda: scene.ray_intersect(ray).p)
    t_pre, _ = clock(lambda: scene.ray_intersect_preliminary(ray).t)
    # Every field of the SurfaceInteraction stored (above, Dr.Jit drops the fields that .p
    # does not need: the target's baseline), and the least a photon bounce does: intersect,
    # sample the BSDF there, spawn the next ray.
    t_all, _ = clock(lambda: scene.ray_intersect(ray))
    ctx = mi.BSDFContext(mi.TransportMode.Importance)

    def bounce():
        si = scene.ray_intersect(ray)
        u = mi.PCG32(dr.width(ray.o))
        bs, w = si.bsdf().sample(ctx, si, u.next_float32(),
                                 mi.Point2f(u.next_float32(), u.next_float32()), si.is_valid())
        return si.p, si.spawn_ray(si.to_world(bs.wo)), w
    t_bounce, _ = clock(bounce)
    print(f"scene {a.scene}, variant {a.variant}, {dr.thread_count()} threads")
    print(f"photon tracing : {a.photons / t_trace / 1e6:6.2f} M paths/s, {n_rays / t_trace / 1e6:6.2f} M rays/s "
          f"({n_rays / a.photons:.2f} rays/path, {len(pm) / a.photons:.2f} records/path)")
    print(f"ray_intersect  : {n_rays / t_full / 1e6:6.2f} M rays/s (SurfaceInteraction, its .p evaluated)")
    print(f"  every field  : {n_rays / t_all / 1e6:6.2f} M rays/s (the whole SurfaceInteraction stored)")
    print(f"  + BSDF sample: {n_rays / t_bounce / 1e6:6.2f} M rays/s (intersect, bsdf.sample, spawn: "
          f"a bounce without records or roulette)")
    print(f"preliminary    : {n_rays / t_pre / 1e6:6.2f} M rays/s")
    print(f"ratio tracing / ray_intersect      : {t_full / t_trace:.2f}  (target >= 0.8)")
    print(f"ratio tracing / every field        : {t_all / t_trace:.2f}")
    print(f"ratio tracing / + BSDF sample      : {t_bounce / t_trace:.2f}")
    print(f"ratio tracing / preliminary        : {t_pre / t_trace:.2f}")
    if a.history:
        kernel_breakdown(lambda: trace_photons(scene, a.photons, seed=1).position)


def kernel_breakdown(fn, top=8):
    """One run of ``fn`` with Dr.Jit's kernel history on (which synchronises after every
    kernel, so the wall time is longer than above): kernels grouped by operation count
    (a bounce's kernel has the same count at every depth), and the other launch types."""
    from collections import defaultdict
    dr.sync_thread()
    dr.kernel_history()                       # clear
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        t = time.perf_counter()
        dr.eval(fn())
        dr.sync_thread()
        wall = time.perf_counter() - t
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    groups = defaultdict(lambda: [0.0, 0, 0])
    for k in hist:
        key = (f"JIT, {k.get('operation_count', 0)} ops" if k["type"] == dr.KernelType.JIT
               else str(k["type"]).split(".")[-1])
        g = groups[key]
        g[0] += k.get("execution_time", 0.0)
        g[1] += 1
        g[2] += k.get("size", 0)
    total = sum(g[0] for g in groups.values())
    print(f"kernel history: {wall * 1e3:.0f} ms wall, {total:.0f} ms in {len(hist)} launches, "
          f"{wall * 1e3 - total:.0f} ms outside kernels (tracing, launches, host reads)")
    for key, (ms, n, lanes) in sorted(groups.items(), key=lambda kv: -kv[1][0])[:top]:
        print(f"  {key:>18}: {ms:7.1f} ms in {n:4d} launches, {lanes / 1e6:7.2f} M lanes")


if __name__ == "__main__":
    main()
