"""What a scene contains, so integrators can leave out the work it does not need."""
from __future__ import annotations

from dataclasses import dataclass

import mitsuba as mi


@dataclass
class SceneFeatures:
    has_delta: bool        # some BSDF has a delta (mirror/glass) lobe: caustic paths exist
    has_smooth: bool       # some BSDF has a diffuse/glossy lobe: photons can be stored
    n_emitters: int
    has_infinite: bool     # environment / constant / directional emitters
    radius: float          # bounding-sphere radius of the scene's geometry
    smooth_area: float     # total area of shapes with a non-delta BSDF (where photons land)
    center: tuple

    def describe(self) -> str:
        return (f"delta BSDFs: {'yes' if self.has_delta else 'no'}, non-delta BSDFs: "
                f"{'yes' if self.has_smooth else 'no'}, emitters: {self.n_emitters}")


def scene_features(scene: mi.Scene) -> SceneFeatures:
    has_delta = has_smooth = False
    area = 0.0
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        if bsdf is None:
            continue
        smooth = False
        for c in range(bsdf.component_count()):
            f = int(bsdf.flags(c))
            has_delta |= bool(f & (int(mi.BSDFFlags.DeltaReflection) | int(mi.BSDFFlags.DeltaTransmission)))
            smooth |= bool(f & int(mi.BSDFFlags.Smooth))
        if smooth:
            has_smooth = True
            a = shape.surface_area()
            area += float(a[0]) if hasattr(a, "__len__") else float(a)
    emitters = scene.emitters()
    infinite = any(mi.has_flag(e.flags(), mi.EmitterFlags.Infinite) for e in emitters)
    bs = scene.bbox().bounding_sphere()
    radius = float(bs.radius[0]) if hasattr(bs.radius, "__len__") else float(bs.radius)
    center = tuple(float(c[0]) if hasattr(c, "__len__") else float(c) for c in bs.center)
    return SceneFeatures(has_delta, has_smooth, len(emitters), infinite, radius, area, center)
