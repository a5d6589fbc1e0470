"""Benchmark of pmint.search.grid.HashGrid: build time and query throughput.

Run:  python bench/bench_grid.py [--variant llvm_ad_rgb] [--kinds surface,volume]
(Dr.Jit must load a working LLVM: set DRJIT_LIBLLVM_PATH before Python starts, or let
``_pmint_llvm`` choose one.)

Point sets of ``--n`` points: "surface", uniform on the six faces of the unit cube (how
photons lie in a closed scene; the default), and "volume", uniform in the cube. Queries come
from the same distribution, with radii giving about 50 and 200 points per query, and the
grid's recommended cell size 2 r. Each figure is the best of ``--repeats`` runs after one
warm-up run, which is printed as "first" (it includes kernel compilation). Every timed region
ends with dr.sync_thread(): dr.eval returns before an LLVM kernel has finished.

Range queries are timed twice: in random query order with ``fn`` gathering a per-point weight
by original index (the worst case), and with the queries in ``coherent_order`` and the weight
``permute``d for ``sorted_index=True`` (what a caller can arrange).

``--knn-n`` (default 1 M, 0 skips) adds issue 12's k-NN figure: ``HashGrid.knn`` k = 50 over
surface points (random and coherent query order, r_max = 1.5 r_50, in grids of cells 2 r_50, as
above and as issue 12 measured, and r_50, the cells the photonmapper builds for its k-NN)
against ``scipy.spatial.cKDTree.query(k=50, workers=2)`` on the same data (``distance_upper_bound``
= r_max, the same search), and the ratio. ``--cache-lookups`` (default 2 M, 0 skips) times the
photonmapper's final-gather lookups (``estimators.cached_radiance``: the precomputed irradiance
of Christensen 1999) on an irradiance cache built by the photonmapper's own ``build_maps`` on
``scenes/cornell-box-spheres.xml``, at the hits of cosine-distributed rays leaving cache points
(where gather rays land): as ``cached_radiance`` runs them, sorted into grid-slot order, and
in the hits' order (``cache_lookup`` directly, what the photonmapper did until 2026-12-22). Both print the per-kernel times of Dr.Jit's kernel history. ``--baseline old_grid.py`` times
an older copy of ``src/pmint/search/grid.py`` beside this tree's, interleaved in one process.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
try:  # Sets DRJIT_LIBLLVM_PATH to a working LLVM before drjit loads.
    import _pmint_llvm  # noqa: F401
except ImportError:
    pass

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402


def volume_points(rng, n):
    return rng.random((n, 3), dtype=np.float32)


def surface_points(rng, n):
    pts = rng.random((n, 3), dtype=np.float32)
    pts[np.arange(n), rng.integers(0, 3, n)] = rng.integers(0, 2, n)
    return pts


def radius_for(kind, n, per_query):
    """Radius holding about ``per_query`` points around a query away from edges."""
    if kind == "volume":  # n * 4/3 pi r^3
        return (per_query / (n * 4.0 / 3.0 * math.pi)) ** (1.0 / 3.0)
    return math.sqrt(per_query / (n / 6.0 * math.pi))  # six unit faces: n/6 * pi r^2


def timed(fn, repeats):
    """(first-call seconds, best of `repeats` later calls, its CPU seconds, last result).

    CPU seconds (all threads) are printed beside wall time because a shared machine's other
    load stretches wall time; cpu / threads is what an idle machine would take.
    """
    dr.sync_thread()
    t0 = time.perf_counter()
    out = fn()
    dr.sync_thread()
    first = time.perf_counter() - t0
    best, cpu = math.inf, math.inf
    for _ in range(repeats):
        dr.sync_thread()
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        dr.sync_thread()
        t = time.perf_counter() - t0
        if t < best:
            best, cpu = t, time.process_time() - c0
    return first, best, cpu, out


def kernel_times(fn):
    """Run ``fn`` with Dr.Jit's kernel history on: (result, [(label, lanes, ms)], wall s)."""
    dr.sync_thread()
    dr.kernel_history()  # drop older entries
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    t0 = time.perf_counter()
    try:
        out = fn()
        dr.sync_thread()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    wall = time.perf_counter() - t0
    ks = [(str(h.get("label") or h.get("hash", ""))[:48], int(h.get("size", 0)),
           float(h.get("execution_time", 0.0))) for h in dr.kernel_history()
          if h.get("type") == dr.KernelType.JIT]
    return out, ks, wall


