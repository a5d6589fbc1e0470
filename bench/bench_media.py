"""Participating media (issues 13, 14): what media cost, and what surface-only scenes do not pay.

Run:  python bench/bench_media.py [--baseline REV] [--rounds 3] [--seconds 10]
                                  [--surface-scenes cornell-box,cornell-box-spheres]
                                  [--media-scenes fog-cornell-box,glass-of-liquid]

1. **Surface-only scenes pay nothing** (issue 13, item 4). With ``--baseline REV`` (e.g. the
   commit before media: ``b2b09ad``), one ``sppm`` iteration (250 K photon paths, 128²) of
   each surface-only scene is timed with this checkout's ``src`` and with REV's (a
   ``git worktree`` in a temporary folder), each in a child process of its own, the two
   taking turns ``--rounds`` times so that a load change hits both alike. Printed: the
   median iteration time of each, their ratio, and the kernel launches per iteration
   (Dr.Jit's kernel history): the same count and a ratio near 1 say the media code is left
   out. Without ``--baseline`` only this checkout is timed.
   The same for one ``photonmapper`` render (its maps and one camera sample per pixel).
   (``vcm`` and ``bdpt``: ``bench/bench_speed.py --baseline REV`` times their iteration
   with REV's vcm.py in the same process.)
2. **Media at equal time**: ``volpath``, ``photonmapper``, ``sppm``, ``ppm``, ``bdpt`` and
   ``vcm`` on the media scenes for ``--seconds`` each (``pmint.compare.compare``, its CSV and plots under
   ``out/bench_media/``), RMSE against the scene's volpath reference; the ratio is
   volpath's RMSE over the integrator's (above 1: it wins).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

#: The child that times one sppm iteration or one photonmapper render (maps + 1 spp);
#: argv: scene file, integrator.
CHILD = r"""
import sys, time, json
import pmint, drjit as dr, mitsuba as mi
mi.set_variant("llvm_ad_rgb")
scene = mi.load_file(sys.argv[1], res=128, integrator="path")
def once():
    if sys.argv[2] == "photonmapper":
        out = []
        for s in range(2):
            integ = mi.load_dict({"type": "photonmapper"})
            dr.sync_thread(); t = time.time()
            mi.render(scene, integrator=integ, spp=1, seed=s); dr.sync_thread()
            out.append(time.time() - t)
        return out
    integ = mi.load_dict({"type": "sppm", "photon_count": 250000, "iterations": 4})
    mi.render(scene, integrator=integ); dr.sync_thread()
    return integ.stats["iteration_times_s"]
once()                                    # compilation
dr.set_flag(dr.JitFlag.KernelHistory, True)
dr.kernel_history()
times = once()
launches = len([k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT])
print(json.dumps({"median_s": sorted(times)[len(times) // 2], "launches_per_it": launches / len(times)}))
"""


def _time_child(src: str, scene: str, integrator: str) -> dict:
    env = dict(os.environ, PYTHONPATH=src, PMINT_NO_PROGRESS="1")
    out = subprocess.run([sys.executable, "-c", CHILD, scene, integrator], env=env,
                         capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def surface_only(scenes, baseline: str, rounds: int, integrator: str = "sppm") -> None:
    what = ("one sppm iteration (250 K photon paths, 128²)" if integrator == "sppm" else
            "one photonmapper render at its defaults (maps and 1 spp, 128²)")
    print(f"\n## Surface-only scenes: {what}")
    trees = {"this checkout": os.path.join(ROOT, "src")}
    tmp = None
    if baseline:
        tmp = tempfile.mkdtemp(prefix="pmint-baseline-")
        subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", tmp, baseline],
                       check=True, capture_output=True)
        trees[baseline] = os.path.join(tmp, "src")
    try:
        print(f"| scene | {' | '.join(trees)} | ratio | kernel launches per iteration |")
        print("|---|" + "---|" * (len(trees) + 2))
        for name in scenes:
            scene = os.path.join(ROOT, "scenes", f"{name}.xml")
            res = {k: [] for k in trees}
            for _ in range(rounds):
                for k, src in trees.items():
                    res[k].append(_time_child(src, scene, integrator))
            med = {k: statistics.median(r["median_s"] for r in v) for k, v in res.items()}
            launches = {k: v[0]["launches_per_it"] for k, v in res.items()}
            keys = list(trees)
            ratio = med[keys[0]] / med[keys[1]] if len(keys) > 1 else float("nan")
            print(f"| {name} | " + " | ".join(f"{med[k] * 1e3:.0f} ms" for k in keys) +
                  f" | {ratio:.3f} | " + " / ".join(f"{launches[k]:.0f}" for k in keys) + " |")
    finally:
        if tmp is not None:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", tmp],
                           capture_output=True)


def media_equal_time(scenes, seconds: float) -> None:
    sys.path.insert(0, os.path.join(ROOT, "src"))
    import pmint  # noqa: F401
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from pmint.compare import compare
    print(f"\n## Media scenes at equal time ({seconds:g} s each, 64², RMSE against volpath's reference)")
    print("| scene | integrator | spp / iterations | RMSE | volpath RMSE / RMSE |")
    print("|---|---|---|---|---|")
    for name in scenes:
        rows = compare(name, ["volpath", "photonmapper", "sppm", "ppm", "bdpt", "vcm"], times=[seconds],
                       out_dir=os.path.join(ROOT, "out", "bench_media", name), verbose=False)
        base = next(float(r["rmse"]) for r in rows if r["integrator"] == "volpath")
        for r in rows:
            print(f"| {name} | {r['integrator']} | {r['spp']} | {float(r['rmse']):.4g} | "
                  f"{base / float(r['rmse']):.2f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="", help="git revision to compare surface-only cost with")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--surface-scenes", default="cornell-box,cornell-box-spheres")
    ap.add_argument("--media-scenes", default="fog-cornell-box,glass-of-liquid")
    ap.add_argument("--skip-media", action="store_true")
    args = ap.parse_args(argv)
    print(f"# bench_media  ({platform.node()}, {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.2f})")
    for integrator in ("sppm", "photonmapper"):
        surface_only([s for s in args.surface_scenes.split(",") if s], args.baseline, args.rounds,
                     integrator)
    if not args.skip_media:
        media_equal_time([s for s in args.media_scenes.split(",") if s], args.seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
