"""The README's equal-time table: path, bdpt, vcm, sppm and photonmapper on the bundled scenes.

    nice -n 19 .venv/bin/python tools/make_equal_time_table.py              # from the repository root
    .venv/bin/python tools/make_equal_time_table.py --seconds 20 --res 64 --scenes cornell-box,pool

Every bundled surface scene with a reference (``reference_renders/``; scenes with media are
left out: Mitsuba's ``path`` ignores media, notebooks/media.ipynb compares those against
``volpath``) is rendered
by each integrator for the same wall time with :func:`pmint.compare.compare` (kernels warmed
up first and compile time subtracted; ``path``'s and ``photonmapper``'s spp calibrated by
short timed renders, the progressive ones stopping on their ``timeout``). All of them run
on every core of the machine, so equal wall time is equal CPU time. Writes

* ``docs/equal_time.csv``: the rows of ``pmint compare`` (spp, wall time, RMSE, relMSE,
  MARE against the reference, machine, versions);
* the table between the markers ``<!-- equal-time table -->`` and
  ``<!-- end equal-time table -->`` in README.md (``--no-readme``: print it only).

Takes about (integrators x scenes) x (2 ``--seconds`` + 10 s of warm-up and calibration):
12 minutes at the defaults on 2 cores. Numbers come from one seed and one machine: the
ranking is what to read, not the third digit.
"""
from __future__ import annotations

import argparse
import csv
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- equal-time table -->", "<!-- end equal-time table -->"
INTEGRATORS = "path,bdpt,vcm,sppm,photonmapper"


def surface_scenes(mi, names, integrators) -> dict:
    """{scene: refusals} for the bundled scenes with a reference and no participating
    medium; refusals: {integrator: reason} for the pmint integrators that refuse the scene
    (e.g. ``vcm`` and ``bdpt`` take only the perspective sensor), from
    :func:`pmint.support.check_scene`."""
    import pmint
    from pmint import scenes
    from pmint.support import UnsupportedScene, check_scene
    from pmint.tracing.media import scene_media
    out = {}
    for name in names:
        if scenes.reference(name) is None:
            continue
        sc = mi.load_file(str(scenes.path(name)), res="16", integrator="path")
        if scene_media(sc):
            print(f"{name}: has participating media, left out (Mitsuba's `path` ignores "
                  "them; notebooks/media.ipynb compares against `volpath`)")
            continue
        out[name] = {}
        for n in integrators:
            if n in pmint.INTEGRATORS:
                try:
                    check_scene(sc, sc.sensors()[0], n)
                except UnsupportedScene as e:
                    out[name][n] = str(e)
    return out


def table(rows, integrators, seconds: float, res: int, refused=None) -> str:
    """Markdown: one line per scene, RMSE (relMSE) per integrator, the lowest RMSE bold."""
    by = {(r["scene"], r["integrator"]): r for r in rows}
    scene_names = list(dict.fromkeys(r["scene"] for r in rows))
    machine = rows[0]["machine"] if rows else "?"
    version = rows[0]["mitsuba_version"] if rows else "?"
    head = (f"RMSE (relMSE) against the bundled references after {seconds:g} s of wall time "
            f"each, {res} x {res}, seed 0, on {machine}, Mitsuba {version}, `llvm_ad_rgb`; "
            f"**bold**: the lowest RMSE of the line; in square brackets, what fitted "
            f"in the time (spp, or iterations for `bdpt`, `vcm`, `sppm`); refused: the "
            f"integrator refuses the scene with an error naming the feature (e.g. `vcm` and "
            f"`bdpt` take only the perspective sensor). "
            f"Regenerate with `tools/make_equal_time_table.py`.\n\n")
    lines = ["| scene | " + " | ".join(f"`{n}`" for n in integrators) + " |",
             "|---|" + "---|" * len(integrators)]
    for s in scene_names:
        cells = [by.get((s, n)) for n in integrators]
        best = min((float(c["rmse"]) for c in cells if c), default=None)
        out = []
        for n, c in zip(integrators, cells):
            if c is None:
                out.append("refused" if n in (refused or {}).get(s, {}) else "–")
                continue
            rmse, rel = float(c["rmse"]), float(c["relmse"])
            txt = f"{rmse:.4f} ({rel:.1e}) [{int(float(c['spp']))}]"
            out.append(f"**{txt}**" if rmse == best else txt)
        lines.append(f"| {s} | " + " | ".join(out) + " |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="wall time per image (default 5)")
    ap.add_argument("--res", type=int, default=64, help="width = height (default 64, the references')")
    ap.add_argument("--integrators", default=INTEGRATORS, help=f"default {INTEGRATORS}")
    ap.add_argument("--scenes", default="", help="comma-separated bundled scene names (default: all surface scenes)")
    ap.add_argument("--csv", default=str(ROOT / "docs" / "equal_time.csv"))
    ap.add_argument("--readme", default=str(ROOT / "README.md"))
    ap.add_argument("--no-readme", action="store_true", help="print the table, leave README.md alone")
    ap.add_argument("--from-csv", action="store_true",
                    help="render nothing: rebuild the table from --csv (e.g. after editing this script)")
    a = ap.parse_args(argv)
    if a.seconds <= 0:
        ap.error(f"--seconds must be positive, got {a.seconds}")
    import pmint  # noqa: F401  (LLVM set-up before mitsuba)
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from pmint import scenes
    from pmint.compare import CSV_COLUMNS, compare

    integrators = [s for s in a.integrators.split(",") if s]
    names = [s for s in a.scenes.split(",") if s] or scenes.names()
    unknown = [s for s in names if s not in scenes.names()]
    if unknown:
        ap.error(f"--scenes: not bundled scenes: {', '.join(unknown)} (bundled: {', '.join(scenes.names())})")
    refused = surface_scenes(mi, names, integrators)
    names, rows = list(refused), []
    if a.from_csv:
        with open(a.csv, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r["scene"] in refused]
        names = list(dict.fromkeys(r["scene"] for r in rows))
        budgets = {float(r["budget"]) for r in rows}
        if len(budgets) == 1:
            a.seconds = budgets.pop()
    Path(a.csv).parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name in [] if a.from_csv else names:
            for n, why in refused[name].items():
                print(f"{name}: {why}")
            todo = [n for n in integrators if n not in refused[name]]
            rows += compare(name, todo, times=[a.seconds], res=a.res,
                            out_dir=Path(tmp) / name, verbose=True)
            with open(a.csv, "w", newline="") as f:   # after every scene: a crash keeps them
                w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)
    if not a.from_csv:
        print(f"wrote {a.csv}")
    md = table(rows, integrators, a.seconds, a.res, refused)
    print(md)
    if not a.no_readme:
        readme = Path(a.readme)
        text = readme.read_text()
        if BEGIN not in text or END not in text:
            print(f"{readme}: no markers {BEGIN} ... {END}; table not written", file=sys.stderr)
            return 1
        text = re.sub(re.escape(BEGIN) + ".*?" + re.escape(END),
                      lambda _: f"{BEGIN}\n{md}{END}", text, flags=re.S)
        readme.write_text(text)
        print(f"wrote the table into {readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
