"""The README's volumetric-caustic picture: volpath, photonmapper and sppm at equal wall time, side by side.

    nice -n 19 .venv/bin/python tools/make_media_picture.py                  # from the repository root
    nice -n 19 .venv/bin/python tools/make_media_picture.py --seconds 60 --res 128 --out docs/images/volumetric-caustic.png

Renders ``scenes/volumetric-caustic.xml`` with Mitsuba's ``volpath`` and pmint's
``photonmapper`` and ``sppm`` (``--integrators``) for the same wall time each, with
:mod:`pmint.compare`'s renderer (kernels warmed up first and their compile time subtracted;
volpath's and photonmapper's spp calibrated by short timed renders, sppm stopping on its
``timeout``), tonemaps them alike (exposure, sRGB, clipped) and writes them side by side
with labels. Prints what each render did (spp or iterations, seconds, mean of the cone below
the sphere and of the floor caustic) for the caption. Takes about 3 x ``--seconds`` plus a
few minutes of kernel compilation and calibration.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

#: Regions (x0, x1, y0, y1) in pixels at 128 x 128, as notebooks/media.ipynb defines them.
REGIONS128 = {"cone": (60, 68, 78, 100), "floor": (56, 72, 112, 122)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="wall time per image (default 60)")
    ap.add_argument("--integrators", default="volpath,photonmapper,sppm",
                    help="comma-separated plugins, one panel each (default volpath,photonmapper,sppm)")
    ap.add_argument("--res", type=int, default=128, help="width = height (default 128)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--exposure", type=float, default=4.0,
                    help="linear scale before sRGB (default 4: the fog is dark)")
    ap.add_argument("--scale", type=int, default=0,
                    help="nearest-neighbour upscaling of the pixels (default: to about 256 wide)")
    ap.add_argument("--out", default=str(ROOT / "docs/images/volumetric-caustic.png"))
    a = ap.parse_args(argv)

    import pmint  # noqa: F401  (before mitsuba: sets up LLVM, registers the integrators)
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pmint.compare import _Renderer, _srgb, resolve_scene
    from pmint.machine import machine_line

    scene = mi.load_file(str(resolve_scene("volumetric-caustic")), res=a.res)
    s = a.res / 128
    regions = {k: tuple(int(v * s) for v in r) for k, r in REGIONS128.items()}
    panels = []
    names = [n for n in a.integrators.split(",") if n]
    for name in names:
        img, n, wall, compile_s, _ = _Renderer(mi, scene, name, {"max_depth": 64}, a.seed).render(
            "time", a.seconds, a.seed, 1 << 16)
        img = img[..., :3]
        if not np.isfinite(img).all():
            print(f"warning: {name}: {int((~np.isfinite(img)).sum())} non-finite values", file=sys.stderr)
        means = {k: float(img[y0:y1, x0:x1].mean()) for k, (x0, x1, y0, y1) in regions.items()}
        unit = "iterations" if name in ("sppm", "ppm") else "spp"
        print(f"{name}: {n} {unit}, {wall:.1f} s (+{compile_s:.1f} s compile), "
              + ", ".join(f"{k} mean {v:.4f}" for k, v in means.items()), flush=True)
        panels.append((f"{name}: {wall:.0f} s, {n} {unit}", img))

    scale = a.scale or max(1, round(256 / a.res))
    h, w = a.res * scale, a.res * scale
    dpi = 100
    fig, axes = plt.subplots(1, len(panels), figsize=(len(panels) * w / dpi, (h + 28) / dpi),
                             dpi=dpi, squeeze=False)
    axes = axes[0]
    fig.subplots_adjust(left=0, right=1, bottom=0, top=h / (h + 28), wspace=0.0)
    for ax, (title, img) in zip(axes, panels):
        t = _srgb(a.exposure * img)
        ax.imshow(np.kron(t, np.ones((scale, scale, 1))), interpolation="nearest")
        ax.set_title(title, fontsize=9, pad=3)
        ax.set_axis_off()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    print(f"{out}: volumetric-caustic, {a.res}x{a.res}, seed {a.seed}, exposure x{a.exposure:g}; "
          f"{machine_line()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
