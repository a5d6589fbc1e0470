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


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--n", type=int, default=4_000_000, help="stored points")
    ap.add_argument("--queries", type=int, default=250_000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--kinds", default="surface", help="comma list of surface, volume")
    args = ap.parse_args()

    mi.set_variant(args.variant)
    from pmint.search.grid import HashGrid

    llvm = dr.detail.llvm_version() if "llvm" in args.variant else "-"
    print(f"variant {args.variant}, drjit {dr.__version__}, LLVM {llvm}, "
          f"{dr.thread_count()} threads, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; "
          f"n = {args.n:,} points, {args.queries:,} queries")
    nq = args.queries
    rng = np.random.default_rng(7)
    for kind in args.kinds.split(","):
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
