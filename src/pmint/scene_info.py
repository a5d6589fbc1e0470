"""What a scene contains, so integrators can leave out the work it does not need."""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

log = logging.getLogger("pmint")

#: A search radius below this many float32 position spacings is warned about: positions
#: are quantised to one spacing, so the area π r² of a search disk is uncertain by about
#: spacing / r (3 % at 32 spacings) and the estimates' noise and bias grow as r shrinks.
RADIUS_PRECISION_SPACINGS = 32.0


@dataclass
class SceneFeatures:
    has_delta: bool        # some BSDF has a delta (mirror/glass) lobe: caustic paths exist
    has_smooth: bool       # some BSDF has a diffuse/glossy lobe: photons can be stored
    n_emitters: int
    has_infinite: bool     # environment / constant / directional emitters
    radius: float          # bounding-sphere radius of the scene's geometry
    smooth_area: float     # total area of shapes with a non-delta BSDF (where photons land)
    center: tuple
    max_coordinate: float = 0.0   # largest |coordinate| of the scene's bounding box

    @property
    def position_spacing(self) -> float:
        """float32 spacing (one ulp) of positions at the scene's largest coordinate."""
        m = self.max_coordinate
        if not (m > 0 and math.isfinite(m)):
            return 0.0
        return 2.0 ** (math.frexp(m)[1] - 24)

    def describe(self) -> str:
        return (f"delta BSDFs: {'yes' if self.has_delta else 'no'}, non-delta BSDFs: "
                f"{'yes' if self.has_smooth else 'no'}, emitters: {self.n_emitters}")


def _scalar(v) -> float:
    return float(v[0]) if hasattr(v, "__len__") else float(v)


def _children(scene: mi.Scene) -> dict:
    """Every object the scene holds (shape groups' shapes too): {node: parent}."""
    return {node: parent for node, (parent, _) in mi.traverse(scene).hierarchy.items()}


def _group_name(instance) -> str | None:
    """The id of an instance's shape group. Mitsuba's Python API does not expose an instance's
    group; its description names it (``shapegroup = ShapeGroup[ name = "grp", ...``)."""
    m = re.search(r'ShapeGroup\[\s*name\s*=\s*"([^"]*)"', str(instance))
    return m.group(1) if m else None


def _area_scale(instance) -> float:
    """Area factor of an instance's transform: |det A|^(2/3) of its linear part (exact for
    rotations with uniform scale, an estimate for non-uniform scales and shears)."""
    m = np.array(mi.traverse(instance)["to_world"].matrix, dtype=np.float64).reshape(4, 4, -1)
    return abs(float(np.linalg.det(m[:3, :3, 0]))) ** (2.0 / 3.0)


def scene_shapes(scene: mi.Scene) -> list:
    """(shape, instance or None, area factor) for every surface the scene renders.

    ``scene.shapes()`` lists an instance as one shape whose BSDF is a placeholder and whose
    ``surface_area()`` raises: the instance stands for the shapes of its group, with their
    BSDFs, and their areas scaled by the instance's transform."""
    out, groups = [], None
    for shape in scene.shapes():
        if shape.class_name() != "Instance":
            out.append((shape, None, 1.0))
            continue
        if groups is None:
            children = _children(scene)
            groups = {}
            for node, parent in children.items():
                if parent is not None and parent.class_name() == "ShapeGroupPlugin" \
                        and isinstance(node, mi.Shape):
                    groups.setdefault(parent.id(), []).append(node)
        members = groups.get(_group_name(shape))
        if not members:
            # Not found (a Mitsuba version that describes instances differently): the
            # instance counts as one diffuse shape of unknown area.
            log.debug("pmint: the shape group of instance '%s' was not found", shape.id())
            out.append((shape, shape, 0.0))
            continue
        scale = _area_scale(shape)
        out.extend((m, shape, scale) for m in members)
    return out


def shape_area(shape, scale: float = 1.0) -> float:
    """Surface area of ``shape`` times ``scale``; 0 where Mitsuba does not implement it."""
    if scale == 0.0:
        return 0.0
    try:
        return _scalar(shape.surface_area()) * scale
    except RuntimeError:      # "Shape::surface_area(): not implemented!" (curves, SDF grids)
        return 0.0


def scene_features(scene: mi.Scene) -> SceneFeatures:
    has_delta = has_smooth = False
    area = 0.0
    for shape, _, scale in scene_shapes(scene):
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
            area += shape_area(shape, scale)
    emitters = scene.emitters()
    infinite = any(mi.has_flag(e.flags(), mi.EmitterFlags.Infinite) for e in emitters)
    bs = scene.bbox().bounding_sphere()
    radius = _scalar(bs.radius)
    center = tuple(_scalar(c) for c in bs.center)
    bb = scene.bbox()
    corners = [_scalar(v) for v in (*bb.min, *bb.max)]
    max_coord = max((abs(v) for v in corners if math.isfinite(v)), default=0.0)
    return SceneFeatures(has_delta, has_smooth, len(emitters), infinite, radius, area, center,
                         max_coord)


def check_radius_precision(feat: SceneFeatures, plugin: str, what: str, radius: float) -> bool:
    """Warn (once per call) when ``radius`` falls below RADIUS_PRECISION_SPACINGS float32
    position spacings of the scene (a scene far from the origin, or a tiny radius).
    Returns True when it warned."""
    spacing = feat.position_spacing
    if spacing <= 0 or not radius < RADIUS_PRECISION_SPACINGS * spacing:
        return False
    log.warning("%s: %s %.3g is only %.1f float32 position spacings (%.3g at coordinates up to "
                "%.3g): positions are quantised at that scale, so photon density estimates lose "
                "accuracy; move the scene near the origin or use a larger radius",
                plugin, what, radius, radius / spacing, spacing, feat.max_coordinate)
    return True
