"""What pmint's integrators render, refuse, and why: one table, the scene checks, the docs.

``table()`` has one line per Mitsuba plugin (or per use of one, e.g. ``area`` with a texture)
that a scene can name in pmint's variants. A line holds a small scene fragment and, per
integrator, the status: supported, supported with a stated limit, or refused with the
reason. ``tests/test_support.py`` renders every line with every integrator and with
Mitsuba's ``path`` (image or region means agree within the noise and the integrator's
measured bias) or checks the refusal; ``docs/support.md`` is generated from the same table
(``python -m pmint.support --markdown > docs/support.md``). Adding a plugin is one line.

``check_scene`` is called at the start of every integrator's render: it refuses, naming the
plugin, the scene object and the reason, what the integrators would render wrong without a
word (participating media, null BSDF lobes, ...).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

import mitsuba as mi

from .scene_info import scene_shapes

INTEGRATORS = ("photonmapper", "sppm", "ppm", "vcm", "bdpt")
VCM_FAMILY = ("vcm", "bdpt")

# ---------------------------------------------------------------------- statuses
SUPPORTED, LIMITED, REFUSED, MITSUBA, UNTESTED = (
    "supported", "limited", "refused", "Mitsuba cannot (rgb/mono variants)", "untested")


class UnsupportedScene(ValueError):
    """A scene feature an integrator does not handle (the message names it and says why)."""


# ---------------------------------------------------------------------- reasons (one each)
MEDIA = ("participating media are rendered by photonmapper, sppm, ppm, vcm and bdpt "
         "(integrators/photonmapper_media.py, sppm_media.py, vcm_media.py); this "
         "integrator would ignore the medium and render a wrong image: use one of those or "
         "Mitsuba's volpath")
CAMERA_ONLY_MEDIUM = ("only camera paths would travel in it (a Mitsuba path carries its "
                      "medium), while the photons that carry the light never enter it. Declare "
                      "the medium the emitters sit in as well: the light shapes' `exterior` (or "
                      "a point/spot light's `medium`), or bound it by a shape's `interior`")
PPM_MEDIA = ("ppm's eye pass is fixed, so each pixel keeps one free-flight sample for good: "
             "image and region means are right, but the per-pixel error does not fall with "
             "the iterations (relMSE flat at 0.22 from 5 to 20 s on the fog box); use sppm")
#: The integrators that render participating media (all of pmint's since issue 14; the
#: refusal stays for a plugin that would not).
MEDIA_INTEGRATORS = ("photonmapper", "sppm", "ppm", "vcm", "bdpt")
NULL_LOBE = ("its null (pass-through) component is not handled yet by vcm and bdpt: their "
             "sub-paths would treat the pass-through as a scattering vertex (measured today: "
             "mask +1.7 % in vcm; the MIS quantities need the null pass left out, issue 14); "
             "photonmapper, sppm and ppm render it (tracing/transport.py)")
NULL_EXOTIC = ("its null component is not tested in any pmint integrator (hair fibres, "
               "polarizers and retarders are not what null lobes of masks and thin glass are)")
#: Null-lobe BSDFs the photon-density integrators pass through (tracing/transport.py).
NULL_HANDLED = ("mask", "thindielectric", "null")
NULL_ADVICE = {
    "mask": "model the cut-outs as geometry, or render with Mitsuba's path",
    "thindielectric": "use a dielectric slab (two faces), or render with Mitsuba's path",
    "null": "remove the shape (a null surface only bounds a medium)",
    "hair": "use roughdielectric or principled, or render with Mitsuba's path",
}
DENSITY = ("photonmapper", "sppm", "ppm")
PM_METER = ("measured -83 % (radiancemeter) and -76 % (distant) against path, cause not "
            "found yet; use sppm or ppm")
PM_METERS = ("RadianceMeter", "DistantSensorImpl")
VCM_SENSOR = ("only the pinhole 'perspective' sensor: light tracing and the MIS weights need "
              "its importance function; use photonmapper or sppm for other sensors")
#: Mitsuba class names of the plugins the checks name (class_name() -> plugin name).
PLUGIN_OF_CLASS = {
    "MaskBSDF": "mask", "ThinDielectric": "thindielectric", "Null": "null", "Hair": "hair",
    "LinearPolarizer": "polarizer", "LinearRetarder": "retarder", "TwoSidedBRDF": "twosided",
    "BlendBSDF": "blendbsdf", "BumpMap": "bumpmap", "NormalMap": "normalmap",
    "RoughDielectric": "roughdielectric", "PrincipledThin": "principledthin",
    "Principled": "principled",
    "PerspectiveCamera": "perspective", "ThinLensCamera": "thinlens",
    "OrthographicCamera": "orthographic", "RadianceMeter": "radiancemeter",
    "IrradianceMeter": "irradiancemeter", "DistantSensorImpl": "distant", "BatchSensor": "batch",
    "HomogeneousMedium": "homogeneous", "HeterogeneousMedium": "heterogeneous",
    "Checkerboard": "checkerboard", "MeshAttribute": "mesh_attribute",
    "VolumeTexture": "volume",
}


def plugin_name(obj) -> str:
    cls = obj.class_name()
    return PLUGIN_OF_CLASS.get(cls, cls)


def _describe(obj) -> str:
    """``'id' (plugin)``, or ``plugin`` for objects without an id."""
    oid = obj.id() if hasattr(obj, "id") else ""
    name = plugin_name(obj)
    return f"'{oid}' ({name})" if oid else name


# ---------------------------------------------------------------------- the scene checks
def check_media(scene: mi.Scene, sensor, integrator: str) -> None:
    """Refuse any medium a shape (shape groups' too), the sensor or an emitter references,
    unless ``integrator`` renders media (MEDIA_INTEGRATORS). Those refuse a sensor medium
    that no shape and no emitter references: in Mitsuba a path carries its medium, so only
    camera paths would travel in it, and the photons that carry the light never enter it."""
    if integrator in MEDIA_INTEGRATORS:
        m = sensor.get_medium() if sensor is not None else None
        if m is not None and len(scene.emitters()) > 0:   # (no emitter: nothing to miss)
            refs = {id(em.get_medium()) for em in scene.emitters()}
            for shape, _, _ in scene_shapes(scene):
                refs |= {id(shape.interior_medium()), id(shape.exterior_medium())}
            if id(m) not in refs:
                raise UnsupportedScene(
                    f"{integrator}: the medium {_describe(m)} of sensor {_describe(sensor)} is "
                    f"referenced by no shape and no emitter: {CAMERA_ONLY_MEDIUM}")
        return
    refs = []
    for s in ([sensor] if sensor is not None else []):   # first: the one a user looks at
        if s.get_medium() is not None:
            refs.append(f"medium {_describe(s.get_medium())} of sensor {_describe(s)}")
    for shape, inst, _ in scene_shapes(scene):
        where = f"shape '{shape.id()}'" + (f" (in instance '{inst.id()}')" if inst is not None
                                           and inst is not shape else "")
        for side, med in (("interior", shape.interior_medium()),
                          ("exterior", shape.exterior_medium())):
            if med is not None:
                refs.append(f"medium {_describe(med)} as the {side} of {where}")
    for em in scene.emitters():
        if em.get_medium() is not None:
            refs.append(f"medium {_describe(em.get_medium())} of emitter {_describe(em)}")
    if refs:
        more = f" (and {len(refs) - 1} more)" if len(refs) > 1 else ""
        raise UnsupportedScene(f"{integrator}: the scene has {refs[0]}{more}: {MEDIA}")


def _null_components(bsdf) -> bool:
    return any(mi.has_flag(bsdf.flags(c), mi.BSDFFlags.Null) for c in range(bsdf.component_count()))


def check_null_lobes(scene: mi.Scene, integrator: str) -> None:
    """Refuse BSDFs with a null component (or a wrapper holding one) that ``integrator``
    does not pass through: vcm and bdpt any but ``null`` boundaries of media (stepped over,
    vcm_media.py); photonmapper, sppm and ppm those outside NULL_HANDLED."""
    from .tracing.media import scene_media
    media = None
    for shape, inst, _ in scene_shapes(scene):
        bsdf = shape.bsdf()
        if bsdf is None or not _null_components(bsdf):
            continue
        name = plugin_name(bsdf)
        inner = [plugin_name(n) for n in mi.traverse(bsdf).hierarchy
                 if isinstance(n, mi.BSDF) and n is not bsdf and _null_components(n)]
        culprit = inner[-1] if inner else name
        if integrator in DENSITY and culprit in NULL_HANDLED:
            continue
        if integrator in VCM_FAMILY and culprit == "null" and name == "null":
            media = scene_media(scene) if media is None else media
            if media:
                continue
        reason = NULL_LOBE if culprit in NULL_HANDLED else NULL_EXOTIC
        held = f" (holding a '{culprit}')" if culprit != name else ""
        where = f"shape '{shape.id()}'" + (f" in instance '{inst.id()}'" if inst is not None
                                           and inst is not shape else "")
        advice = NULL_ADVICE.get(culprit, "render with Mitsuba's path")
        if culprit in NULL_HANDLED:
            advice += ", or with photonmapper, sppm or ppm"
        raise UnsupportedScene(f"{integrator}: BSDF {_describe(bsdf)}{held} of {where}: "
                               f"{reason}; {advice}")


def check_sensor(sensor, integrator: str) -> None:
    if integrator == "photonmapper" and sensor is not None and sensor.class_name() in PM_METERS:
        raise UnsupportedScene(f"photonmapper: sensor {_describe(sensor)}: {PM_METER}")
    if integrator in VCM_FAMILY and sensor is not None and (
            sensor.class_name() != "PerspectiveCamera" or sensor.needs_aperture_sample()):
        raise UnsupportedScene(f"{integrator}: sensor {_describe(sensor)} is not supported: "
                               f"{VCM_SENSOR}")


def check_scene(scene: mi.Scene, sensor, integrator: str) -> None:
    """Everything ``integrator`` refuses in ``scene`` seen by ``sensor``, first found first:
    raises :class:`UnsupportedScene` (a ValueError) naming the plugin, the object and why."""
    check_media(scene, sensor, integrator)
    check_null_lobes(scene, integrator)
    check_sensor(sensor, integrator)


# ---------------------------------------------------------------------- the table
@dataclass(frozen=True)
class Entry:
    """One line of the support matrix.

    category: shape, bsdf, texture, spectrum, emitter, sensor, film, rfilter, sampler, medium.
    plugin:   the name a scene uses; ``use`` says what this line exercises beyond the plain
              plugin (``"bitmap radiance"``).
    cell:     for shape/bsdf/texture/spectrum lines, ``cell(to_world) -> {id: shape dict}``:
              objects standing on one cell of the cell stage (``cell_stage``).
    edit:     for the other lines, ``edit(stage) -> stage``: the emitter stage changed to use
              the plugin (``emitter_stage``).
    refused:  {integrator or "*": reason}; limited: {integrator or "*": the stated limit}.
    names:    what a refusal must name (plugin, object id).
    mitsuba:  why Mitsuba itself cannot load it in rgb/mono variants (the test checks that).
    untested: why the line is not rendered (e.g. it needs a data file).
    """
    category: str
    plugin: str
    use: str = ""
    cell: object = None
    edit: object = None
    refused: dict = field(default_factory=dict)
    limited: dict = field(default_factory=dict)
    names: tuple = ()
    mitsuba: str = ""
    untested: str = ""
    group: str = ""     # lines of one group share one scene (all their edits applied)
    bias: dict = field(default_factory=dict)   # {integrator: measured relative bias} of a
                                               # limited line (the test allows it)
    reference: str = "path"   # the Mitsuba integrator the test compares with (volpath: media)

    @property
    def key(self) -> str:
        return self.plugin + (f" ({self.use})" if self.use else "")

    def status(self, integrator: str) -> tuple:
        """(status, text) for ``integrator``."""
        if self.mitsuba:
            return MITSUBA, self.mitsuba
        for d, st in ((self.refused, REFUSED), (self.limited, LIMITED)):
            if integrator in d or "*" in d:
                return st, d.get(integrator, d.get("*"))
        if self.untested:
            return UNTESTED, self.untested
        return SUPPORTED, ""


# ---------------------------------------------------------------------- scene fragments
def T():
    return mi.ScalarTransform4f()


def rgb(*v):
    return {"type": "rgb", "value": list(v) if len(v) == 3 else [v[0]] * 3}


def diffuse(*v):
    return {"type": "diffuse", "reflectance": rgb(*v)}


def checker(c0=0.2, c1=0.8, scale=4.0):
    return {"type": "checkerboard", "color0": rgb(c0), "color1": rgb(c1),
            "to_uv": mi.ScalarTransform3f().scale([scale, scale])}


def bitmap(kind="ramp", size=16):
    import numpy as np
    u = (np.arange(size, dtype=np.float32) + 0.5) / size
    if kind == "bump":        # heights: stripes along u
        return mi.Bitmap((0.5 + 0.5 * np.sin(2 * np.pi * 3 * u))[None, :].repeat(size, 0)
                         .astype(np.float32)[..., None])
    if kind == "normal":      # normals tilted along u, in [0, 1] encoding
        nx = 0.3 * np.sin(2 * np.pi * 2 * u)
        n = np.stack(np.broadcast_arrays(nx[None, :], 0 * nx[None, :], np.sqrt(1 - nx ** 2)[None, :]), -1)
        img = np.repeat(0.5 * (n + 1), size, axis=0)
    else:
        img = np.stack([np.tile(0.2 + 0.7 * u, (size, 1)), np.tile(0.2 + 0.7 * u[:, None], (1, size)),
                        np.full((size, size), 0.5)], -1)
    return mi.Bitmap(img.astype(np.float32))


def bitmap_texture(kind="ramp"):
    d = {"type": "bitmap", "bitmap": bitmap(kind), "filter_type": "bilinear"}
    if kind == "normal":
        d["raw"] = True
    return d


def _sphere_on(bsdf, r=0.35):
    """A sphere of radius r resting on the cell, with ``bsdf``."""
    return lambda tw: {"obj": {"type": "sphere", "radius": r,
                               "center": list(tw @ mi.ScalarPoint3f(0, 0, r)), "bsdf": bsdf}}


def _shape_on(d, scale=0.35, z=0.35, **extra):
    """A shape plugin dict placed on the cell: unit-sized shapes scaled by ``scale`` and
    lifted to ``z``."""
    def make(tw):
        out = dict(d)
        out["to_world"] = tw @ T().translate([0, 0, z]) @ T().scale(scale) @ out.get("to_world", T())
        out.setdefault("bsdf", diffuse(0.6))
        return {"obj": out, **extra}
    return make


def _pane_over(bsdf):
    """A horizontal pane at height 0.5 over the cell (a null lobe between light and floor)."""
    return lambda tw: {"obj": {"type": "rectangle", "bsdf": bsdf,
                               "to_world": tw @ T().translate([0, 0, 0.5]) @ T().scale(0.45)}}


def _mesh(kind):
    """A small torus-like triangle mesh object (obj from scenes/meshes, ply written here)."""
    import pathlib
    root = pathlib.Path(__file__).resolve().parents[2] / "scenes" / "meshes"

    def make(tw):
        tf = tw @ T().translate([0, 0, 0.15]) @ T().scale(0.3)
        if kind == "obj":
            return {"obj": {"type": "obj", "filename": str(root / "torus.obj"), "to_world": tf,
                            "bsdf": diffuse(0.6)}}
        if kind == "ply":
            return {"obj": {"type": "ply", "filename": str(_ply_file()), "to_world": tf,
                            "bsdf": diffuse(0.6)}}
        raise ValueError(kind)
    return make


def _ply_file():
    """A PLY copy of scenes/meshes/torus.obj (written once per process)."""
    import pathlib
    import tempfile
    path = pathlib.Path(tempfile.gettempdir()) / "pmint-support-torus.ply"
    if not path.exists():
        root = pathlib.Path(__file__).resolve().parents[2] / "scenes" / "meshes"
        mi.load_dict({"type": "obj", "filename": str(root / "torus.obj")}).write_ply(str(path))
    return path


def _vertex_colored(tw):
    """The torus mesh with a per-vertex colour read by a ``mesh_attribute`` texture."""
    import numpy as np
    m = mi.load_dict({"type": "obj", "filename": str(_torus_path()),
                      "to_world": tw @ T().translate([0, 0, 0.15]) @ T().scale(0.3),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "mesh_attribute",
                                                                  "name": "vertex_color"}}})
    p = np.array(m.vertex_positions_buffer()).reshape(-1, 3)
    q = (p - p.mean(axis=0)) / max(float(np.ptp(p)), 1e-6)
    m.add_attribute("vertex_color", 3, mi.Float(np.clip(0.5 + q, 0.05, 0.95).astype(np.float32).ravel()))
    return {"obj": m}


def _torus_path():
    import pathlib
    return pathlib.Path(__file__).resolve().parents[2] / "scenes" / "meshes" / "torus.obj"


def _instances(tw):
    grp = {"type": "shapegroup",
           "g_sphere": {"type": "sphere", "radius": 0.15, "bsdf": diffuse(0.7)},
           "g_box": {"type": "cube", "to_world": T().translate([0, 0, -0.1]) @ T().scale(0.08),
                     "bsdf": {"type": "roughconductor"}}}
    return {"group": grp,
            "inst_a": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
                       "to_world": tw @ T().translate([-0.2, -0.2, 0.2])},
            "inst_b": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
                       "to_world": tw @ T().translate([0.2, 0.2, 0.3]) @ T().scale(1.5)}}


def _curve_file(kind):
    import pathlib
    import tempfile
    path = pathlib.Path(tempfile.gettempdir()) / f"pmint-support-{kind}.txt"
    if not path.exists():
        import math
        pts = [(0.3 * math.cos(a / 6), 0.3 * math.sin(a / 6), 0.05 + 0.02 * a, 0.04)
               for a in range(20)]
        path.write_text("\n".join(" ".join(f"{v:.5f}" for v in p) for p in pts) + "\n")
    return path


def _curve(kind):
    return lambda tw: {"obj": {"type": kind, "filename": str(_curve_file(kind)),
                               "to_world": tw, "bsdf": diffuse(0.6)}}


def _sdf(tw):
    import numpy as np
    n = 16
    x = (np.arange(n) + 0.5) / n - 0.5
    zz, yy, xx = np.meshgrid(x, x, x, indexing="ij")
    sdf = (np.sqrt(xx ** 2 + yy ** 2 + zz ** 2) - 0.4).astype(np.float32)
    return {"obj": {"type": "sdfgrid", "grid": mi.TensorXf(sdf[..., None]),
                    "to_world": tw @ T().translate([-0.35, -0.35, 0.0]) @ T().scale(0.7),
                    "bsdf": diffuse(0.6)}}


def _ellipsoids(kind):
    def make(tw):
        c = tw @ mi.ScalarPoint3f(0, 0, 0.25)
        return {"obj": {"type": kind, "centers": mi.TensorXf([c[0], c[1], c[2]], shape=(1, 3)),
                        "scales": mi.TensorXf([0.3, 0.2, 0.25], shape=(1, 3)),
                        "quaternions": mi.TensorXf([0.0, 0.0, 0.0, 1.0], shape=(1, 4)),
                        "bsdf": diffuse(0.6)}}
    return make


def _merge(tw):
    return {"obj": {"type": "merge",
                    "a": {"type": "rectangle", "bsdf": diffuse(0.7),
                          "to_world": tw @ T().translate([0, 0, 0.3]) @ T().scale(0.3)},
                    "b": {"type": "cube", "bsdf": diffuse(0.7),
                          "to_world": tw @ T().translate([0, 0, 0.1]) @ T().scale(0.1)}}}


# The emitter stage: a floor, a diffuse and a rough metal sphere, a spherical area light.
def emitter_stage(res: int = 24) -> dict:
    return {
        "type": "scene",
        "floor": {"type": "rectangle", "to_world": T().scale(4.0), "bsdf": diffuse(0.5)},
        "ball": {"type": "sphere", "center": [-0.5, 0.2, 0.4], "radius": 0.4, "bsdf": diffuse(0.7, 0.5, 0.3)},
        # Glossy, not smooth glass: path misses caustics of delta lights through smooth glass
        # (the cell stage has smooth glass under an area light).
        "metal": {"type": "sphere", "center": [0.5, -0.1, 0.4], "radius": 0.4,
                  "bsdf": {"type": "roughconductor", "alpha": 0.2}},
        "light": {"type": "sphere", "center": [0.3, 0.8, 2.0], "radius": 0.3,
                  "emitter": {"type": "area", "radiance": rgb(20.0)}},
        "sensor": {"type": "perspective", "fov": 45,
                   "to_world": T().look_at(origin=[0, -3.6, 2.6], target=[0, 0, 0.3], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
    }


def cell_stage(cells: list, res: int = 48) -> tuple:
    """(scene dict, cell centres): a floor, an area light above, a camera looking down at a
    grid of cells of size 1, one per entry of ``cells`` (each ``cell(to_world)``)."""
    import math
    n = max(len(cells), 1)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    half = 0.5 * max(cols, rows)
    d = {"type": "scene",
         "floor": {"type": "rectangle", "to_world": T().scale(half + 2.0), "bsdf": diffuse(0.5)},
         "light": {"type": "rectangle", "emitter": {"type": "area", "radiance": rgb(8.0)},
                   "to_world": T().translate([0.3, 0.2, 5.0]) @ T().scale(0.5 * half + 0.5)
                   @ T().rotate([1, 0, 0], 180)},
         "sensor": {"type": "perspective", "fov": 2 * math.degrees(math.atan((half + 0.05) / 4.0)),
                    "to_world": T().look_at(origin=[0, 0, 4.5], target=[0, 0, 0], up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": res, "height": res,
                             "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent"}}}
    centres = []
    for i, cell in enumerate(cells):
        r, c = divmod(i, cols)
        x, y = c - 0.5 * (cols - 1), r - 0.5 * (rows - 1)
        centres.append((x, y))
        objs = cell(T().translate([x, y, 0.0]))
        for k, v in objs.items():
            d[f"c{i}_{k}"] = _prefix_refs(v, f"c{i}_", objs)
    return d, centres


def _prefix_refs(v, prefix: str, local: dict):
    """``v`` with its references to the cell's own objects renamed as they are."""
    if isinstance(v, dict):
        if v.get("type") == "ref" and v.get("id") in local:
            return {"type": "ref", "id": prefix + v["id"]}
        return {k: _prefix_refs(x, prefix, local) for k, x in v.items()}
    return v


def BASE(stage):
    """The stage unchanged (lines that are the stage's own default plugin share one render)."""
    return stage


def _light(em):
    """Replace the stage's sphere light by emitter ``em`` (a dict, or a shape dict with an
    emitter when it has a 'shape' key)."""
    def edit(s):
        del s["light"]
        s["lamp"] = em() if callable(em) else em
        return s
    return edit


def _sensor(fn):
    def edit(s):
        s["sensor"] = fn(s["sensor"])
        return s
    return edit


def _film(**kw):
    return _sensor(lambda sen: {**sen, "film": {**sen["film"], **kw}})


def _sampler(kind, **kw):
    return _sensor(lambda sen: {**sen, "sampler": {"type": kind, **kw}})


def _medium(where):
    def edit(s):
        fog = {"type": "homogeneous", "sigma_t": 0.3, "albedo": rgb(0.8)}
        if where == "heterogeneous":
            import numpy as np
            fog = {"type": "heterogeneous", "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(
                np.full((4, 4, 4, 1), 0.5, dtype=np.float32))}, "scale": 0.5}
        elif where in ("hg", "rayleigh", "isotropic"):
            fog["phase"] = {"type": where}
        s["fog"] = fog
        if where == "sensor":
            # The camera and the light in one fog (the light's shape emits into its exterior)
            s["sensor"]["medium"] = {"type": "ref", "id": "fog"}
            s["light"]["exterior"] = {"type": "ref", "id": "fog"}
        else:
            s["ball"]["interior"] = {"type": "ref", "id": "fog"}
            s["ball"]["bsdf"] = {"type": "null"} if where == "homogeneous" else {"type": "dielectric"}
        return s
    return edit


