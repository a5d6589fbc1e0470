"""Equal-time comparison: photonmapper against Mitsuba's `path` on the glass/chrome box.

Both integrators render the scene at the reference's resolution (64²) in the same
process; `path` gets as many samples per pixel as fit in photonmapper's wall time
(calibrated by a timed run). Prints RMSE against the reference for the whole image
and for the floor (where the caustic is), and the ratios. Kernel compilation is
excluded (each configuration is run once before it is timed).

    .venv/bin/python bench/bench_photonmapper.py [--scene cornell-box-spheres] [--spp 256]
                                                 [--emission-samples K] [--direct-samples D]
                                                 [--glossy-samples G] [--global-photons N]
                                                 [--caustic-photons N]

(unset: the integrator's defaults).
"""
import argparse
import time

import pmint  # noqa: F401
import drjit as dr
import mitsuba as mi
import numpy as np


def timed_render(scene, integrator, spp, seed):
    dr.sync_thread()
    t = time.perf_counter()
    img = mi.render(scene, integrator=integrator, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return np.array(img), time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="cornell-box-spheres")
    ap.add_argument("--spp", type=int, default=256, help="photonmapper camera samples per pixel")
    # Unset: the integrator's defaults.
    ap.add_argument("--glossy-samples", type=int, default=None)
    ap.add_argument("--direct-samples", type=int, default=None)
    ap.add_argument("--global-photons", type=int, default=None)
    ap.add_argument("--caustic-photons", type=int, default=None)
    ap.add_argument("--emission-samples", type=int, default=None,
                    help="photonmapper emission-only camera rays per camera sample (1: classic)")
    a = ap.parse_args()
    mi.set_variant("llvm_ad_rgb")
    from pmint.metrics import load_reference, rmse
    from pmint.metrics import reference_dir

    ref, _, info = load_reference(a.scene)
    res = ref.shape[0]
    scene = mi.load_file(str(reference_dir().parent / "scenes" / f"{a.scene}.xml"),
                         res=str(res), integrator="path")
    given = {k: v for k, v in (("global_photons", a.global_photons),
                               ("caustic_photons", a.caustic_photons),
                               ("direct_samples", a.direct_samples),
                               ("glossy_samples", a.glossy_samples),
                               ("emission_samples", a.emission_samples)) if v is not None}
    pm = mi.load_dict({"type": "photonmapper", **given})
    path = mi.load_dict({"type": "path", "max_depth": 64})
    timed_render(scene, pm, a.spp, 0)              # compile
    img_pm, t_pm = timed_render(scene, pm, a.spp, 1)
    timed_render(scene, path, 16, 0)
    _, t16 = timed_render(scene, path, 16, 1)
    spp_path = max(1, int(round(16 * t_pm / t16)))
    img_path, t_path = timed_render(scene, path, spp_path, 2)
    # Pixels that see an emitter (directly or in a mirror) are anti-aliasing noise of a
    # radiance-18 light for both integrators alike; report them apart.
    lit = ref.mean(axis=2) > 1.0
    floor = np.zeros_like(lit)
    floor[int(res * 0.75):] = True
    print(f"scene {a.scene} at {res}x{res}, reference: {info['integrator']['type']} "
          f"{info.get('spp_total')} spp")
    print(f"photonmapper: {a.spp} spp x ({pm.direct_samples} direct + {pm.glossy_samples} "
          f"gather, {pm.emission_samples} emission rays), "
          f"{pm.global_photons} + {pm.caustic_photons} photon paths, {t_pm:.2f} s")
    print(f"path        : {spp_path} spp, {t_path:.2f} s")
    everything = np.ones_like(lit)
    for name, m in (("image", everything), ("no emitter", ~lit), ("floor rows", floor & ~lit)):
        e_pm, e_path = rmse(img_pm[m], ref[m]), rmse(img_path[m], ref[m])
        print(f"RMSE {name:10s}: photonmapper {e_pm:.4f}  path {e_path:.4f}  "
              f"ratio path/photonmapper {e_path / e_pm:.2f}")


if __name__ == "__main__":
    main()