def print_kernels(ks, top=4, indent="      "):
    total = sum(k[2] for k in ks)
    print(f"{indent}{len(ks)} kernels, {total:.1f} ms; largest:")
    for lab, size, ms in sorted(ks, key=lambda k: -k[2])[:top]:
        print(f"{indent}  {ms:8.1f} ms  {size:>9,} lanes  {lab}")


def load_grid_modules(baseline):
    """[(name, HashGrid class)]: this tree's grid, and a baseline copy of grid.py if given."""
    from pmint.search.grid import HashGrid
    out = [("current", HashGrid)]
    if baseline:
        import importlib.util
        spec = importlib.util.spec_from_file_location("baseline_grid", baseline)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        out.insert(0, ("baseline", mod.HashGrid))
    return out


def bench_knn(n, nq, repeats, grids, k=50, cells=(2.0, 1.0)):
    """Issue 12, item 3: HashGrid.knn against scipy's cKDTree on the same surface points.

    Two grids per class: cells of 2 r_50 (the setting of issue 12's figures) and of r_50,
    the cells the photonmapper builds for its k-NN (``r_typ``, the k-NN distance at the
    mean photon density; its first search stops at 1.5 r_typ, as r_max here). With several
    grid classes (``--baseline``) the timed runs interleave them (best of ``repeats``
    rounds), so that machine load hits them alike."""
    rng = np.random.default_rng(12)
    P = surface_points(rng, n)
    Q = surface_points(rng, nq)
    r = radius_for("surface", n, k)
    pos = mi.Point3f(*(mi.Float(c) for c in P.T))
    q = mi.Point3f(*(mi.Float(c) for c in Q.T))
    dr.eval(pos, q)
    print(f"[knn k={k}: {n:,} surface points, {nq:,} queries, r_max = 1.5 r_{k} = {1.5 * r:.4g}; "
          f"cells of {' and '.join(f'{c:g} r_{k}' for c in cells)} (2: issue 12's setting, "
          f"1: the photonmapper's)]")
    cases = []
    for gname, cls in grids:
        for cf in cells:
            g = cls(pos, cf * r)
            perm = g.coherent_order(q)
            qc = dr.gather(mi.Point3f, q, perm)
            dr.eval(qc)
            for order, qq in (("random", q), ("coherent", qc)):
                def f(g=g, qq=qq):
                    rk, c = g.knn(qq, k, 1.5 * r)
                    dr.eval(rk, c)
                    return rk
                cases.append(((gname, cf), order, f))
    best = {}
    for _, _, f in cases:  # warm-up (compilation)
        f()
    for _ in range(max(repeats, 1)):
        for key, order, f in cases:
            _, t, c, _ = timed(f, 1)
            if t < best.get((key, order), (math.inf,))[0]:
                best[(key, order)] = (t, c)
    rk_random = {}
    for key, order, f in cases:
        t, c = best[(key, order)]
        rk, ks, _ = kernel_times(f)
        if order == "random":
            rk_random[key] = rk.numpy()
        print(f"  HashGrid.knn [{key[0]:8s}] cell {key[1]:g} r_{k} {order:8s} best {t:6.3f} s "
              f"(cpu {c:6.3f} s) = {nq / t / 1e6:5.2f} M queries/s")
        print_kernels(ks)
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        print("  scipy not installed: no cKDTree comparison (pip install scipy)")
        return
    tree = cKDTree(P.astype(np.float64))
    Q64 = Q.astype(np.float64)
    tk = math.inf
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        d, _ = tree.query(Q64, k=k, distance_upper_bound=1.5 * r, workers=2)
        tk = min(tk, time.perf_counter() - t0)
    dk = d[:, -1]
    ok = np.isfinite(dk)
    print(f"  cKDTree.query(k={k}, workers=2)  best {tk:6.3f} s = {nq / tk / 1e6:5.2f} M queries/s")
    for key in dict.fromkeys(key for key, _, _ in cases):
        err = np.abs(rk_random[key][ok] - dk[ok]) / dk[ok]
        print(f"  ratio HashGrid [{key[0]}] cell {key[1]:g} r_{k} / cKDTree: random "
              f"{tk / best[(key, 'random')][0]:5.2f}x, coherent "
              f"{tk / best[(key, 'coherent')][0]:5.2f}x  (max rel. diff of r_k "
              f"{err.max():.1e} over {ok.sum():,} queries)")