def _cam(kind, **kw):
    def fn(sen):
        out = {"type": kind, "to_world": sen["to_world"], "film": sen["film"], "sampler": sen["sampler"]}
        if kind in ("perspective", "thinlens"):
            out["fov"] = sen["fov"]
        out.update(kw)
        return out
    return fn


def _meter(kind):
    def fn(sen):
        film = {**sen["film"], "width": 1, "height": 1}
        if kind == "radiancemeter":
            return {"type": kind, "origin": [0, -3.6, 2.6], "direction": [-0.15, 3.6, -2.3],
                    "film": film, "sampler": sen["sampler"]}
        return {"type": "distant", "direction": [0.2, 0.3, -1.0], "target": [-0.5, 0.2, 0.5],
                "film": film, "sampler": sen["sampler"]}
    return fn


def _irradiancemeter(s):
    del s["sensor"]
    s["meter"] = {"type": "disk", "to_world": T().translate([0.0, -0.9, 0.01]) @ T().scale(0.3),
                  "sensor": {"type": "irradiancemeter",
                             "film": {"type": "hdrfilm", "width": 1, "height": 1, "rfilter": {"type": "box"}},
                             "sampler": {"type": "independent"}}}
    return s


def _batch(s):
    sen = s["sensor"]
    sub = {k: v for k, v in sen.items() if k not in ("film", "sampler")}
    s["sensor"] = {"type": "batch", "left": {**sub},
                   "right": {**sub, "to_world": T().look_at(origin=[1.0, -3.6, 2.6], target=[0, 0, 0.3], up=[0, 0, 1])},
                   "film": {**sen["film"], "width": 2 * sen["film"]["width"]}, "sampler": sen["sampler"]}
    return s


