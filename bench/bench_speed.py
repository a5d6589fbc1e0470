"""Speed of one ``vcm`` / ``bdpt`` iteration against Mitsuba's ``path`` at 1 spp (issue #12).

Run:  python bench/bench_speed.py [--res 256] [--max-depth 10] [--repeats 7]
                                  [--scenes cornell-box,cornell-box-spheres,pool]
                                  [--integrators vcm,bdpt,ptracer,lt,pt,sppm] [--kernels 6]
                                  [--baseline REV] [--variant llvm_ad_rgb]

``--baseline REV`` also times ``src/pmint/integrators/vcm.py`` as it was at git revision REV
(registered as ``vcm@REV``, ``bdpt@REV``), in the same process and taking turns: a
before/after comparison under the same load.

For each scene, in this one process: Mitsuba's C++ ``path`` at 1 spp and one iteration of
each pmint integrator, all at the same resolution and max_depth. Each is rendered twice
untimed first (kernel compilation), then ``--repeats`` times with the integrators taking
turns (a change of the machine's load hits them alike); the median wall time of a
``mi.render(spp=1)`` and of the iteration inside it (pmint's ``stats``: without the
render's set-up and development) are reported, and the medians of the per-turn ratios to
path's render: of the iteration, of the whole render and of the render's CPU (process) time,
the figure least sensitive to other processes on the machine. The targets of issue #12
(vcm <= 3x path, bdpt <= 2.5x path) are for the iteration. ``ptracer`` in
``--integrators`` (the default) times Mitsuba's ``ptracer`` at 1 sample per pixel too and
prints vcm's and bdpt's iteration over path + ptracer, Mitsuba's own kernels for bdpt's two
kinds of sub-path: a light path per pixel with a camera connection per vertex (bdpt's light
pass without storing its vertices), an eye path per pixel with next event estimation (bdpt's
eye pass without its connections). ``lt`` and ``pt`` in ``--integrators`` time pmint's own
one-sided modes of vcm (``mode="lt"``: light paths with their camera connections, no vertex
stored; ``mode="pt"``: eye paths with next events, no connections) and print bdpt's and vcm's
iteration over their sum: what the vertex records, the connections and merging add to
pmint's two kinds of sub-path. ``--integrators ...,sppm``
times one sppm iteration of 250 K photon paths too, against issue #12's target for it:
at most 2 x path's render plus the time of tracing the 250 K photon paths alone (timed in
the same turns); its summary ratio is scaled so that 2 is the target, like the others.
``--layouts`` also times each pmint integrator with the grid's other layout of its points
(``search.grid.PACKED_POINTS`` flipped: 16-byte packets or float arrays, chosen by the CPU),
as ``name[packets]`` / ``name[arrays]`` in the same turns: the measurement behind that choice,
to repeat on another machine (the images are the same bit for bit).

Then the per-kernel breakdown of one more render of each, from Dr.Jit's kernel history:
the largest kernels (time in ms, lanes, IR operations) and the rest summed, so the reader
sees where an iteration's time goes. The machine's load average is printed: under load,
read the ratios (measured interleaved), not the absolute times.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
try:  # Sets DRJIT_LIBLLVM_PATH to a working LLVM before drjit loads.
    import _pmint_llvm  # noqa: F401
except ImportError:
    pass

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
TARGETS = {"vcm": 3.0, "bdpt": 2.5}
#: pmint's one-sided modes of vcm, timed as floors of bdpt's two passes (no target).
FLOORS = {"lt": "lt", "pt": "pt"}
#: sppm's target (issue #12, item 2): one iteration of SPPM_PHOTONS photon paths within
#: 2 x path's 1-spp render plus the time of tracing those photons alone.
SPPM_PHOTONS = 250_000
SPPM_TARGET = 2.0


def load_avg() -> str:
    try:
        return "load average %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        return "load average unknown"


def timed_render(mi, dr, scene, integ, seed):
    """(wall, CPU, iteration) seconds of one render at 1 spp / one iteration; the last is
    the iteration alone for pmint's integrators (their ``stats``: without the render's
    set-up and development), the render's wall time for Mitsuba's."""
    dr.sync_thread()
    t, c = time.perf_counter(), time.process_time()
    mi.render(scene, integrator=integ, spp=1, seed=seed)
    dr.sync_thread()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    stats = getattr(integ, "stats", None)
    return wall, cpu, stats["iteration_times_s"][-1] if stats else wall


def breakdown(mi, dr, scene, integ, top):
    """(total ms of kernels, launches, [(ms, lanes, ops)] of the ``top`` largest)."""
    dr.kernel_history()                       # clear
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        mi.render(scene, integrator=integ, spp=1, seed=99)
        dr.sync_thread()
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [k for k in hist if k["type"] == dr.KernelType.JIT]
    other = [k for k in hist if k["type"] != dr.KernelType.JIT]
    rows = sorted(((k["execution_time"], k["size"], k.get("operation_count", 0),
                    k.get("cache_hit", True)) for k in jit), reverse=True)
    total = sum(r[0] for r in rows) + sum(k.get("execution_time", 0.0) for k in other)
    return total, len(hist), rows[:top], sum(r[0] for r in rows[top:]), \
        sum(k.get("execution_time", 0.0) for k in other), sum(not r[3] for r in rows)


def register_baseline(mi, rev: str) -> list[str]:
    """vcm.py at git revision ``rev`` as the plugins ``vcm@rev`` and ``bdpt@rev``."""
    import subprocess
    import types
    src = subprocess.run(["git", "-C", ROOT, "show", f"{rev}:src/pmint/integrators/vcm.py"],
                         check=True, capture_output=True, text=True).stdout
    # Its relative imports, made absolute (it is not loaded as a package module).
    src = src.replace("from . import", "from pmint.integrators import") \
        .replace("from ..", "from pmint.").replace("from .", "from pmint.integrators.")
    mod = types.ModuleType(f"vcm_at_{rev}")
    exec(compile(src, f"vcm.py@{rev}", "exec"), mod.__dict__)
    names = []
    for base in (mod.VCM, mod.BDPT):
        name = f"{base.NAME}@{rev}"
        mi.register_integrator(name, lambda props, base=base: base(props))
        names.append(name)
    return names


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--max-depth", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--scenes", default="cornell-box,cornell-box-spheres,pool")
    ap.add_argument("--integrators", default="vcm,bdpt,ptracer")
    ap.add_argument("--kernels", type=int, default=6, help="largest kernels listed (0: none)")
    ap.add_argument("--baseline", default="", help="git revision of vcm.py to time as well")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--layouts", action="store_true",
                    help="also time pmint's integrators with the grid's other point layout")
    args = ap.parse_args()
    import pmint  # noqa: F401
    import mitsuba as mi
    import drjit as dr
    mi.set_variant(args.variant)
    import pmint.search.grid as grid_module
    own = grid_module.PACKED_POINTS
    other = "arrays" if own else "packets"
    base = lambda n: n.split("[")[0]  # noqa: E731

    def layout(n):
        """Set the grid layout ``n`` renders with (``--layouts``)."""
        grid_module.PACKED_POINTS = (not own) if n.endswith(f"[{other}]") else own
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from render_utils import load_scene
    from pmint.machine import machine_line
    print(f"pmint bench_speed on {machine_line()}, {platform.python_version()}, {args.variant}, "
          f"{args.res}x{args.res}, max_depth {args.max_depth}, median of {args.repeats}; "
          f"{load_avg()}")
    names = ["path"] + (register_baseline(mi, args.baseline) if args.baseline else []) + \
        [n for n in args.integrators.split(",") if n]
    if args.layouts:
        names += [f"{n}[{other}]" for n in names if n in ("vcm", "bdpt", "sppm", "ppm")]
    print(f"grid layout: {'packets' if own else 'arrays'}"
          + (f" (and {other}, --layouts)" if args.layouts else ""))
    summary = []
    for name in args.scenes.split(","):
        scene = load_scene(name, res=args.res, max_depth=str(args.max_depth))
        integ = {n: mi.load_dict({"type": "vcm" if base(n) in FLOORS else base(n),
                                  "max_depth": args.max_depth,
                                  **({"photon_count": SPPM_PHOTONS} if base(n) == "sppm"
                                     else {}),
                                  **({"mode": FLOORS[base(n)]} if base(n) in FLOORS else {})})
                 for n in names}
        trace = []   # sppm: its photon pass alone, timed in the same turns

        def timed_trace(seed):
            from pmint.tracing.photons import trace_photons
            dr.sync_thread()
            t = time.perf_counter()
            dr.eval(trace_photons(scene, SPPM_PHOTONS, seed=seed,
                                  max_depth=args.max_depth).position)
            dr.sync_thread()
            return time.perf_counter() - t
        for n in names:                                     # compile
            layout(n)
            for s in range(2):
                timed_render(mi, dr, scene, integ[n], 1000 + s)
        layout("")
        if "sppm" in names:
            timed_trace(999)
        times = {n: [] for n in names}
        cpu = {n: [] for n in names}
        iters = {n: [] for n in names}
        for rep in range(args.repeats):
            for n in names:
                layout(n)
                w, c, i = timed_render(mi, dr, scene, integ[n], rep)
                times[n].append(w)
                cpu[n].append(c)
                iters[n].append(i)
            layout("")
            if "sppm" in names:
                trace.append(timed_trace(rep))
        # Ratios per repeat (the integrators took turns), then their median.
        rel = lambda x, n: statistics.median(a / b for a, b in zip(x[n], x["path"]))
        print(f"\n== {name}  ({load_avg()})")
        print(f"  {'':10s} {'iter ms':>8s} {'[min-max]':>16s} {'iter/path':>10s} "
              f"{'render/path':>12s} {'CPU/path':>9s}")
        for n in names:
            target = None if base(n) in FLOORS else TARGETS.get(getattr(integ[n], "NAME", n))
            tgt = f"  (target <= {target:g}x)" if target else ""
            spread = f"[{min(iters[n]) * 1e3:.1f}-{max(iters[n]) * 1e3:.1f}]"
            r_it, r_w, r_c = rel(iters, n), rel(times, n), rel(cpu, n)
            print(f"  {n:10s} {statistics.median(iters[n]) * 1e3:8.1f} {spread:>16s} "
                  f"{r_it:9.2f}x {r_w:11.2f}x {r_c:8.2f}x{tgt}")
            if base(n) == "sppm" and "sppm" in names:
                # Per turn: the iteration over 2 x path's render plus the photons' tracing.
                r_it = statistics.median(i / (SPPM_TARGET * p + t) * SPPM_TARGET for i, p, t
                                         in zip(iters[n], iters["path"], trace))
                target = SPPM_TARGET
                print(f"  {'':10s} photon tracing alone ({SPPM_PHOTONS} paths) "
                      f"{statistics.median(trace) * 1e3:.1f} ms; iteration / (2 x path + "
                      f"tracing) = {r_it / SPPM_TARGET:.2f}  (target <= 1)")
            if n != "path":
                summary.append((name, n, r_it, r_w, r_c, target))
            if n in ("vcm", "bdpt") and "ptracer" in names:
                # Mitsuba's own kernels for bdpt's two passes: ptracer (a light path per
                # pixel, a camera connection per vertex) plus path (an eye path per pixel,
                # next event estimation per vertex), timed in the same turns.
                # (Mitsuba's "iteration" is its whole render: the render ratio is the like
                # for like one.)
                over = lambda x: statistics.median(  # noqa: E731
                    i / (p + q) for i, p, q in zip(x[n], x["path"], x["ptracer"]))
                print(f"  {'':10s} over path + ptracer: iteration {over(iters):.2f}, "
                      f"render {over(times):.2f}")
            if n in ("vcm", "bdpt") and "lt" in names and "pt" in names:
                # pmint's own one-sided passes (same turns): what records, connections (and
                # merging) add to them.
                own = statistics.median(i / (a + b) for i, a, b in
                                        zip(iters[n], iters["lt"], iters["pt"]))
                print(f"  {'':10s} over pmint's lt + pt: iteration {own:.2f}")
        if args.kernels:
            for n in names:
                layout(n)
                total, launches, rows, rest, non_jit, compiled = breakdown(
                    mi, dr, scene, integ[n], args.kernels)
                print(f"  -- {n}: {launches} launches, kernels {total:.1f} ms"
                      + (f" ({compiled} compiled!)" if compiled else ""))
                for ms, size, ops, _ in rows:
                    print(f"       {ms:8.2f} ms  {size:9d} lanes  {ops:6d} ops")
                print(f"       {rest:8.2f} ms  the other JIT kernels; {non_jit:.2f} ms non-JIT")
            layout("")
    print(f"\n== ratios to path at 1 spp: iteration, whole render, render CPU ({load_avg()})")
    for name, n, r_it, r_w, r_c, target in summary:
        ok = "" if target is None else "  ok" if r_it <= target else "  over target"
        note = "  (sppm: iteration x 2 / (2 x path + photon tracing))" if base(n) == "sppm" \
            else ""
        print(f"  {name:22s} {n:10s} {r_it:5.2f}x {r_w:5.2f}x {r_c:5.2f}x{ok}{note}")


if __name__ == "__main__":
    main()