def _without_words(cls):
    """``cls`` (a HashGrid class, maybe a baseline's that predates ``range_query(word=True)``)
    taking ``word=True`` as a query whose points carry no word: ``fn`` gets ``w`` None."""
    class Grid(cls):
        def range_query(self, p, radius, fn, init, active=None, word=False, **kw):
            if not word:
                return super().range_query(p, radius, fn, init, active, **kw)
            return super().range_query(p, radius, lambda j, d2, m, x: fn(j, d2, m, x, None),
                                       init, active, position=True, **kw)
    return Grid


def bench_cache(n_lookups, repeats, scene_file, grids):
    """The photonmapper's final-gather lookups (precomputed irradiance), standalone."""
    import dataclasses
    from pmint.estimators import CACHE_NORMAL_BITS, cache_lookup, cached_radiance
    from pmint.tracing.records import oct_decode
    scene = mi.load_file(scene_file)
    pm = mi.load_dict({"type": "photonmapper"})
    t0 = time.perf_counter()
    maps = pm.build_maps(scene, 0)
    dr.sync_thread()
    cache = maps["irradiance_cache"]
    m = len(cache)
    print(f"[irradiance cache: {os.path.basename(scene_file)}, photonmapper defaults "
          f"({pm.stats['global_photons_stored']:,} global photons, maps in "
          f"{time.perf_counter() - t0:.2f} s): {m:,} cache points, radius {cache.radius:.4g}, "
          f"cell {cache.grid.cell_size:.4g}]")
    # Gather-ray hits: cosine rays from random cache points (both sides of the surface).
    rng = np.random.default_rng(5)
    pick = mi.UInt32(rng.integers(0, m, n_lookups).astype(np.uint32))
    o = dr.gather(mi.Point3f, cache.points(), pick)
    nrm = mi.Normal3f(oct_decode(dr.gather(mi.UInt32, cache.normal_codes(), pick),
                                 CACHE_NORMAL_BITS))
    s = mi.Point2f(mi.Float(rng.random(n_lookups, dtype=np.float32)),
                   mi.Float(rng.random(n_lookups, dtype=np.float32)))
    d = mi.Frame3f(nrm).to_world(mi.warp.square_to_cosine_hemisphere(s))
    si = scene.ray_intersect(mi.Ray3f(o + 1e-4 * nrm, d))
    valid = si.is_valid()
    dr.eval(si, valid)
    nv = dr.count(valid)[0]
    cases = []

    def f_pm():
        L, found = cached_radiance(cache, si, si.bsdf(), valid)
        dr.eval(L, found)
        return found
    cases.append(("photonmapper's: slot order", f_pm))

    def f_hit_order():
        # What cached_radiance did until 2026-12-22: the lookups in the order of the hits.
        n_view = dr.mulsign(si.n, dr.dot(si.n, si.to_world(si.wi)))
        E, w = cache_lookup(cache, si.p, n_view, valid)
        albedo = si.bsdf().eval_diffuse_reflectance(si, valid)
        found = valid & (w > 0)
        L = dr.select(found, albedo * dr.inv_pi * E / dr.maximum(w, 1.0), 0.0)
        dr.eval(L, found)
        return found
    cases.append(("hit order", f_hit_order))
    for gname, cls in grids[:-1]:
        # A baseline grid class over the same cache (indexed: fn gets original indices,
        # which are the cache arrays' order).
        # (unpacked, and its queries' `word` spelled out: a baseline grid.py may not know
        # HashGrid.pack)
        c2 = dataclasses.replace(cache, position=cache.points(), normal_code=cache.normal_codes(),
                                 packed=False, grid=_without_words(cls)(cache.points(),
                                                                        cache.radius))

        def f(c2=c2):
            L, found = cached_radiance(c2, si, si.bsdf(), valid)
            dr.eval(L, found)
            return found
        cases.append((gname + " grid, slot order", f))
    best = {}
    for _, f in cases:
        f()
    for _ in range(max(repeats, 1)):
        for gname, f in cases:
            _, t, c, _ = timed(f, 1)
            if t < best.get(gname, (math.inf,))[0]:
                best[gname] = (t, c)
    for gname, f in cases:
        t, c = best[gname]
        found, ks, _ = kernel_times(f)
        print(f"  cached_radiance [{gname}] best {t:6.3f} s (cpu {c:6.3f} s) = "
              f"{n_lookups / t / 1e6:5.2f} M lookups/s  ({nv:,} hits, "
              f"{dr.count(found)[0] / max(nv, 1):.1%} found a cache point)")
        print_kernels(ks)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--n", type=int, default=4_000_000, help="stored points")
    ap.add_argument("--queries", type=int, default=250_000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--kinds", default="surface",
                    help="comma list of surface, volume ('' skips the range/knn sweep)")
    ap.add_argument("--knn-n", type=int, default=1_000_000,
                    help="points of the k=50 comparison with scipy (0 skips it)")
    ap.add_argument("--knn-queries", type=int, default=250_000)
    ap.add_argument("--cache-lookups", type=int, default=2_000_000,
                    help="final-gather cache lookups timed (0 skips them)")
    ap.add_argument("--baseline", default=None,
                    help="a copy of an older grid.py to time beside this tree's (same process)")
    ap.add_argument("--cache-scene", default=os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "..", "scenes", "cornell-box-spheres.xml"))
    args = ap.parse_args()

    mi.set_variant(args.variant)
    from pmint.search.grid import HashGrid

    llvm = dr.detail.llvm_version() if "llvm" in args.variant else "-"
    print(f"variant {args.variant}, drjit {dr.__version__}, LLVM {llvm}, "
          f"{dr.thread_count()} threads, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; "
          f"n = {args.n:,} points, {args.queries:,} queries")
    grids = load_grid_modules(args.baseline)
    if args.knn_n > 0:
        bench_knn(args.knn_n, args.knn_queries, args.repeats, grids)
    if args.cache_lookups > 0:
        import pmint  # noqa: F401  (registers the integrators)
        bench_cache(args.cache_lookups, args.repeats, args.cache_scene, grids)
    nq = args.queries
    rng = np.random.default_rng(7)
    for kind in filter(None, args.kinds.split(",")):
        gen = volume_points if kind == "volume" else surface_points
        P = gen(rng, args.n)
        pos = mi.Point3f(*(mi.Float(c) for c in P.T))
        w = mi.Float(rng.random(args.n, dtype=np.float32))
        q = mi.Point3f(*(mi.Float(c) for c in gen(rng, nq).T))
        dr.eval(pos, w, q)
        del P
        for per_query in (50, 200):
            r = radius_for(kind, args.n, per_query)
            head = f"[{kind}, ~{per_query} points/query, r = {r:.4g}, cell = 2 r]"

            def build():
                g = HashGrid(pos, 2.0 * r)
                dr.eval(g.order, g.cell_offsets)
                return g

            f, t, c, g = timed(build, args.repeats)
            print(f"{head}\n  build       first {f:6.3f} s  best {t:6.3f} s (cpu {c:6.3f} s) "
                  f"= {t / (args.n / 1e6):.3f} s per M points")

            def rq_random():
                acc, cnt = g.range_query(q, r, lambda j, d2, m: dr.gather(mi.Float, w, j, m),
                                         mi.Float(0.0))
                dr.eval(acc, cnt)
                return cnt

            f, t, c, cnt = timed(rq_random, args.repeats)
            mean = dr.mean(mi.Float(cnt))[0]
            print(f"  range_query first {f:6.3f} s  best {t:6.3f} s (cpu {c:6.3f} s) = "
                  f"{nq / t / 1e6:5.2f} M queries/s  (random order; mean {mean:.1f} found)")

            perm = g.coherent_order(q)
            qc = dr.gather(mi.Point3f, q, perm)
            ws = g.permute(w)
            dr.eval(qc, ws)

            def rq_coherent():
                acc, cnt = g.range_query(qc, r, lambda j, d2, m: dr.gather(mi.Float, ws, j, m),
                                         mi.Float(0.0), sorted_index=True)
                dr.eval(acc, cnt)
                return cnt

            f, t, c, _ = timed(rq_coherent, args.repeats)
            print(f"  range_query first {f:6.3f} s  best {t:6.3f} s (cpu {c:6.3f} s) = "
                  f"{nq / t / 1e6:5.2f} M queries/s  (coherent order, sorted_index)")

            def knn():
                rk, c = g.knn(q, per_query, 1.5 * r)
                dr.eval(rk, c)
                return c

            f, t, c, _ = timed(knn, args.repeats)
            print(f"  knn k={per_query:<4d}  first {f:6.3f} s  best {t:6.3f} s (cpu {c:6.3f} s) = "
                  f"{nq / t / 1e6:5.2f} M queries/s  (r_max = 1.5 r, random order)")
            del g


if __name__ == "__main__":
    main()