def _envmap():
    import numpy as np
    h, w = 16, 32
    v = (np.arange(h, dtype=np.float32)[:, None] + 0.5) / h
    img = np.repeat(np.stack([1.0 + v, 1.0 + 0 * v, 2.0 - v], -1), w, axis=1)
    img[3:6, 5:9] = 30.0     # a bright patch: a sun-like hot spot
    return {"type": "envmap", "bitmap": mi.Bitmap(img.astype(np.float32))}


_AREA = lambda radiance, shape="sphere": (lambda: {
    "type": shape, **({"center": [0.3, 0.8, 2.0], "radius": 0.3} if shape == "sphere" else
                      {"to_world": T().translate([0.3, 0.8, 2.0]) @ T().rotate([1, 0, 0], 180)
                       @ T().scale(0.4)}),
    "emitter": {"type": "area", "radiance": radiance}})

SPECTRAL_ONLY = ("spectral variants only: Mitsuba's rgb/mono variants load it but cannot "
                 "evaluate it ('not implemented', with path too)")
NO_DATA = "needs a measured data file (RGL BRDF database); not shipped with pmint"
NO_FILE = "needs a Mitsuba .serialized file; the loader yields a Mesh like obj and ply (tested)"


def _r(reason, who="*"):
    return {w: reason for w in ((who,) if isinstance(who, str) else who)}


