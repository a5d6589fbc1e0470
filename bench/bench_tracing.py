"""Photon tracing speed against Mitsuba's own ray casting, in the same process.

Prints photon paths/s and rays/s of pmint's tracer, the rate of
``scene.ray_intersect`` (its ``.p`` evaluated: Dr.Jit leaves out the fields nothing reads; the
target's baseline), of the same with every field stored, of a bare bounce (intersection, BSDF
sample, next ray), and of ``ray_intersect_preliminary`` on as many random rays, and the
ratios (each measurement once per turn, the ratios the median over the turns: this machine's
speed changes by tens of percent within minutes). Target (developers' brief): photon tracing
at >= 80 % of Mitsuba's ray_intersect rate. ``--ablate`` adds the pass with its records
encoded but not stored, and without records, to show what the records cost.

    .venv/bin/python bench/bench_tracing.py [--photons 2000000] [--scene cornell-box]
                                            [--repeats 5] [--history] [--ablate]
"""
import argparse
import logging
import pathlib
import statistics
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
    ap.add_argument("--repeats", type=int, default=5,
                    help="turns: every measurement once per turn (ratios: median over turns)")
    ap.add_argument("--history", action="store_true",
                    help="also print where a pass's time goes (Dr.Jit's kernel history)")
    ap.add_argument("--ablate", action="store_true",
                    help="also time the pass with its records encoded but not stored, and "
                         "with no records at all (patches pmint.tracing.photons._bounce)")
    a = ap.parse_args()
    mi.set_variant(a.variant)
    from pmint.tracing import photons
    from pmint.tracing.photons import trace_photons

    scene = mi.load_file(str(ROOT / "scenes" / f"{a.scene}.xml"), res="16", integrator="path")
    # Warm-up (kernel compilation is not what we measure).
    trace_photons(scene, 10_000, seed=99)
    pm = trace_photons(scene, a.photons, seed=1)
    n_rays, n_rec = pm.n_rays, len(pm)
    del pm
    ray = random_rays(scene, n_rays)
    scene.ray_intersect(random_rays(scene, 1000))
    ctx = mi.BSDFContext(mi.TransportMode.Importance)

    def bounce():
        # The least a photon bounce does: intersect, sample the BSDF there, spawn the next ray.
        si = scene.ray_intersect(ray)
        u = mi.PCG32(dr.width(ray.o))
        bs, w = si.bsdf().sample(ctx, si, u.next_float32(),
                                 mi.Point2f(u.next_float32(), u.next_float32()), si.is_valid())
        return si.p, si.spawn_ray(si.to_world(bs.wo)), w

    bounce_of = photons._bounce

    def ablated(encode: bool):
        """The pass with its bounce's records kept nowhere (``encode``: still computed)."""
        def fn(k, state, rng, active):
            b = bounce_of(k, state, rng, active)
            if not encode:
                b.rec = [dr.zeros(type(x), dr.width(b.keep)) for x in b.rec]
            b.keep = dr.zeros(mi.Bool, dr.width(b.keep))
            return b
        return fn

    def tracing(bounce_fn=None):
        def fn():
            photons._bounce = bounce_fn or bounce_of
            quiet = logging.getLogger("pmint").level
            if bounce_fn is not None:   # (its pass stores nothing, which pmint warns about)
                logging.getLogger("pmint").setLevel(logging.ERROR)
            try:
                return trace_photons(scene, a.photons, seed=1).position
            finally:
                photons._bounce = bounce_of
                logging.getLogger("pmint").setLevel(quiet)
        return fn

    # Each casts n_rays rays (the ablated passes too: the same paths).
    cases = {"tracing": tracing(),
             "ray_intersect": lambda: scene.ray_intersect(ray).p,
             # Every field stored (above, Dr.Jit drops the fields that .p does not need: the
             # target's baseline), a bare bounce, and the preliminary intersection.
             "every field": lambda: scene.ray_intersect(ray),
             "+ BSDF sample": bounce,
             "preliminary": lambda: scene.ray_intersect_preliminary(ray).t}
    if a.ablate:
        cases["not stored"] = tracing(ablated(True))
        cases["no records"] = tracing(ablated(False))
    for fn in cases.values():
        clock(fn, 1)
    # In turns, so that the machine's changing load hits every measurement alike.
    times = {name: [] for name in cases}
    for _ in range(max(a.repeats, 1)):
        for name, fn in cases.items():
            times[name].append(clock(fn, 1)[0])
    med = {name: statistics.median(t) for name, t in times.items()}
    ratio = lambda name: statistics.median(b / t for t, b in zip(times["tracing"], times[name]))
    print(f"scene {a.scene}, variant {a.variant}, {dr.thread_count()} threads, "
          f"median of {a.repeats} turns")
    t_trace = med["tracing"]
    print(f"photon tracing : {a.photons / t_trace / 1e6:6.2f} M paths/s, {n_rays / t_trace / 1e6:6.2f} M rays/s "
          f"({n_rays / a.photons:.2f} rays/path, {n_rec / a.photons:.2f} records/path)")
    what = {"ray_intersect": "(SurfaceInteraction, its .p evaluated)",
            "every field": "(the whole SurfaceInteraction stored)",
            "+ BSDF sample": "(intersect, bsdf.sample, spawn: a bounce without records or roulette)",
            "preliminary": "",
            "not stored": "(photon tracing, its records encoded but not stored)",
            "no records": "(photon tracing without records)"}
    for name in cases:
        if name != "tracing":
            print(f"{name:15s}: {n_rays / med[name] / 1e6:6.2f} M rays/s {what[name]}".rstrip())
    for name in cases:
        if name != "tracing":
            tgt = "  (target >= 0.8)" if name == "ray_intersect" else ""
            print(f"ratio tracing / {name:18s}: {ratio(name):.2f}{tgt}")
    if a.history:
        kernel_breakdown(tracing())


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
