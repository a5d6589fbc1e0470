"""Does the quantisation of photon records change results? (issue 16)

Renders photonmapper and sppm on reference scenes at the references' 64 x 64 with fixed
seeds and photon counts, and saves the images (``--save DIR``); run it once before a change
to the records and once after, then ``--compare BEFORE AFTER`` prints, per scene and
integrator, the RMSE against reference_renders/ and the Cornell box's wall means for both,
and the seed-to-seed noise (RMSE between two seeds of BEFORE) that a difference must be
measured against. The photon paths are the same before and after (quantisation draws no
random numbers), so AFTER - BEFORE is the quantisation's effect alone.

    .venv/bin/python bench/bench_records.py --save out/records_before
    .venv/bin/python bench/bench_records.py --save out/records_after
    .venv/bin/python bench/bench_records.py --compare out/records_before out/records_after
"""
import argparse
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENES = ("cornell-box-spheres", "caustic-area")
CONFIGS = {
    "photonmapper": ({"type": "photonmapper", "global_photons": 100_000,
                      "caustic_photons": 100_000, "direct_samples": 4, "glossy_samples": 16}, 4),
    "sppm": ({"type": "sppm", "photon_count": 100_000}, 16),
}
SEEDS = (1, 2)


def save(out: pathlib.Path):
    import pmint  # noqa: F401
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    out.mkdir(parents=True, exist_ok=True)
    for scene_name in SCENES:
        scene = mi.load_file(str(ROOT / "scenes" / f"{scene_name}.xml"), res="64")
        for name, (props, spp) in CONFIGS.items():
            for seed in SEEDS:
                img = np.array(mi.render(scene, integrator=mi.load_dict(props), spp=spp, seed=seed))
                np.save(out / f"{scene_name}.{name}.{seed}.npy", img)
                print(scene_name, name, seed, float(img.mean()), flush=True)


def compare(before: pathlib.Path, after: pathlib.Path):
    import pmint  # noqa: F401
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from pmint import metrics
    sys.path.insert(0, str(ROOT / "tests"))
    from render_utils import cornell_regions
    print(f"{'scene':>20} {'integrator':>12} {'RMSE before':>12} {'RMSE after':>11} "
          f"{'RMSE(after-before)':>19} {'RMSE(seed1-seed2)':>18}  wall means before -> after")
    for scene_name in SCENES:
        ref, _, _ = metrics.load_reference(scene_name)
        regions = None
        if scene_name.startswith("cornell"):
            regions = cornell_regions(mi.load_file(str(ROOT / "scenes" / f"{scene_name}.xml"),
                                                   res="64"))
        for name in CONFIGS:
            b = [np.load(before / f"{scene_name}.{name}.{s}.npy") for s in SEEDS]
            a = [np.load(after / f"{scene_name}.{name}.{s}.npy") for s in SEEDS]
            rm = lambda x, y: float(np.sqrt(np.mean((x - y) ** 2)))
            walls = ""
            if regions is not None:
                walls = " ".join(f"{k} {b[0][m].mean():.4f}->{a[0][m].mean():.4f}"
                                 for k, m in regions.items() if m.any())
            print(f"{scene_name:>20} {name:>12} {rm(b[0], ref):>12.5f} {rm(a[0], ref):>11.5f} "
                  f"{rm(a[0], b[0]):>19.6f} {rm(b[0], b[1]):>18.5f}  {walls}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--save", type=pathlib.Path)
    ap.add_argument("--compare", type=pathlib.Path, nargs=2)
    a = ap.parse_args()
    if a.save:
        save(a.save)
    if a.compare:
        compare(*a.compare)