def _build_table() -> list:
    return [
        # ------------------------------------------------------------ shapes (cell stage)
        Entry("shape", "sphere", cell=_sphere_on(diffuse(0.6))),
        Entry("shape", "rectangle", cell=_shape_on({"type": "rectangle"}, z=0.3)),
        Entry("shape", "disk", cell=_shape_on({"type": "disk"}, z=0.3)),
        Entry("shape", "cylinder", cell=_shape_on({"type": "cylinder"}, z=0.0, scale=0.3)),
        Entry("shape", "cube", cell=_shape_on({"type": "cube"}, z=0.25, scale=0.25)),
        Entry("shape", "obj", cell=_mesh("obj")),
        Entry("shape", "ply", cell=_mesh("ply")),
        Entry("shape", "serialized", untested=NO_FILE),
        Entry("shape", "instance", "shapegroup", cell=_instances),
        Entry("shape", "merge", cell=_merge),
        Entry("shape", "bsplinecurve", cell=_curve("bsplinecurve")),
        Entry("shape", "linearcurve", cell=_curve("linearcurve")),
        Entry("shape", "sdfgrid", cell=_sdf),
        Entry("shape", "ellipsoids", cell=_ellipsoids("ellipsoids")),
        Entry("shape", "ellipsoidsmesh", cell=_ellipsoids("ellipsoidsmesh")),
        # ------------------------------------------------------------ BSDFs (cell stage)
        Entry("bsdf", "diffuse", cell=_sphere_on(diffuse(0.8, 0.6, 0.4))),
        Entry("bsdf", "plastic", cell=_sphere_on({"type": "plastic", "diffuse_reflectance": rgb(0.3, 0.5, 0.7)})),
        Entry("bsdf", "roughplastic", cell=_sphere_on({"type": "roughplastic", "alpha": 0.2})),
        Entry("bsdf", "conductor", cell=_sphere_on({"type": "conductor", "material": "Au"})),
        Entry("bsdf", "roughconductor", cell=_sphere_on({"type": "roughconductor", "alpha": 0.2})),
        Entry("bsdf", "roughconductor", "anisotropic", cell=_sphere_on({
            "type": "roughconductor", "distribution": "ggx", "alpha_u": 0.05, "alpha_v": 0.4})),
        Entry("bsdf", "dielectric", cell=_sphere_on({"type": "dielectric"})),
        Entry("bsdf", "roughdielectric", cell=_sphere_on({"type": "roughdielectric", "alpha": 0.2})),
        Entry("bsdf", "thindielectric", cell=_pane_over({"type": "thindielectric"}),
              refused=_r(NULL_LOBE, VCM_FAMILY), names=("thindielectric", "obj")),
        Entry("bsdf", "principled", cell=_sphere_on({"type": "principled", "base_color": rgb(0.7, 0.4, 0.3),
                                                     "metallic": 0.3, "roughness": 0.4})),
        Entry("bsdf", "principled", "spec_trans", cell=_sphere_on({"type": "principled", "spec_trans": 0.7,
                                                                   "roughness": 0.3})),
        Entry("bsdf", "principledthin", cell=_pane_over({"type": "principledthin", "roughness": 0.4,
                                                          "spec_trans": 0.5, "diff_trans": 0.3})),
        Entry("bsdf", "pplastic", cell=_sphere_on({"type": "pplastic"})),
        Entry("bsdf", "twosided", cell=_pane_over({"type": "twosided", "material": diffuse(0.7)})),
        Entry("bsdf", "blendbsdf", cell=_sphere_on({"type": "blendbsdf", "weight": 0.4,
                                                    "bsdf_0": diffuse(0.7), "bsdf_1": {"type": "roughconductor"}})),
        Entry("bsdf", "bumpmap", cell=_sphere_on({"type": "bumpmap", "arbitrary": bitmap_texture("bump"),
                                                  "scale": 0.5, "bsdf": {"type": "roughplastic"}})),
        Entry("bsdf", "bumpmap", "checkerboard heights", cell=_sphere_on({
            "type": "bumpmap", "arbitrary": checker(0.0, 1.0), "bsdf": {"type": "roughplastic"}}),
              mitsuba="Mitsuba's checkerboard has no eval_1_grad (bumpmap needs it): use a bitmap"),
        Entry("bsdf", "normalmap", cell=_sphere_on({"type": "normalmap", "normalmap": bitmap_texture("normal"),
                                                    "bsdf": diffuse(0.7)})),
        Entry("bsdf", "mask", cell=_pane_over({"type": "mask", "opacity": 0.3, "material": diffuse(0.7)}),
              refused=_r(NULL_LOBE, VCM_FAMILY), names=("mask", "obj")),
        Entry("bsdf", "null", cell=_pane_over({"type": "null"}), refused=_r(NULL_LOBE, VCM_FAMILY), names=("null", "obj")),
        Entry("bsdf", "hair", cell=_sphere_on({"type": "hair"}), refused=_r(NULL_EXOTIC), names=("hair", "obj")),
        Entry("bsdf", "polarizer", cell=_pane_over({"type": "polarizer"}), refused=_r(NULL_EXOTIC),
              names=("polarizer", "obj")),
        Entry("bsdf", "retarder", cell=_pane_over({"type": "retarder"}), refused=_r(NULL_EXOTIC),
              names=("retarder", "obj")),
        Entry("bsdf", "measured", untested=NO_DATA),
        Entry("bsdf", "measured_polarized", cell=_sphere_on({"type": "measured_polarized"}), mitsuba="needs a spectral variant or a data file"),
        # ------------------------------------------------------------ textures, spectra (cell stage)
        Entry("texture", "bitmap", cell=_sphere_on({"type": "diffuse", "reflectance": bitmap_texture()})),
        Entry("texture", "checkerboard", cell=_sphere_on({"type": "diffuse", "reflectance": checker()})),
        Entry("texture", "mesh_attribute", cell=_vertex_colored),
        Entry("texture", "volume", cell=_sphere_on({"type": "diffuse", "reflectance": {
            "type": "volume", "volume": {"type": "constvolume", "value": rgb(0.3, 0.6, 0.4)}}})),
        Entry("spectrum", "rgb", "srgb", cell=_sphere_on(diffuse(0.2, 0.7, 0.3))),
        Entry("spectrum", "uniform", cell=_sphere_on({"type": "diffuse", "reflectance": {"type": "uniform", "value": 0.6}})),
        Entry("spectrum", "regular", mitsuba=SPECTRAL_ONLY, cell=_sphere_on({"type": "diffuse", "reflectance": {
            "type": "regular", "wavelength_min": 400, "wavelength_max": 700, "values": "0.2, 0.5, 0.8"}})),
        Entry("spectrum", "irregular", mitsuba=SPECTRAL_ONLY, cell=_sphere_on({"type": "diffuse", "reflectance": {
            "type": "irregular", "wavelengths": "400, 550, 700", "values": "0.8, 0.5, 0.2"}})),
        # ------------------------------------------------------------ emitters (emitter stage)
        Entry("emitter", "area", "uniform, sphere", edit=BASE),
        Entry("emitter", "area", "rectangle", edit=_light(_AREA(rgb(20.0), "rectangle"))),
        Entry("emitter", "area", "disk", edit=_light(_AREA(rgb(20.0), "disk"))),
        Entry("emitter", "area", "bitmap radiance", edit=_light(_AREA(bitmap_texture(), "rectangle"))),
        Entry("emitter", "area", "checkerboard radiance", edit=_light(_AREA(checker(0.3, 1.0), "rectangle"))),
        Entry("emitter", "point", edit=_light({"type": "point", "position": [0.3, 0.8, 2.0], "intensity": rgb(4.0)})),
        Entry("emitter", "spot", edit=_light({"type": "spot", "intensity": rgb(20.0), "cutoff_angle": 40,
                                              "to_world": T().look_at(origin=[0.3, 0.8, 2.5], target=[0, 0, 0], up=[0, 0, 1])})),
        Entry("emitter", "spot", "texture", edit=_light({"type": "spot", "intensity": rgb(20.0), "cutoff_angle": 40,
                                                          "texture": bitmap_texture(),
                                                          "to_world": T().look_at(origin=[0.3, 0.8, 2.5], target=[0, 0, 0], up=[0, 0, 1])})),
        Entry("emitter", "projector", edit=_light({"type": "projector", "irradiance": bitmap_texture(), "fov": 40,
                                                   "scale": 20.0,
                                                   "to_world": T().look_at(origin=[0.3, 0.8, 2.5], target=[0, 0, 0], up=[0, 0, 1])})),
        Entry("emitter", "directional", edit=_light({"type": "directional", "direction": [-0.3, -0.5, -1.0],
                                                     "irradiance": rgb(3.0)})),
        Entry("emitter", "directionalarea", edit=_light(lambda: {
            "type": "rectangle", "to_world": T().translate([0.3, 0.8, 2.0]) @ T().rotate([1, 0, 0], 180) @ T().scale(0.5),
            "emitter": {"type": "directionalarea", "radiance": rgb(10.0)}})),
        Entry("emitter", "constant", edit=_light({"type": "constant", "radiance": rgb(1.0)})),
        Entry("emitter", "envmap", edit=_light(_envmap)),
        Entry("emitter", "sunsky", edit=_light({"type": "sunsky", "sun_direction": [0.3, 0.5, 0.8]})),
        Entry("spectrum", "blackbody", "area radiance", mitsuba=SPECTRAL_ONLY, edit=_light(_AREA({"type": "blackbody", "temperature": 4000}))),
        Entry("spectrum", "d65", "area radiance", edit=_light(_AREA({"type": "d65", "scale": 20.0}))),
        # ------------------------------------------------------------ sensors, films, filters, samplers
        Entry("sensor", "perspective", edit=BASE),
        Entry("sensor", "thinlens", edit=_sensor(_cam("thinlens", aperture_radius=0.05, focus_distance=4.0)),
              refused=_r(VCM_SENSOR, VCM_FAMILY), names=("thinlens",)),
        Entry("sensor", "orthographic", edit=_sensor(_cam("orthographic", to_world=T().look_at(
            origin=[0, -3.6, 2.6], target=[0, 0, 0.3], up=[0, 0, 1]) @ T().scale([1.6, 1.6, 1]))),
              refused=_r(VCM_SENSOR, VCM_FAMILY), names=("orthographic",)),
        Entry("sensor", "radiancemeter", edit=_sensor(_meter("radiancemeter")),
              refused={**_r(VCM_SENSOR, VCM_FAMILY), "photonmapper": PM_METER}, names=("radiancemeter",)),
        Entry("sensor", "distant", edit=_sensor(_meter("distant")),
              refused={**_r(VCM_SENSOR, VCM_FAMILY), "photonmapper": PM_METER}, names=("distant",)),
        Entry("sensor", "irradiancemeter", edit=_irradiancemeter,
              refused=_r(VCM_SENSOR, VCM_FAMILY), names=("irradiancemeter",)),
        Entry("sensor", "batch", edit=_batch, refused=_r(VCM_SENSOR, VCM_FAMILY), names=("batch",)),
        # Films, filters and samplers in groups of up to three (one scene each, to keep the
        # matrix fast): a failure names the group's lines.
        Entry("film", "hdrfilm", "crop window", group="film1",
              edit=_film(crop_offset_x=4, crop_offset_y=6, crop_width=14, crop_height=12)),
        Entry("film", "hdrfilm", "rgba", edit=_film(pixel_format="rgba"), group="film2"),
        Entry("film", "hdrfilm", "luminance", edit=_film(pixel_format="luminance"), group="film3"),
        Entry("film", "specfilm", edit=_film(type="specfilm"), mitsuba="spectral variants only (Mitsuba refuses it in rgb/mono)"),
        *[Entry("rfilter", f, edit=_film(rfilter={"type": f}), group=g)
          for f, g in (("gaussian", "film1"), ("tent", "film2"), ("mitchell", "film3"),
                       ("catmullrom", "film4"), ("lanczos", "film5"))],
        Entry("rfilter", "box", edit=BASE),
        # (A pass of a count the sampler rounds, e.g. sppm's camera_samples 8 with
        # stratified, draws independent samples: Film.camera_rays.)
        *[Entry("sampler", k, edit=_sampler(k), group=g)
          for k, g in (("stratified", "film1"), ("multijitter", "film2"), ("orthogonal", "film3"),
                       ("ldsampler", "film4"))],
        Entry("sampler", "independent", edit=BASE),
        # ------------------------------------------------------------ media (issues 13, 14): every
        # integrator renders them (compared with volpath)
        Entry("medium", "homogeneous", "interior of a null-bounded shape", edit=_medium("homogeneous"),
              limited=_r(PPM_MEDIA, "ppm"), names=("fog", "homogeneous", "ball"),
              reference="volpath"),
        Entry("medium", "homogeneous", "sensor medium", edit=_medium("sensor"),
              limited=_r(PPM_MEDIA, "ppm"), names=("fog", "homogeneous", "sensor"),
              reference="volpath"),
        Entry("medium", "heterogeneous", "gridvolume, dielectric boundary", edit=_medium("heterogeneous"),
              limited=_r(PPM_MEDIA, "ppm"), names=("fog", "heterogeneous", "ball"),
              reference="volpath"),
        *[Entry("phase", p, "in a homogeneous medium", edit=_medium(p),
                limited=_r(PPM_MEDIA, "ppm"), names=("fog", "ball"), reference="volpath")
          for p in ("isotropic", "hg", "rayleigh")],
    ]


_TABLES: dict = {}


def table() -> list:
    """The support matrix's lines (built for the current variant: the fragments hold its
    transforms and bitmaps; a variant is set if none is)."""
    if mi.variant() is None:
        mi.set_variant("llvm_ad_rgb")
    v = mi.variant()
    if v not in _TABLES:
        _TABLES[v] = _build_table()
    return _TABLES[v]

CELL_CATEGORIES = ("shape", "bsdf", "texture", "spectrum")


def entries(category: str | None = None) -> list:
    return [e for e in table() if category is None or e.category == category]


def find(key: str) -> Entry:
    for e in table():
        if e.key == key:
            return e
    raise KeyError(key)


# ---------------------------------------------------------------------- docs/support.md
def markdown() -> str:
    head = ["| category | plugin | " + " | ".join(f"`{i}`" for i in INTEGRATORS) + " |",
            "|---|---|" + "---|" * len(INTEGRATORS)]
    reasons, rows = {}, []

    def cell(st, text):
        if st == SUPPORTED:
            return "yes"
        n = reasons.setdefault((st, text), len(reasons) + 1)
        label = {LIMITED: "limited", REFUSED: "refused", MITSUBA: "n/a", UNTESTED: "untested"}[st]
        return f"{label} [{n}]"
    for e in table():
        rows.append(f"| {e.category} | `{e.plugin}`{' (' + e.use + ')' if e.use else ''} | "
                    + " | ".join(cell(*e.status(i)) for i in INTEGRATORS) + " |")
    notes = [f"{n}. **{st}**: {text}" for (st, text), n in reasons.items()]
    counts = {}
    for e in table():
        st = e.status(INTEGRATORS[0])[0] if all(e.status(i)[0] == e.status(INTEGRATORS[0])[0]
                                                for i in INTEGRATORS) else "mixed"
        counts[st] = counts.get(st, 0) + 1
    summary = ", ".join(f"{v} {k}" for k, v in counts.items())
    return "\n".join([
        "# What pmint renders: the support matrix",
        "",
        "Generated by `python -m pmint.support --markdown > docs/support.md` from the table in",
        "`src/pmint/support.py`; `tests/test_support.py` renders every line with every integrator",
        "and with Mitsuba's `path` (`volpath` for the media lines: image or region means agree",
        "within the measured noise and the",
        "integrator's measured bias) or checks the refusal (an error naming the plugin, the scene",
        "object and the reason). Mitsuba 3.9, variant `llvm_ad_rgb`.",
        "",
        f"Lines: {len(table())} ({summary}; 'mixed': refused by some integrators only).",
        "",
        "**yes**: supported and tested. **limited**: supported with the stated limit. "
        "**refused**: the integrator raises an error with the reason. **n/a**: Mitsuba itself "
        "cannot render it in rgb/mono variants (loading or rendering fails, with `path` too). "
        "**untested**: no test scene yet (why). Every integrator renders media (issues 13 and "
        "14); the remaining refusals are what an integrator cannot estimate (each names its "
        "reason in the notes).",
        "",
        *head, *rows, "", "Notes:", "", *notes, ""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pmint.support", description=__doc__.split("\n")[0])
    ap.add_argument("--markdown", action="store_true", help="print docs/support.md")
    args = ap.parse_args(argv)
    if args.markdown:
        sys.stdout.write(markdown())
        return 0
    for e in table():
        print(f"{e.category:9s} {e.key:40s} " + " ".join(f"{i}={e.status(i)[0]}" for i in INTEGRATORS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
