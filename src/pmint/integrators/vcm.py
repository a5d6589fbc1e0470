"""Vertex connection and merging: one core for VCM, BDPT, BPM, light tracing and path tracing.

Georgiev, Křivánek, Davidovič and Slusallek 2012 ("Light transport simulation with vertex
connection and merging"; the same algorithm as Hachisuka, Pantaleoni and Jensen's UPS):
photon mapping's density estimate is read as a path sampling technique ("vertex merging"),
so bidirectional path tracing and photon mapping combine by multiple importance sampling.
The seed document's algorithm overview, per iteration:

1. trace N_L light sub-paths and store their non-delta vertices (the light vertex cache);
2. connect every light vertex to the camera (light tracing, splatted into the image);
3. build the hash grid over the light vertices;
4. trace one eye sub-path per pixel; at every non-delta vertex: connect to a light sample
   (next event estimation), connect to light vertices, merge with the light vertices
   within radius r (a range query), then continue by BSDF sampling.

MIS weights follow Georgiev's technical report "Implementing Vertex Connection and
Merging" (2012; "the report" below), with its running quantities dVCM, dVC and dVM kept
per sub-path vertex: equations (31)-(36) for their initialisation and update, (38)-(46)
for the partial weights of the techniques (merging 38-39, connection 40-41, eye path hits
the light 43, next event estimation 44-45, light tracing 46). η_VCM = π r² N_L is the merging normalisation.

Modes switch techniques on and off. The weights stay a partition of unity over the
techniques that are on, so every mode is unbiased except for merging:
    vcm   all techniques                       (the paper)
    bpt   hits, next events, light tracing, connections       (BDPT)
    bpm   hits and merging at every eye vertex                (bidirectional photon mapping)
    lt    light tracing only (plus emitters seen directly)    (Mitsuba's ptracer)
    pt    hits and next events (power heuristic)              (Mitsuba's path)
Switching is done with three factors in the recursion: c_vc (connections, light tracing),
c_nee (next event estimation) and c_vm (merging); the report's factors
misVmWeightFactor = Mis(η) c_vm and misVcWeightFactor = Mis(1/η) c_vc. One departure from
the report: dVM at the first light vertex uses Mis(1/η) even when connections are off, so
that bpm's merges and its eye-path hits on emitters share one partition of unity.

Departures and their reasons (each keeps the estimator unbiased, see the tests):
- Connections use a light vertex cache (Davidovič et al. 2014, "Progressive light transport
  simulation on the GPU"): each eye vertex connects to ``connections`` light vertices drawn
  uniformly from all vertices of the iteration, weighted by N_vertices / (N_L ·
  connections), instead of to every vertex of one light path. Its expectation is the
  report's connection estimator, the MIS weights are unchanged, and it vectorises (no
  per-path vertex lists, no loop of data-dependent length).
- Russian roulette is left out of the pdfs in the MIS weights (the report multiplies them by
  the continuation probability): any weights that sum to one are unbiased, and Mitsuba's
  BSDFs have no direction-independent continuation probability.
- The position pdf of next event estimation in the weights is the emitter's uniform area
  pdf 1/A (what light paths start with), whatever Mitsuba's ``sample_emitter_direction``
  actually uses (spheres sample their visible cone): the estimate itself divides by the
  true pdf, so the weights only lose some optimality.

Participating media: integrators/vcm_media.py, with the volume-measure pdfs of medium
vertices in the MIS quantities and point-point merging at medium vertices (Křivánek et al.
2014).

Iterations are independent given (seed, global iteration index): the radius of iteration i
(1-based) is r_i = r_1 i^((α-1)/2), and the result of a range of iterations is a mergeable
:class:`~pmint.partial.Partial` (with one layer per technique group).
"""
from __future__ import annotations

import logging
import math
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from ..params import Params
from ..scene_info import check_radius_precision, scene_features, scene_shapes
from ..search.grid import SCAN_HEAVY, HashGrid
from ..support import check_scene
from ..tracing.media import emitter_media, medium_table, sample_channel, scene_media, sensor_medium
from ..tracing.photons import SAFETY_MAX_DEPTH
from ..tracing.rays import surface_offset
from . import vcm_media as VM
from .vcm_media import Vertex
from .common import (RNG, Film, begin_render, iteration_count, plain_seed, seed_hash,
                     while_active)
from ..partial import Partial

#: Automatic merging radius: a disk that receives this many light paths' first hits per
#: iteration where they land evenly on the non-delta surfaces. Smaller than sppm's 16: VCM
#: merges at every eye vertex and connections carry what merging would blur, so the paper's
#: choice is a small radius (SmallVCM: 0.003 of the scene radius); 0.25 paths measured a good
#: trade on the Cornell box and the pool (merging cost grows with the vertices per query).
AUTO_RADIUS_PATHS = 0.25
AUTO_RADIUS_MAX = 0.05

log = logging.getLogger("pmint")

MODES = ("vcm", "bpt", "bpm", "lt", "pt")
HEURISTICS = ("power", "balance")
#: Technique groups: the extra images (AOVs) of ``techniques=true``, in channel order (the
#: last only in scenes with media).
LAYERS = ("light_tracing", "connection", "merging", "unidirectional", "volume_merging")
# Emitter kinds of the emitter table.
_AREA, _ENV, _DELTA_POS, _DELTA_DIR = 0, 1, 2, 3
_NO_PIXEL = 0xFFFFFFFF
_NO_RECORD = 0xFFFFFFFF
#: In scenes with glossy or diffuse transmission lobes, bit 31 of a light vertex's ``depth``
#: field says its BSDF has such a lobe (merging then keeps it to its own shape, _merge).
_TRANS_BIT = 0x80000000
_DEPTH_MASK = 0x7FFFFFFF
#: Non-delta transmission lobes.
_SMOOTH_TRANSMISSION = int(mi.BSDFFlags.GlossyTransmission) | \
    int(mi.BSDFFlags.DiffuseTransmission)
# Seed keys of an iteration's random streams.
_KEY_LIGHT, _KEY_EYE = 0x11A7, 0xE7E0


def vcm_auto_radius(scene: mi.Scene, n_light: int) -> float:
    """r_1 = sqrt(K A / (π N_L)), K = AUTO_RADIUS_PATHS, A the non-delta area, at most
    AUTO_RADIUS_MAX times the bounding-sphere radius (see ``sppm.auto_radius``)."""
    feat = scene_features(scene)
    cap = AUTO_RADIUS_MAX * feat.radius
    if feat.smooth_area <= 0:
        return cap
    return min(cap, math.sqrt(AUTO_RADIUS_PATHS * feat.smooth_area / (math.pi * n_light)))


def vcm_auto_volume_radius(scene: mi.Scene, n_light: int) -> float:
    """r_v1 = (K V / ((4/3) π N_L))^(1/3), K = AUTO_RADIUS_PATHS, V the volume of the scene's
    bounding box, at most AUTO_RADIUS_MAX times the bounding-sphere radius (the surface
    rule's counterpart for the ball of merging at medium vertices)."""
    feat = scene_features(scene)
    bb = scene.bbox()
    v = 1.0
    for i in range(3):
        v *= max(float(bb.max[i] - bb.min[i]), 1e-6 * max(feat.radius, 1e-30))
    cap = AUTO_RADIUS_MAX * feat.radius
    return min(cap, (AUTO_RADIUS_PATHS * v / (4.0 / 3.0 * math.pi * n_light)) ** (1.0 / 3.0))


# ---------------------------------------------------------------------- emitters

class EmitterTable:
    """Per emitter (index of ``scene.emitters()``): kind, selection pmf, and the pdfs the MIS
    weights need, as Dr.Jit arrays gathered by emitter index."""

    def __init__(self, scene: mi.Scene, radius: float, center, unit: float):
        emitters = scene.emitters()
        self.n = len(emitters)
        self.radius = radius          # of the disk infinite emitters' photons start from
        self.center = mi.ScalarPoint3f(center)
        kind, pick, pos_pdf, dir_pdf = [], [], [], []
        for i, em in enumerate(emitters):
            flags = int(em.flags())
            pick.append(float(scene.pdf_emitter(i)[0]) if self.n else 0.0)
            if flags & int(mi.EmitterFlags.Surface):
                kind.append(_AREA)
                pos_pdf.append(unit ** 2 / max(float(em.get_shape().surface_area()[0]), 1e-30))
                dir_pdf.append(0.0)
            elif flags & int(mi.EmitterFlags.DeltaPosition):
                kind.append(_DELTA_POS)
                pos_pdf.append(1.0)
                dir_pdf.append(self._probe_pdf(em))
            elif flags & int(mi.EmitterFlags.DeltaDirection):
                kind.append(_DELTA_DIR)
                pos_pdf.append(self._probe_pdf(em) * unit ** 2)
                dir_pdf.append(1.0)
            elif em.is_environment():
                kind.append(_ENV)
                pos_pdf.append((unit / radius) ** 2 / math.pi)
                dir_pdf.append(0.0)
            else:
                raise ValueError(f"vcm: emitter {em.class_name()} (flags {flags}) is not "
                                 "supported (area, point, spot, directional, constant, envmap are)")
        self.kinds = kind
        #: An environment emitter is present (eye paths that escape reach it).
        self.has_env = _ENV in kind
        #: An area emitter has a texture without sample_spectrum (VCM._delta_emission).
        from ..tracing.emission import unsampled_textures
        self.textured = any(k == _AREA and unsampled_textures(e) for k, e in zip(kind, emitters))
        self.kind = mi.UInt32(kind)
        self.pick = mi.Float(pick)
        self.pos_pdf = mi.Float(pos_pdf)
        self.dir_pdf = mi.Float(dir_pdf)
        # Emitter pointers are registry ids, not indices: a table from id to index.
        ids = dr.reinterpret_array(mi.UInt32, scene.emitters_dr())
        self.id_to_index = dr.zeros(mi.UInt32, int(dr.max(ids)[0]) + 1 if self.n else 1)
        dr.scatter(self.id_to_index, dr.arange(mi.UInt32, self.n), ids)
        dr.make_opaque(self.kind, self.pick, self.pos_pdf, self.dir_pdf, self.id_to_index)

    @staticmethod
    def _probe_pdf(em) -> float:
        """The constant pdf of a delta emitter's free sampling dimension, from the ratio of
        sample_direction's weight at distance 1 to sample_ray's: point and spot lights sample
        directions (sphere, cone; weights I(ω) and I(ω)/p(ω)), directional lights ray origins
        on a disk (weights E and E/p(x))."""
        ray, w = em.sample_ray(0.0, 0.5, mi.Point2f(0.5, 0.5), mi.Point2f(0.3, 0.6))
        it = dr.zeros(mi.Interaction3f)
        it.p = ray.o + ray.d
        _, wd = em.sample_direction(it, mi.Point2f(0.5, 0.5))
        a, b = float(dr.mean(wd, axis=None)[0]), float(dr.mean(w, axis=None)[0])
        return a / b if a > 0 and b > 0 else 1.0

    def index(self, ptr) -> mi.UInt32:
        return dr.gather(mi.UInt32, self.id_to_index, dr.reinterpret_array(mi.UInt32, ptr))

    def get(self, idx, active=True):
        g = lambda a: dr.gather(type(a), a, idx, active)
        return g(self.kind), g(self.pick), g(self.pos_pdf), g(self.dir_pdf)


# ---------------------------------------------------------------------- light vertices

class Records:
    """Per-vertex records of named fields stored as an array of structures: one flat
    ``mi.Float`` array, ``stride`` floats per record (integers and pointers by their bits),
    read and written as 4-float packets. A connection reads one random vertex: its fields
    then come from two cache lines instead of one per field array (measured: 15 % off the
    eye pass on the glass/mirror box)."""

    def __init__(self, fields: dict):
        self.fields = dict(fields)          # name -> type
        self.offset, k = {}, 0
        for name, tp in self.fields.items():
            self.offset[name] = k
            k += _n_floats(tp)
        self.stride = (k + 3) // 4 * 4
        self.data = None
        self.count = 0

    def __len__(self):
        return self.count

    def allocate(self, n: int):
        # Uninitialised: only the records written are read.
        self.data = dr.empty(mi.Float, n * self.stride)

    def store(self, values: dict, slot, active):
        comps = []
        for name, tp in self.fields.items():
            comps += _to_floats(values[name], tp)
        comps += [mi.Float(0.0)] * (self.stride - len(comps))
        q = self.stride // 4
        for c in range(q):
            dr.scatter(self.data, mi.Vector4f(*comps[4 * c:4 * c + 4]), slot * q + c, active)

    def load(self, names, idx, active=True) -> dict:
        """The fields ``names`` of records ``idx`` (only their packets are read)."""
        q = self.stride // 4
        packets = {}
        out = {}
        for name in names:
            tp, k = self.fields[name], self.offset[name]
            comps = []
            for i in range(k, k + _n_floats(tp)):
                c = i // 4
                if c not in packets:
                    packets[c] = dr.gather(mi.Vector4f, self.data, idx * q + c, active)
                comps.append(packets[c][i % 4])
            out[name] = _from_floats(comps, tp)
        return out

    def _cut(self, names):
        """The records of the fields up to the last packet holding one of ``names`` (default:
        all fields), without data, and their packets per record."""
        names = tuple(self.fields) if names is None else tuple(names)
        p = max((self.offset[k] + _n_floats(self.fields[k]) + 3) // 4 for k in names)
        out = Records({k: tp for k, tp in self.fields.items()
                       if self.offset[k] + _n_floats(tp) <= 4 * p})
        return out, p

    def place(self, dest, n: int, names=None) -> "Records":
        """``n`` records: record ``s`` of these at ``dest[s]`` (nowhere where ``dest[s]`` is
        _NO_RECORD), cut as :meth:`select` cuts. The inverse of select's gathers: one kernel
        that reads the packets in storage order and scatters them, measured 2.5-3.5x
        faster than gathering them in the new order (236 K records, /tmp micro-benchmark;
        random reads stall, random writes do not)."""
        out, p = self._cut(names)
        q = self.stride // 4
        k = dr.arange(mi.UInt32, self.count * p)
        s, c = k // p, k % p
        d = dr.gather(mi.UInt32, dest, s)
        out.data = dr.empty(mi.Float, n * out.stride)
        dr.scatter(out.data, dr.gather(mi.Vector4f, self.data, s * q + c), d * p + c,
                   d != _NO_RECORD)
        out.count = n
        dr.eval(out.data)
        return out

    def select(self, order, names=None) -> "Records":
        """Records ``order[i]`` at ``i`` (``dr.width(order)`` of them), cut after the last
        packet holding a field of ``names`` (default: all fields): one kernel of packet
        gathers and one packet scatter (a scatter per packet into one array took a kernel
        each)."""
        out, p = self._cut(names)
        q = self.stride // 4
        n = dr.width(order)
        k = dr.arange(mi.UInt32, n * p)
        src = dr.gather(mi.UInt32, order, k // p) * q + k % p
        out.data = dr.empty(mi.Float, n * out.stride)
        dr.scatter(out.data, dr.gather(mi.Vector4f, self.data, src), k)
        out.count = n
        dr.eval(out.data)
        return out


def _n_floats(tp) -> int:
    if tp is mi.Frame3f:
        return 9
    return dr.size_v(tp) if dr.size_v(tp) > 0 else 1


def _to_floats(value, tp) -> list:
    if tp is mi.Frame3f:
        return [value.s[i] for i in range(3)] + [value.t[i] for i in range(3)] + \
            [value.n[i] for i in range(3)]
    if dr.size_v(tp) > 0:
        return [mi.Float(value[i]) for i in range(dr.size_v(tp))]
    if tp is mi.Float:
        return [mi.Float(value)]
    bits = value if tp is mi.UInt32 else dr.reinterpret_array(mi.UInt32, value)
    return [dr.reinterpret_array(mi.Float, mi.UInt32(bits))]


def _from_floats(comps, tp):
    if tp is mi.Frame3f:
        return mi.Frame3f(mi.Vector3f(*comps[0:3]), mi.Vector3f(*comps[3:6]),
                          mi.Vector3f(*comps[6:9]))
    if dr.size_v(tp) > 0:
        return tp(*comps)
    if tp is mi.Float:
        return comps[0]
    bits = dr.reinterpret_array(mi.UInt32, comps[0])
    return bits if tp is mi.UInt32 else dr.reinterpret_array(tp, bits)


class LightVertices:
    """The stored (non-delta) light sub-path vertices of one iteration: per vertex a compact
    record (:class:`Records`) of what a connection's BSDF evaluation and the MIS weights
    read, not a whole SurfaceInteraction3f (storing one, 44 words with its derivatives,
    took a third of the light pass). ``wi`` is in world space (merging reads it so;
    connections take it to the shading frame). ``geometry`` names the fields of the
    interaction kept (:func:`_vertex_geometry`: the scene's BSDFs decide; default all of
    :attr:`GEOMETRY`); ``dp_du``, ``dp_dv`` are kept only for scenes whose BSDFs read them
    (bump and normal maps)."""
    #: Every geometry field; ``n_s`` (the shading normal alone, the frame rebuilt around it)
    #: stands in for ``sh_frame`` where no BSDF reads the tangents.
    GEOMETRY = ("p", "n", "sh_frame", "uv", "wi", "shape", "prim_index")
    PARTIALS = ("dp_du", "dp_dv")
    _TYPES = {"shape": mi.ShapePtr, "sh_frame": mi.Frame3f, "n_s": mi.Normal3f,
              "uv": mi.Point2f, "prim_index": mi.UInt32}

    def __init__(self, partials: bool = False, media: bool = False, geometry=None):
        self.geometry = self.GEOMETRY if geometry is None else tuple(geometry)
        # What merging reads first: the first three packets in RGB and mono (with
        # transmissive lobes the shape as well, next); not the position, which the grid's
        # query has read. Merging's copy of the records in grid order is then 48 B per
        # vertex instead of 64 (speed within noise: 0.99-1.01x, one-process A/B over three
        # scenes; bit-identical). Then what connections read too, then the rest.
        t = {"wi": mi.Vector3f, "n": mi.Normal3f, "beta": mi.Spectrum, "dvcm": mi.Float,
             "dvm": mi.Float, "depth": mi.UInt32}
        if "shape" in self.geometry:
            t["shape"] = self._TYPES["shape"]
        t["p"], t["dvc"] = mi.Point3f, mi.Float
        for name in ("sh_frame", "n_s", "uv", "prim_index"):
            if name in self.geometry:
                t[name] = self._TYPES[name]
        t["bsdf"] = mi.BSDFPtr
        if partials:
            t["dp_du"] = t["dp_dv"] = mi.Vector3f
        if media:
            # The medium of a medium vertex (of a surface vertex: the ray's side) and its
            # MIS factor σ_t (vcm_media.py); depth's VOL_BIT marks medium vertices.
            t["medium"], t["sig"] = mi.MediumPtr, mi.Float
        # The vertex's light path and its rank on it, read once after the light pass to put
        # the vertices in (path, depth) order: in RGB without media they fill the record's
        # last packet, written anyway (two arrays of their own measured 4 ms of the 74 ms
        # light kernel, Cornell box at 256²; /tmp A/B).
        t["path"], t["rank"] = mi.UInt32, mi.UInt32
        self.media = media
        self.records = Records(t)
        self.partials = partials
        #: Where vertex i (in (path, depth) order) is stored; None: at i.
        self.slot_of = None
        #: Merging's build (the light pass, with slot_of): the (path, depth) index of the
        #: vertex stored at each slot, and the positions (media: and depths) of the vertices
        #: in (path, depth) order, scattered there by the kernel that finds slot_of.
        self.rank = self.positions = self.depths = None

    def __len__(self):
        return len(self.records)

    @staticmethod
    def record(si: mi.SurfaceInteraction3f, bsdf: mi.BSDFPtr, partials: bool) -> dict:
        """The geometric part of a vertex's record, from its interaction (and its BSDF:
        stored, not looked up again through the shape by every connection); the store
        keeps the fields of its layout."""
        rec = {"p": si.p, "n": si.n, "sh_frame": si.sh_frame, "n_s": si.sh_frame.n, "uv": si.uv,
               "bsdf": bsdf, "wi": si.to_world(si.wi), "shape": si.shape,
               "prim_index": si.prim_index}
        if partials:
            rec["dp_du"], rec["dp_dv"] = si.dp_du, si.dp_dv
        return rec

    def load(self, names, idx, active=True) -> dict:
        """The fields ``names`` of vertices ``idx`` (in (path, depth) order)."""
        if self.slot_of is not None:
            idx = dr.gather(mi.UInt32, self.slot_of, idx, active)
        return self.records.load(names, idx, active)

    def select(self, order, names) -> Records:
        """The fields ``names`` of vertices ``order[i]`` as records ``i`` (with ``rank``:
        :meth:`Records.place`, each record written where it goes)."""
        if self.rank is not None:
            n = dr.width(order)
            where = dr.full(mi.UInt32, _NO_RECORD, len(self))
            dr.scatter(where, dr.arange(mi.UInt32, n), order)
            dest = dr.gather(mi.UInt32, where, self.rank)
            dr.eval(dest)
            return self.records.place(dest, n, names)
        if self.slot_of is not None:
            order = dr.gather(mi.UInt32, self.slot_of, order)
        return self.records.select(order, names)

    def interaction(self, idx, active=True, extra=()):
        """Vertices ``idx`` as surface interactions (what their BSDFs read), and the fields
        ``extra`` of their records. Fields the layout leaves out stay zero; with ``n_s``
        the shading frame is Frame3f(n_s), the tangents of which only anisotropic BSDFs
        (which keep the stored frame) would notice."""
        names = self.geometry + (self.PARTIALS if self.partials else ())
        rec = self.load(names + tuple(extra), idx, active)
        si = dr.zeros(mi.SurfaceInteraction3f)
        for name in names:
            if name == "n_s":
                si.sh_frame = mi.Frame3f(rec[name])
            else:
                setattr(si, name, rec[name])
        si.wi = si.to_local(si.wi)
        return si, rec


#: Mitsuba's textures that are one value (or spectrum) everywhere: a BSDF holding only these
#: reads no uv, shape or primitive. Any other texture counts as varying, whatever its
#: ``is_spatially_varying()`` says (``mesh_attribute`` says False, and reads all three).
_CONSTANT_TEXTURES = ("UniformSpectrum", "SRGBReflectanceSpectrum", "RegularSpectrum",
                      "IrregularSpectrum", "BlackBodySpectrum", "D65Spectrum")


def _vertex_geometry(scene, partials: bool, transmission: bool, bsdfs=None) -> tuple:
    """The geometry fields (:class:`LightVertices`) a light vertex's record needs in
    ``scene``: the shading frame's tangents only where a BSDF is anisotropic (else the
    shading normal, 3 floats instead of 9), uv and prim_index (and the shape) only where a
    BSDF has a texture other than a constant one (:data:`_CONSTANT_TEXTURES`; mesh
    attributes read shape and prim_index); the shape also where merging meets transmissive
    lobes (it compares shapes). Bump and normal maps (``partials``, or met anywhere in a
    BSDF's hierarchy), and BSDFs or textures written in Python, which may read any field,
    keep them all. Without tangents and uv a Cornell-box record is 24 floats instead of 32
    (six packets to write and to gather instead of eight: 2-6 % off a vcm or bdpt iteration
    at 256², kernel-history A/B in one process; test_vcm.py checks every BSDF, texture and
    spectrum line of the support matrix). ``bsdfs``: :func:`_scene_bsdfs` of the scene, if
    the caller has walked it already."""
    tangents = varying = bool(partials)
    for bsdf, objects in _scene_bsdfs(scene) if bsdfs is None else bsdfs:
        tangents |= mi.has_flag(bsdf.flags(), mi.BSDFFlags.Anisotropic)
        for obj in objects:
            if isinstance(obj, mi.Texture):
                varying |= type(obj) is not mi.Texture or obj.is_spatially_varying() or \
                    obj.class_name() not in _CONSTANT_TEXTURES
            elif _reads_partials(obj):
                tangents = varying = True          # written in Python, or a perturbed frame
    out = ("p", "n", "sh_frame" if tangents else "n_s", "wi")
    if varying or transmission:
        out += ("shape",)
    if varying:
        out += ("uv", "prim_index")
    return out


# ---------------------------------------------------------------------- the integrator

class VCM(mi.SamplingIntegrator):
    __doc__ = r"""
    .. _integrator-vcm:

    Vertex connection and merging (:monosp:`vcm`, :monosp:`bdpt`)
    --------------------------------------------------------------

    Georgiev et al. 2012. One iteration traces ``light_path_count`` light sub-paths and one
    eye sub-path per pixel and combines, by multiple importance sampling, the techniques of
    the chosen ``mode``. ``bdpt`` is this integrator with ``mode=bpt``.

    .. pluginparameters::

     * - mode
       - |string|
       - ``vcm`` (all techniques), ``bpt`` (bidirectional path tracing), ``bpm``
         (bidirectional photon mapping: merging at every eye vertex), ``lt`` (light
         tracing) or ``pt`` (path tracing with next event estimation). (Default: vcm)
     * - max_depth
       - |int|
       - Longest path in segments from the camera to the light (Mitsuba's meaning); -1 is
         unlimited (paths are then cut at 1024 segments, and counted). (Default: -1)
     * - rr_depth
       - |int|
       - Sub-path depth at which Russian roulette starts. (Default: 5)
     * - light_path_count
       - |int|
       - Light sub-paths per iteration; 0 is one per pixel. (Default: 0)
     * - radius
       - |float|
       - Merging radius r_1 of the first iteration, relative to the scene's bounding-sphere
         radius; 0 chooses it from the scene: a disk that receives ~0.25 light paths' first
         hits per iteration where they land evenly on the non-delta surfaces, at most 0.05.
         (Default: 0)
     * - radius_alpha
       - |float|
       - α in (0, 1) of the schedule r_i = r_1 i^((α-1)/2) (at medium vertices
         r_i = r_1 i^((α-1)/3), the 3D kernel's). (Default: 0.75)
     * - volume_radius
       - |float|
       - Merging radius at medium vertices (a ball) in the first iteration, relative to the
         scene's bounding-sphere radius; 0 chooses it: a ball that would hold ~0.25 light
         paths if they filled the scene's bounding box evenly, at most 0.05. (Default: 0)
     * - connections
       - |int|
       - Light vertices each eye vertex connects to (drawn uniformly from the iteration's
         light vertex cache). (Default: 1)
     * - merge_rate
       - |float|
       - vcm mode: probability of merging at an eye vertex not reached through a delta
         bounce (weight 1/rate: unbiased); after a delta bounce the eye path always merges,
         and bpm always merges. Merging costs
         a range query per vertex and carries little where connections work (diffuse
         scenes), much where they cannot (S D S paths). (Default: 0.25)
     * - heuristic
       - |string|
       - MIS heuristic: ``power`` (β = 2) or ``balance``. (Default: power)
     * - iterations
       - |int|
       - Iterations; 0 takes ``spp`` of ``mi.render`` (or the sensor's sample count),
         -1 runs until ``timeout``. (Default: 0)
     * - timeout
       - |float|
       - Time budget in seconds (-1: none); no iteration starts that would end past it if it
         took as long as the slowest so far. (Default: -1)
     * - techniques
       - |bool|
       - Also output one image per technique group, MIS-weighted, as film channels (AOVs)
         ``light_tracing.R/G/B``, ``connection.*``, ``merging.*`` (at surfaces),
         ``unidirectional.*`` (emitter hits and next event estimation),
         ``volume_merging.*`` (at medium vertices); they add up to the image.
         (Default: false)
     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. (Default: false)

    Supported: any Mitsuba BSDF (delta lobes are never connected or merged), area, point,
    spot, directional, constant and environment-map emitters, the ``perspective`` sensor
    (pinhole; other sensors are refused). Participating media (``homogeneous``,
    ``heterogeneous``, any phase function, bounded by ``null`` or other surfaces, the sensor
    inside one or not), in every mode: medium vertices on both sub-paths, transmittance on
    every connection, merging at medium vertices in a ball of radius ``volume_radius``
    (integrators/vcm_media.py). The image is developed per pixel with a box
    filter (light tracing splats into the pixel its ray hits), whatever the film's filter.
    :attr:`stats` says what the last render did (``light_vertex_bytes``: the memory of one
    light vertex, its record and its camera splat, the splat alone in mode lt);
    :attr:`partial` holds its mergeable result (:meth:`render_partial` renders a range of
    global iterations).

    .. tabs::

        .. code-tab:: xml

            <integrator type="vcm">
                <string name="mode" value="vcm"/>
                <float name="radius_alpha" value="0.75"/>
            </integrator>

        .. code-tab:: python

            {'type': 'vcm', 'mode': 'vcm', 'max_depth': 8}
    """
    NAME = "vcm"
    DEFAULT_MODE = "vcm"
    #: First size of the light vertex buffer, per light path; it grows (the light pass is
    #: traced again) when it overflows.
    INITIAL_CAPACITY = 4

    def __init__(self, props=None):
        props = mi.Properties() if props is None else props
        super().__init__(props)
        p = Params(props, self.NAME, legacy=True)   # + Mitsuba 0.6 names
        self.mode = p.choice("mode", self.DEFAULT_MODE, MODES)
        self.max_depth = p.int("max_depth", -1, 1, allow_infinite=True)
        self.rr_depth = p.int("rr_depth", 5, 1)
        self.light_path_count = p.int("light_path_count", 0, 0)
        self.radius = p.float("radius", 0.0, 0.0)
        self.radius_alpha = p.float("radius_alpha", 0.75, 0.0, 1.0, min_open=True, max_open=True)
        self.volume_radius = p.float("volume_radius", 0.0, 0.0)
        self.connections = p.int("connections", 1, 1, 64)
        self.merge_rate = p.float("merge_rate", 0.25, 0.0, 1.0, min_open=True)
        self.heuristic = p.choice("heuristic", "power", HEURISTICS)
        self.iterations = p.int("iterations", 0, 0, allow_infinite=True)
        self.timeout = p.float("timeout", -1.0)
        self.techniques = p.bool("techniques", False)
        self.hide_emitters = p.bool("hide_emitters", False)
        p.finish()
        if self.NAME == "bdpt" and self.mode != "bpt":
            raise p.error("mode", f"of bdpt is 'bpt' (use the vcm plugin for mode '{self.mode}')")
        if not (self.timeout == -1.0 or self.timeout > 0):
            raise p.error("timeout", f"must be > 0 seconds or -1 (none), got {self.timeout}")
        if self.iterations == -1 and self.timeout <= 0:
            raise p.error("iterations", "-1 (unlimited) needs a timeout > 0")
        m = self.mode
        self.c_vc = 1.0 if m in ("vcm", "bpt") else 0.0     # connections, light tracing
        self.c_nee = 1.0 if m in ("vcm", "bpt", "pt") else 0.0
        self.c_vm = 1.0 if m in ("vcm", "bpm") else 0.0
        self.light_paths = m != "pt"
        #: ``callback(iteration, snapshot, stats)`` after every iteration (False stops).
        self.callback = None
        self.stats: dict = {}
        self.partial: Partial | None = None

    def mis(self, x):
        return dr.square(x) if self.heuristic == "power" else x

    @property
    def _stores_vertices(self) -> bool:
        """Whether the light pass keeps its vertices (connections or merging read them)."""
        return bool(self.c_vc or self.c_vm)

    @property
    def _light_traces(self) -> bool:
        """Whether light sub-paths splat into the image through camera connections (bpt,
        vcm, lt): the splats go to the light pass's buffer (:meth:`_light_pass`)."""
        return bool(self.c_vc or self.mode == "lt")

    # ------------------------------------------------------------------ entry points
    def aov_names(self):
        if not self.techniques:
            return []
        return [f"{name}.{c}" for name in self._layer_names() for c in "RGB"]

    def _layer_names(self):
        """The technique groups of the scene rendered last (merging at medium vertices only
        in media)."""
        return LAYERS if getattr(self, "_media", False) else LAYERS[:-1]

    def render(self, scene: mi.Scene, sensor=0, seed=0, spp: int = 0,
               develop: bool = True, evaluate: bool = True):
        sensor = begin_render(scene, sensor)
        n = iteration_count(self.iterations, sensor, spp)
        with dr.suspend_grad():
            film = Film(sensor)
            self._run(scene, film, plain_seed(seed), 0, n)
            return self._develop(film)

    def render_partial(self, scene: mi.Scene, sensor=0, seed: int = 0,
                       first_iteration: int = 0, iterations: int | None = None) -> Partial:
        """Global iterations ``first_iteration`` ... of ``seed`` as a mergeable
        :class:`~pmint.partial.Partial` (layers: the technique groups)."""
        if first_iteration < 0:
            raise ValueError(f"{self.NAME}: first_iteration must be >= 0, got {first_iteration}")
        sensor = begin_render(scene, sensor)
        n = iteration_count(self.iterations if iterations is None else iterations, sensor)
        with dr.suspend_grad():
            self._run(scene, Film(sensor), plain_seed(seed), int(first_iteration), n)
        return self.partial

    # ------------------------------------------------------------------ setup
    def _check_sensor(self, sensor):
        desc = str(sensor)
        if not desc.startswith("PerspectiveCamera") or sensor.needs_aperture_sample():
            kind = desc.split("[", 1)[0]
            raise ValueError(f"{self.NAME}: sensor {kind} is not supported (only the pinhole "
                             "'perspective' sensor: light tracing and the MIS weights need its "
                             "importance function)")

    def radius_at(self, r1: float, iteration: int, dim: int = 2) -> float:
        """r_i = r_1 i^((α-1)/2), iteration i 1-based (the issue's and SmallVCM's schedule);
        ``dim`` 3: r_1 i^((α-1)/3), the volume kernel's (Knaus & Zwicker 2011: the kernel's
        measure r^dim shrinks as i^(α-1))."""
        return r1 * iteration ** ((self.radius_alpha - 1.0) / dim)

    # ------------------------------------------------------------------ the loop
    def _run(self, scene, film: Film, seed: int, first: int, n_max: int | None):
        check_scene(scene, film.sensor, self.NAME)
        self._check_sensor(film.sensor)
        t0 = time.perf_counter()
        deadline = t0 + self.timeout if self.timeout > 0 else None
        feat = scene_features(scene)
        n_px = film.n_pixels
        n_light = self.light_path_count or n_px
        r1 = (self.radius * feat.radius) if self.radius > 0 else vcm_auto_radius(scene, n_light)
        warned_precision = False
        self._unit = feat.radius if feat.radius > 0 else 1.0
        self._emitters = EmitterTable(scene, feat.radius * 1.01, feat.center, self._unit) \
            if feat.n_emitters else None
        self._table_size = None
        if getattr(self, "_buffer_for", None) != n_light:
            # (kept from an earlier render of as many paths: no pass traced twice)
            self._capacity = None
            self._buffer_for = n_light
        bsdfs = list(_scene_bsdfs(scene))   # (one walk of the BSDF hierarchies for both)
        self._partials = _reads_uv_partials(scene, bsdfs)
        self._transmission = _has_smooth_transmission(scene)
        self._geometry = _vertex_geometry(scene, self._partials, self._transmission, bsdfs)
        self._media = scene_media(scene)
        self._center = mi.ScalarPoint3f(feat.center)
        rv1 = None
        if self._media:
            self._emitter_media = medium_table(emitter_media(scene) + [None])
            if self.c_vm:
                rv1 = (self.volume_radius * feat.radius) if self.volume_radius > 0 else \
                    vcm_auto_volume_radius(scene, n_light)
                if not rv1 > 0:
                    raise ValueError(
                        f"{self.NAME}: the scene has no size to choose a merging radius from "
                        "(no shape: a light in an unbounded medium): set 'volume_radius' and "
                        "'radius' (relative to a scene radius of 1), or use mode 'bpt'")
        self._table_size_v = None
        nch = dr.size_v(mi.Spectrum)
        acc = {k: dr.zeros(mi.Spectrum, n_px) for k in ("sum", "sq", *LAYERS)}
        dr.make_opaque(*acc.values())
        times, done, stopped_by = [], 0, "iterations"
        counts = {"light_vertices": 0, "paths_capped": 0, "nonfinite_dropped": 0,
                  "passes_retraced": 0}
        # Bytes a light vertex takes: its record (where connections or merging read it) and
        # its camera splat (4 floats, wherever light tracing splats: mode lt keeps only it).
        vertex_bytes = (4 * LightVertices(self._partials, bool(self._media),
                                          self._geometry).records.stride
                        if self._stores_vertices else 0) + (16 if self._light_traces else 0)
        while n_max is None or done < n_max:
            t_it = time.perf_counter()
            it = first + done
            r = self.radius_at(r1, it + 1)
            rv = self.radius_at(rv1, it + 1, 3) if rv1 is not None else None
            if self.c_vm and not warned_precision:
                warned_precision = check_radius_precision(feat, self.NAME, "merging radius", r)
            layers = self._iteration(scene, film, seed, it, n_light, r, counts, rv)
            x = layers["light_tracing"] + layers["connection"] + layers["merging"] + \
                layers["unidirectional"] + layers["volume_merging"]
            # One non-finite sample would poison the pixel's sums for good: drop it, count it.
            bad = ~dr.all(dr.isfinite(x), axis=0)
            n_bad = dr.count(bad)
            for k in LAYERS:
                acc[k] = acc[k] + dr.select(bad, 0.0, layers[k])
            x = dr.select(bad, 0.0, x)
            acc["sum"], acc["sq"] = acc["sum"] + x, acc["sq"] + dr.square(x)
            dr.make_opaque(*acc.values())    # one kernel for all (one each: 7 kernels, 2.4 ms)
            counts["nonfinite_dropped"] += int(n_bad[0])
            done += 1
            dr.sync_thread()
            now = time.perf_counter()
            times.append(now - t_it)
            self.stats = {"integrator": self.NAME, "mode": self.mode, "iterations": done,
                          "first_iteration": first, "seed": seed, "light_paths": n_light,
                          "radius": r, "initial_radius": r1, **counts,
                          "light_vertex_bytes": vertex_bytes, "time_s": now - t0,
                          **({"volume_radius": rv, "initial_volume_radius": rv1}
                             if rv1 is not None and self.c_vm else {}),
                          "iteration_times_s": times, "stopped_by": stopped_by}
            log.info("%s: iteration %d%s, radius %.4g, %.3f s (total %.2f s)", self.NAME, done,
                     "" if n_max is None else f"/{n_max}", r, times[-1], now - t0)
            if self.callback is not None and self.callback(
                    done, lambda: self._develop(film, acc, done), self.stats) is False:
                stopped_by = "callback"
                break
            if deadline is not None and now + max(times) > deadline:
                stopped_by = "timeout"
                break
        self.stats["stopped_by"] = stopped_by
        if counts["nonfinite_dropped"]:
            log.warning("%s: %d pixel samples with a non-finite value dropped", self.NAME,
                        counts["nonfinite_dropped"])
        shape = (int(film.size[1]), int(film.size[0]), nch)
        to_np = lambda a: np.array(a, dtype=np.float64).reshape(nch, -1).T.reshape(shape)
        self.partial = Partial(
            to_np(acc["sum"]), to_np(acc["sq"]), done, [(seed, first, done)],
            {"integrator": self.NAME, "mode": self.mode, "light_paths": n_light,
             "initial_radius": r1, "radius_alpha": self.radius_alpha,
             **({"initial_volume_radius": rv1} if rv1 is not None and self.c_vm else {}),
             "max_depth": self.max_depth, "rr_depth": self.rr_depth,
             "connections": self.connections, "heuristic": self.heuristic,
             "merge_rate": self.merge_rate,
             "hide_emitters": self.hide_emitters, "shape": shape},
            {k: to_np(acc[k]) for k in self._layer_names()})
        self._acc, self._done = acc, done

    # ------------------------------------------------------------------ one iteration
    def _iteration(self, scene, film, seed, it, n_light, r, counts, rv=None):
        n_px = film.n_pixels
        eta = math.pi * r * r * n_light
        # The MIS quantities are in units of the scene radius (dVCM holds area pdfs: length²,
        # squared again by the power heuristic): in world units a scene of size 1e4 gave
        # terms of 1e32 and their inverses flushed to zero in float32.
        eta_u = eta / self._unit ** 2
        if eta <= 0 and self.c_vm:
            raise ValueError(f"{self.NAME}: the scene has no size to choose a merging radius "
                             "from (no shape): set 'radius' (relative to a scene radius of 1), "
                             "or use mode 'bpt'")
        # (no merging and no radius, a scene without shapes: the factors only dVM reads)
        inv_eta_u = 1.0 / eta_u if eta > 0 else 0.0
        mis = self.mis
        # The report's (and SmallVCM's) misVmWeightFactor and misVcWeightFactor, with the modes'
        # switches; opaque: they change every iteration.
        self._f = {
            "vm": dr.opaque(mi.Float, float(mis(eta_u)) * self.c_vm),
            "vc": dr.opaque(mi.Float, float(mis(inv_eta_u)) * self.c_vc),
            "hit_vm": dr.opaque(mi.Float, float(mis(inv_eta_u))),
            "norm_vm": dr.opaque(mi.Float, 1.0 / eta if eta > 0 else 0.0),   # (world units)
            "inv_L2": dr.opaque(mi.Float, 1.0 / self._unit ** 2),
            "L2": dr.opaque(mi.Float, self._unit ** 2),
            "r": dr.opaque(mi.Float, r),
            "n_light": dr.opaque(mi.Float, float(n_light)),
            "n_px": dr.opaque(mi.Float, float(n_px)),
            "unit": dr.opaque(mi.Float, self._unit),
        }
        if rv is not None:
            # Merging at medium vertices: η_v = (4/3) π r_v³ N_L (volume measure, in units
            # of the scene radius cubed as every volume pdf of the MIS quantities).
            eta_v = 4.0 / 3.0 * math.pi * rv ** 3 * n_light
            eta_vu = eta_v / self._unit ** 3
            self._f.update({
                "vm_v": dr.opaque(mi.Float, float(mis(eta_vu)) * self.c_vm),
                "vc_v": dr.opaque(mi.Float, float(mis(1.0 / eta_vu)) * self.c_vc),
                "norm_vm_v": dr.opaque(mi.Float, 1.0 / eta_v),
                "r_v": dr.opaque(mi.Float, rv),
            })
        elif self._media:
            # No merging (bpt, pt, lt): its factors vanish (vc only enters dVM, unused then).
            self._f.update({"vm_v": dr.opaque(mi.Float, 0.0), "vc_v": dr.opaque(mi.Float, 0.0)})
        layers = {k: dr.zeros(mi.Spectrum, n_px) for k in LAYERS}
        dr.make_opaque(*layers.values())
        verts = LightVertices()
        em = self._emitters
        if self.light_paths and em is not None:
            verts = self._light_pass(scene, film, seed_hash(seed, it, _KEY_LIGHT), n_light,
                                     layers, counts)
        grid = self._grid_v = None
        if self.c_vm and len(verts):
            if self._table_size is None:
                self._table_size = max(2 * len(verts), 1024)
            all_verts = dr.arange(mi.UInt32, len(verts))
            rec = {"p": verts.positions, "depth": verts.depths}
            surf = all_verts
            if self._media:
                # Surface and medium vertices merge apart (a disk and a ball): a grid each.
                # The ball's only within VM.MERGE_REACH scene radii of the scene (a sub-path
                # in haze collides ~1e4 units away: the grid could not span that).
                vol = (rec["depth"] & VM.VOL_BIT) != 0
                surf = dr.compress(~vol)
                vols = dr.compress(vol & self._mergeable(rec["p"]))
                if dr.width(vols):
                    if self._table_size_v is None:
                        self._table_size_v = max(2 * dr.width(vols), 1024)
                    self._grid_v = HashGrid(dr.gather(mi.Point3f, rec["p"], vols), 2.0 * rv,
                                            table_size=self._table_size_v)
                    self._sorted_v = verts.select(
                        dr.gather(mi.UInt32, vols, self._grid_v.order),
                        ("wi", "beta", "dvcm", "dvm", "depth"))
            if dr.width(surf):
                grid = HashGrid(dr.gather(mi.Point3f, rec["p"], surf) if self._media else rec["p"],
                                2.0 * r, table_size=self._table_size)
                # What merging reads, in the grid's order (a cell's vertices are contiguous).
                merge_fields = ("wi", "n", "beta", "dvcm", "dvm", "depth") + \
                    (("shape",) if self._transmission else ())
                order = dr.gather(mi.UInt32, surf, grid.order) if self._media else grid.order
                self._sorted = verts.select(order, merge_fields)
            # (the eye pass reads the records through slot_of only)
            verts.rank = verts.positions = verts.depths = rec = None
        # (in lt mode too: its eye paths see the emitters directly)
        self._eye_pass(scene, film, seed_hash(seed, it, _KEY_EYE), it, seed, verts, grid, layers)
        counts["light_vertices"] += len(verts)
        return layers

    # ------------------------------------------------------------------ light sub-paths
    def _start_light(self, scene, rng, n):
        """Light sub-path origins: (ray, β, dVCM, dVC, dVM, infinite, active, the vertex's
        position, the emitter's index) per lane (report eq. 31-33)."""
        em = self._emitters
        mis = self.mis
        idx, w_pick, _ = scene.sample_emitter(rng.next_1d())
        ptr = dr.gather(mi.EmitterPtr, scene.emitters_dr(), idx)
        kind, pick, pos_pdf, dir_pdf = em.get(idx)
        s2, s3 = rng.next_2d(), rng.next_2d()
        wav = dr.zeros(mi.Color0f) if not mi.is_spectral else None
        # ---------------------- area emitters: uniform position, cosine direction
        area = kind == _AREA
        ps, _ = ptr.sample_position(0.0, s2, area)
        local = mi.warp.square_to_cosine_hemisphere(s3)
        si0 = dr.zeros(mi.SurfaceInteraction3f, n)
        si0.p, si0.n, si0.uv, si0.time = ps.p, ps.n, ps.uv, ps.time
        si0.sh_frame = mi.Frame3f(ps.n)
        si0.wi = local
        if wav is not None:
            si0.wavelengths = wav
        le_area = ptr.eval(si0, area)
        cos_area = local.z
        ray_area = _spawn(si0, si0.sh_frame.to_world(local))
        beta_area = le_area * dr.pi / dr.maximum(ps.pdf, 1e-30)   # L_e cos / (p_A cos/π)
        # ---------------------- environment: direction from the emitter, origin on a disk
        env = kind == _ENV
        it = dr.zeros(mi.Interaction3f, n)
        it.p = mi.Point3f(em.center)
        ds, w_dir = ptr.sample_direction(it, s2, env)
        frame = mi.Frame3f(ds.d)
        disk = mi.warp.square_to_uniform_disk_concentric(s3) * em.radius
        o_env = it.p + ds.d * em.radius + frame.to_world(mi.Vector3f(disk.x, disk.y, 0.0))
        ray_env = mi.Ray3f(o_env, -ds.d)
        beta_env = w_dir * (math.pi * em.radius ** 2)              # (L_e / p_ω) / p_disk
        # ---------------------- delta emitters: Mitsuba's own emission sampling
        delta = (kind == _DELTA_POS) | (kind == _DELTA_DIR)
        ray_d, beta_d = self._delta_emission(scene, ptr, idx, rng.next_1d(), s2, s3, delta, n)
        # ---------------------- combine
        ray = mi.Ray3f(ray_d)
        ray.o = dr.select(area, ray_area.o, dr.select(env, ray_env.o, ray_d.o))
        ray.d = dr.select(area, ray_area.d, dr.select(env, ray_env.d, ray_d.d))
        ray.maxt = dr.largest(mi.Float)
        beta = dr.select(area, beta_area, dr.select(env, beta_env, beta_d)) * w_pick
        # Pdfs of the report's Emit(): emission (position x direction) and direct sampling
        # (position, in the measure next event estimation uses), both with the pick pmf.
        pdf_emit = pick * dr.select(area, pos_pdf * cos_area * dr.inv_pi,
                                    dr.select(env, ds.pdf * pos_pdf, pos_pdf * dir_pdf))
        pdf_direct = pick * dr.select(area, pos_pdf, dr.select(env, ds.pdf, 1.0))
        cos_light = dr.select(area, cos_area, 1.0)
        ok = (pdf_emit > 0) & (dr.max(beta, axis=0) > 0) & dr.all(dr.isfinite(beta), axis=0)
        dvcm = mis(pdf_direct / pdf_emit)                                  # eq. 31
        dvc = dr.select(delta, 0.0, mis(cos_light / pdf_emit))             # eq. 32
        dvm = dvc * self._f["hit_vm"]                                      # eq. 33 (see above)
        infinite = env | (kind == _DELTA_DIR)
        origin = dr.select(area, ps.p, ray.o)    # the vertex itself, not the offset ray origin
        return ray, beta, dvcm, dvc, dvm, infinite, ok, origin, idx

    def _delta_emission(self, scene, ptr, idx, u1, s2, s3, delta, n):
        """(ray, weight) of ``sample_ray`` at the lanes of delta emitters. One call per delta
        emitter of the scene (inlined in the kernel; as tracing/emission.py) where they are
        at most emission.PER_EMITTER_MAX or an area emitter has a texture without
        ``sample_spectrum``: a vectorised call through ``ptr`` traces the ``sample_ray`` of
        every emitter alive in the process, and an area emitter's calls
        ``Texture::sample_spectrum`` (Mitsuba: "not implemented!" for ``checkerboard``).
        Area emitters never go through ``sample_ray`` here (_start_light samples them)."""
        from ..tracing.emission import PER_EMITTER_MAX
        emitters = scene.emitters()
        deltas = [i for i, k in enumerate(self._emitters.kinds) if k in (_DELTA_POS, _DELTA_DIR)]
        if len(deltas) > PER_EMITTER_MAX and not self._emitters.textured:
            return ptr.sample_ray(0.0, u1, s2, s3, delta)
        ray = dr.zeros(mi.Ray3f, n)
        beta = dr.zeros(mi.Spectrum, n)
        for i in deltas:
            mine = delta & (idx == i)
            ray_i, beta_i = emitters[i].sample_ray(0.0, u1, s2, s3, mine)
            ray = mi.Ray3f(dr.select(mine, ray_i.o, ray.o), dr.select(mine, ray_i.d, ray.d),
                           ray.maxt, ray.time, ray.wavelengths)
            beta = dr.select(mine, beta_i, beta)
        return ray, beta

    def _light_pass(self, scene, film, seed, n_light, layers, counts) -> LightVertices:
        """Trace the light sub-paths as ONE symbolic loop: connect each non-delta vertex to
        the camera (light tracing, splatted into the image after the loop) and store it.

        Vertices (and their light-tracing splats; in mode lt, which stores no vertex, the
        splats alone) go to a preallocated buffer through an atomic counter; when it
        overflows, the pass is traced again with a larger buffer (its random numbers depend
        only on the seed, so it is the same pass). The stored vertices are then put in (path, depth)
        order, each path's at the prefix sum of the vertex counts of the paths before it (no
        sort): the counter's order depends on thread timing, and the light vertex cache
        must not, or a re-run of an iteration would not reproduce it."""
        store = self._stores_vertices
        cap = self._capacity or math.ceil(self.INITIAL_CAPACITY * n_light)
        for _attempt in range(4):
            verts, n_stored, capped = self._trace_light(scene, film, seed, n_light, layers,
                                                        store, cap)
            if n_stored <= cap:
                break
            cap = int(n_stored * 1.25) + 16
            counts["passes_retraced"] += 1
            log.debug("%s: light vertex buffer grown to %d", self.NAME, cap)
            layers["light_tracing"] = dr.zeros(mi.Spectrum, film.n_pixels)
            dr.make_opaque(layers["light_tracing"])
        else:
            raise RuntimeError(f"{self.NAME}: light vertex buffer kept overflowing")
        # The next iteration starts with room for a bit more than this one needed, and keeps
        # the size (a new size would not recompile: the buffers are opaque).
        self._capacity = max(cap, int(n_stored * 1.1) + 16) if self._capacity is None \
            else max(self._capacity, cap)
        counts["paths_capped"] += capped
        return verts

    def _trace_light(self, scene, film, seed, n_light, layers, store, cap):
        mis, f = self.mis, self._f
        media = self._media
        rng = RNG(n_light, seed)
        ray, beta, dvcm, dvc, dvm, infinite, active, origin, em_idx = self._start_light(
            scene, rng, n_light)
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        sensor = film.sensor
        w_img, h_img = (int(c) for c in film.size)
        crop = mi.Vector2f(film.film.crop_offset())
        light_img = layers["light_tracing"]
        do_lt = self._light_traces
        # Light tracing's splats are kept (value, pixel) at the vertex's slot and added to
        # the image after the loop in an order-independent sum (_add_in_any_order), so the
        # same seed gives the same image; in mode lt too, which stores no vertex (its splats
        # added by atomics inside the loop differed by an ulp between re-renders).
        buffered = store or do_lt
        md = self.max_depth
        # A light vertex at depth d (segments from the light) needs d + 1 <= max_depth to
        # reach the camera; the sub-path continues while the next vertex can.
        max_d = dr.opaque(mi.UInt32, SAFETY_MAX_DEPTH if md == -1 else md - 1)
        rr_depth = dr.opaque(mi.UInt32, self.rr_depth)
        counter = dr.zeros(mi.UInt32, 1)
        dr.make_opaque(counter)
        if store:
            buf = LightVertices(self._partials, bool(media), self._geometry)
            buf.records.allocate(cap)
        if do_lt:
            splats = dr.empty(mi.Float, 4 * cap)    # light tracing: value, pixel
        cap_op = dr.opaque(mi.UInt32, cap)
        if media:
            # The medium each light path starts in (its emitter's) and its colour channel.
            medium0 = dr.gather(mi.MediumPtr, self._emitter_media, em_idx)
            channel = sample_channel(rng.next_1d(), media.spectral) if media.spectral else None

        def body(depth, active, capped, ray, beta, dvcm, dvc, dvm, pid, n_path, pcg, prev_p,
                 *med):
            r = RNG.__new__(RNG)
            r.pcg = pcg
            beta_in = beta
            si, bsdf, v, valid, ray_in, seg, ch, medium = self._arrive(scene, ray, active, med,
                                                                       r.pcg)
            smooth_lobe = mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            if media:
                vol = v.vol
                beta = dr.select(active, beta * seg.weight, beta) * VM.scattering(seg)
                smooth_lobe |= vol
            smooth = valid & smooth_lobe
            # ---------------------- MIS update at the hit (eq. 34-36; media: vcm_media.py)
            cos_in = v.c(ray_in.d)
            # Distances between the vertices, not si.t: a ray starts off its surface by
            # ~1e-4 (1 + |p|), 0.9 units at 1e4 from the origin, and MIS weights computed from
            # such lengths did not sum to one there.
            g = dr.select(infinite & (depth == 1), 1.0,
                          mis(dr.squared_norm(v.p - prev_p) * f["inv_L2"]))
            if media:
                g = g / mis(VM.tr_mis(seg.tau))
            inv_cos = 1.0 / mis(dr.maximum(cos_in, 1e-12))
            dvcm, dvc, dvm = dvcm * g * inv_cos, dvc * inv_cos, dvm * inv_cos
            # ---------------------- store the vertex
            if buffered:
                slot = dr.scatter_inc(counter, mi.UInt32(0), smooth)
                ok = smooth & (slot < cap_op)
            if store:
                depth_rec = depth
                if self._transmission:
                    depth_rec = dr.select(_smooth_transmissive(bsdf), depth | _TRANS_BIT, depth)
                rec = {**LightVertices.record(si, bsdf, self._partials), "beta": beta, "dvcm": dvcm,
                       "dvc": dvc, "dvm": dvm, "depth": depth_rec, "path": pid, "rank": n_path}
                if media:
                    wi = -ray_in.d
                    fr = mi.Frame3f(wi)
                    sh = si.sh_frame
                    rec.update({
                        "p": v.p, "wi": dr.select(vol, wi, rec["wi"]),
                        "n": dr.select(vol, mi.Normal3f(0.0), si.n),
                        "sh_frame": mi.Frame3f(dr.select(vol, fr.s, sh.s), dr.select(vol, fr.t, sh.t),
                                               dr.select(vol, fr.n, sh.n)),
                        "n_s": dr.select(vol, fr.n, sh.n),
                        "depth": dr.select(vol, depth_rec | VM.VOL_BIT, depth_rec),
                        "medium": medium, "sig": v.sig})
                buf.records.store(rec, slot, ok)
                n_path = dr.select(ok, n_path + 1, n_path)
            go = valid & (depth < max_d)
            sampled = None
            # ---------------------- connect to the camera (light tracing, eq. 46)
            if do_lt:
                cam = mi.Bool(smooth)
                ds, w_sens = sensor.sample_direction(v.interaction() if media else si,
                                                     r.next_2d(), cam)
                cam &= ds.pdf > 0
                # f and the reverse pdf towards the camera; without media the scattering
                # sample too, in the same BSDF call (its random numbers are the next ones
                # either way; with media the shadow's free flights draw first).
                (q_cam,), sampled = v.queries(
                    ctx, [(ds.d, cam, cam & (dvc > 0) & (self.mode != "lt"))],
                    None if media else (r.next_1d(), r.next_2d(), go))
                f_l = q_cam[0]
                pix = mi.Vector2i(dr.floor(ds.uv - crop))
                cam &= (pix.x >= 0) & (pix.y >= 0) & (pix.x < w_img) & (pix.y < h_img)
                cos_l = v.c(ds.d)
                if media:
                    # Transmittance to the lens; T̃ in the camera's pdf (vcm_media.py).
                    o = v.origin(ds.d)
                    tr, tau = VM.shadow(scene, o, ds.d, dr.norm(ds.p - o) * (1.0 - 1e-5),
                                        v.medium_towards(ds.d), r.pcg, ch, cam,
                                        media.heterogeneous)
                    cos_l = cos_l * VM.tr_mis(tau)
                # The sensor's weight is W(ω)/d² with W normalised over the image: the
                # per-pixel importance is W n_px, the camera's area pdf at the vertex
                # p_A = W n_px cos_l / d².
                if self.mode == "lt":
                    weight = mi.Float(1.0)
                else:
                    pdf_rev = q_cam[2]
                    cam_pdf_a = w_sens[0] * f["n_px"] * cos_l * f["L2"]
                    w_light = mis(cam_pdf_a / f["n_light"]) * (
                        self._fac("vm", v) + dvcm * self.c_vc + dvc * mis(pdf_rev))
                    weight = 1.0 / (1.0 + w_light)
                value = beta * f_l * w_sens * (weight * f["n_px"] / f["n_light"])
                if media:
                    value = value * tr
                cam &= dr.all(dr.isfinite(value), axis=0) & (dr.max(value, axis=0) > 0)
                if media:
                    vis = cam
                else:
                    vis = cam & ~scene.ray_test(si.spawn_ray_to(ds.p), cam)
                pidx = mi.UInt32(pix.y) * w_img + mi.UInt32(pix.x)
                # Kept at the vertex's slot and added to the image after the loop (above;
                # random atomic adds inside it also measured slower than a packet store and
                # one kernel of adds).
                c = [value[i] for i in range(dr.size_v(mi.Spectrum))]
                c += [mi.Float(0.0)] * (3 - len(c))
                no_pixel = dr.select(vis, pidx, _NO_PIXEL)
                dr.scatter(splats, mi.Vector4f(*c, dr.reinterpret_array(mi.Float, no_pixel)),
                           slot, ok)
            # ---------------------- continue (eq. 34-36, the part known at scattering)
            capped |= valid & (depth >= max_d) & (md == -1)
            out = self._scatter(v, ctx, r, go, depth >= rr_depth, True, ray, beta, dvcm, dvc,
                                dvm, prev_p, beta_in, medium if media else None, sampled)
            alive, ray, beta, dvcm, dvc, dvm, prev_p = out[:7]
            if media:
                med = (out[7],) + med[1:]
            return (depth + 1, alive, capped, ray, beta, dvcm, dvc, dvm, pid, n_path, pcg,
                    prev_p, *med)

        state = (dr.full(mi.UInt32, 1, n_light), mi.Bool(active), dr.zeros(mi.Bool, n_light),
                 mi.Ray3f(ray), mi.Spectrum(beta), mi.Float(dvcm), mi.Float(dvc), mi.Float(dvm),
                 dr.arange(mi.UInt32, n_light), dr.zeros(mi.UInt32, n_light), rng.pcg,
                 mi.Point3f(origin))
        labels = ("depth", "active", "capped", "ray", "beta", "dvcm", "dvc", "dvm", "pid",
                  "n_path", "pcg", "prev_p")
        if media:
            state += (medium0,) + ((channel,) if media.spectral else ())
            labels += ("medium",) + (("channel",) if media.spectral else ())
        # (Tried: a second kernel over the lanes still alive after Russian roulette begins,
        # compacted, against the packets that carry a few live lanes through the last
        # bounces: 2 to 12 % slower on the three benchmark scenes with two threads; the sync
        # between the kernels cost more than the tail.)
        out = while_active(state, body, labels, "pmint.vcm.light_path")
        capped, stored_per_path = out[2], out[9]
        dr.eval(light_img, counter, capped,
                *((buf.records.data, stored_per_path) if store else ()),
                *((splats,) if do_lt else ()))
        n_capped = dr.count(capped)
        n_stored = int(counter[0])
        if do_lt and 0 < n_stored <= cap:
            sp = dr.gather(mi.Vector4f, splats, dr.arange(mi.UInt32, n_stored))
            pixel = dr.reinterpret_array(mi.UInt32, sp.w)
            _add_in_any_order(light_img, [sp[i] for i in range(dr.size_v(mi.Spectrum))],
                              pixel, pixel != _NO_PIXEL, n_stored)
            dr.eval(light_img)
        if not store or n_stored == 0 or n_stored > cap:
            return LightVertices(), n_stored if buffered else 0, int(n_capped[0])
        # In (path, depth) order: path l's vertices from the prefix sum of the vertices per
        # path, each at its rank on the path; the records stay where the counter put them
        # (moving them measured 0.15 path samples), found through slot_of. The first
        # n_stored entries (an opaque count: it changes every iteration, and a literal would
        # compile new kernels).
        # For merging, the same kernel puts the positions in that order for the grid (read in
        # storage order, scattered: gathering them through slot_of, random reads, took 4 of
        # the grid build's kernels 1-4 ms each on the Cornell box at 256², /tmp A/B).
        idx = dr.arange(mi.UInt32, n_stored)
        first = dr.prefix_sum(stored_per_path)
        merge = bool(self.c_vm)
        pr = buf.records.load(("path", "rank") + (("p",) if merge else ()) +
                              (("depth",) if merge and media else ()), idx)
        rank = dr.gather(mi.UInt32, first, pr["path"]) + pr["rank"]
        buf.slot_of = dr.empty(mi.UInt32, n_stored)
        dr.scatter(buf.slot_of, idx, rank)
        buf.records.count = n_stored
        if merge:
            buf.rank = rank
            buf.positions = dr.empty(mi.Point3f, n_stored)
            dr.scatter(buf.positions, pr["p"], rank)
            if media:
                buf.depths = dr.empty(mi.UInt32, n_stored)
                dr.scatter(buf.depths, pr["depth"], rank)
        dr.eval(buf.slot_of, buf.rank, buf.positions, buf.depths)
        return buf, n_stored, int(n_capped[0])

    def _arrive(self, scene, ray, active, med, pcg, coherent=False):
        """The vertex a sub-path's ``ray`` reaches: (si, bsdf, vertex, valid, the ray of the
        last piece, segment, channel, medium). Without media one intersection (segment,
        channel, medium None); with media (``med``: the loop's medium and channel) the
        segment's walk (vcm_media.walk), which may end at a medium vertex. ``coherent``:
        the lanes whose rays are camera rays (Embree's coherent traversal, as Mitsuba's
        ``path`` asks for them)."""
        media = self._media
        if not media:
            si = scene.ray_intersect(ray, mi.RayFlags.All, coherent, active)
            bsdf = si.bsdf(ray)
            return si, bsdf, Vertex(si, bsdf), active & si.is_valid(), ray, None, None, None
        medium, ch = med[0], (med[1] if media.spectral else mi.UInt32(0))
        seg = VM.walk(scene, ray, medium, pcg, ch, active, media.heterogeneous)
        si = seg.si
        bsdf = si.bsdf(seg.ray)
        v = Vertex(si, bsdf, seg.vol, seg.mei, seg.medium, VM.sigma_mis(seg.mei, self._f["unit"]))
        return si, bsdf, v, active & (si.is_valid() | seg.vol), seg.ray, seg, ch, seg.medium

    def _scatter(self, v: Vertex, ctx, r, go, rr_on, light, ray, beta, dvcm, dvc, dvm, prev_p,
                 beta_ref=None, medium=None, sampled=None):
        """Continue a sub-path from the vertex ``v`` by BSDF (or phase function) sampling, with
        Russian roulette after rr_depth and the MIS update; lanes that stop keep their state.
        With ``medium`` (media scenes), also returns the medium the new ray travels in.

        Roulette: light sub-paths survive with q = min(1, max β_new / max β_ref) (the photon
        tracer's rule: their throughput stays about constant; β_ref is β before the segment
        that reached the vertex, so a medium's albedo counts), eye sub-paths with Mitsuba's
        q = min(max β, 0.95) (β starts at the sensor weight, ~1). ``sampled``: the sample
        (:meth:`Vertex.sample`'s tuple) where the caller drew it already, with the vertex's
        other BSDF queries."""
        if sampled is None:
            sampled = v.sample(ctx, r.next_1d(), r.next_2d(), go)
        wo_world, w, pdf, pdf_rev, is_delta = sampled
        cos_out = v.c(wo_world)
        beta_new = beta * w
        if light:
            ref = beta if beta_ref is None else beta_ref
            q = dr.minimum(dr.max(beta_new, axis=0) / dr.maximum(dr.max(ref, axis=0), 1e-30), 1.0)
        else:
            q = dr.minimum(dr.max(beta_new, axis=0), 0.95)
        q = dr.select(rr_on, q, 1.0)
        alive = go & (pdf > 0) & (dr.max(beta_new, axis=0) > 0) & (r.next_1d() < q)
        beta = dr.select(alive, beta_new / dr.maximum(q, 1e-30), beta)
        dvcm_n, dvc_n, dvm_n = self._scatter_update(dvcm, dvc, dvm, pdf, pdf_rev, cos_out,
                                                    is_delta, v)
        out = (alive, dr.select(alive, v.spawn(wo_world), ray), beta,
               dr.select(alive, dvcm_n, dvcm), dr.select(alive, dvc_n, dvc),
               dr.select(alive, dvm_n, dvm), dr.select(alive, v.p, prev_p))
        if medium is not None:
            out += (dr.select(alive, v.medium_towards(wo_world), medium),)
        return out

    def _fac(self, name, v: Vertex):
        """The merging factor ``name`` ("vm": Mis(η), "vc": Mis(1/η), with the mode
        switches) of merging at the vertex ``v``: η = π r² N_L at a surface, (4/3) π r_v³
        N_L at a medium vertex (vcm_media.py)."""
        f = self._f
        return dr.select(v.vol, f[name + "_v"], f[name]) if v.media else f[name]

    def _scatter_update(self, dvcm, dvc, dvm, pdf_fwd, pdf_rev, cos_out, is_delta, v):
        """The scattering part of report eq. 34-36 (dVCM takes d²/cos at the next hit), with the
        mode switches; after delta scattering dVCM = 0 and the cosine replaces cos/pdf."""
        mis = self.mis
        g = mis(cos_out / dr.maximum(pdf_fwd, 1e-30))
        dvc_n = g * (dvc * mis(pdf_rev) + dvcm * self.c_vc + self._fac("vm", v))
        dvm_n = g * (dvm * mis(pdf_rev) + dvcm * self._fac("vc", v) + 1.0)
        dvcm_n = mis(1.0 / dr.maximum(pdf_fwd, 1e-30))
        return (dr.select(is_delta, 0.0, dvcm_n),
                dr.select(is_delta, dvc * mis(cos_out), dvc_n),
                dr.select(is_delta, dvm * mis(cos_out), dvm_n))

    # ------------------------------------------------------------------ eye sub-paths
    def _eye_pass(self, scene, film, seed, it, render_seed, verts, grid, layers):
        """One eye sub-path per pixel, as ONE symbolic loop (one kernel, traced once).

        Lane i is pixel i, so the contributions accumulate in loop registers. A wavefront
        loop (a kernel per bounce, with compaction) traced the bounce's BSDF and emitter
        calls again at every bounce: with Russian roulette's long tail of nearly empty
        bounces that tracing, not the rays, was most of the eye pass."""
        mis, f = self.mis, self._f
        n_px = film.n_pixels
        _, ray0, beta0, _ = film.camera_rays(render_seed, it, 1)
        rng = RNG(n_px, seed)
        # One uniform per 16 consecutive pixels for the merging roulette (see below); in
        # bpm merging is all there is beside emitter hits, so it always merges.
        rate = self.merge_rate if self.mode == "vcm" else 1.0
        group = RNG((n_px + 15) // 16 + 1, seed_hash(seed, 0x3E6))
        u_group = dr.gather(mi.Float, group.next_1d(), dr.arange(mi.UInt32, n_px) // 16)
        sensor = film.sensor
        # Camera pdf per pixel in solid angle: W(ω) n_px, W from the sensor's weight W/d² at a
        # probe point between the clip planes (outside them the sensor returns 0, and a
        # zero pdf made every other technique's weight vanish: scenes of size 1e4).
        d_probe = math.sqrt(sensor.near_clip() * sensor.far_clip())
        probe = dr.zeros(mi.Interaction3f, n_px)
        probe.p = ray0.o + ray0.d * d_probe
        _, w1 = sensor.sample_direction(probe, mi.Point2f(0.5, 0.5))
        cam_pdf_w = w1[0] * (d_probe * d_probe) * f["n_px"]
        ctx = mi.BSDFContext(mi.TransportMode.Radiance)
        ctx_l = mi.BSDFContext(mi.TransportMode.Importance)
        em = self._emitters
        n_verts = len(verts)
        max_len = dr.opaque(mi.UInt32, SAFETY_MAX_DEPTH if self.max_depth == -1 else self.max_depth)
        rr_depth = dr.opaque(mi.UInt32, self.rr_depth)
        hide = self.hide_emitters
        lt_only = self.mode == "lt"
        media = self._media
        if media:
            # Camera rays start in the sensor's medium; one colour channel per eye path.
            medium0 = sensor_medium(sensor, n_px)
            channel = sample_channel(rng.next_1d(), media.spectral) if media.spectral else None

        def body(t, active, ray, beta, dvcm, dvc, dvm, prev_p, pcg, L_uni, L_conn, L_vm, *med):
            r = RNG.__new__(RNG)
            r.pcg = pcg
            si, bsdf, v, valid, ray, seg, ch, medium = self._arrive(scene, ray, active, med,
                                                                    r.pcg, t == 1)
            if media:
                vol = v.vol
                L_vv = med[-1]
                beta = dr.select(active, beta * seg.weight, beta)
                beta_walk = beta     # (what merging at a medium vertex multiplies: its σ_s is
                beta = beta * VM.scattering(seg)                     # the light vertex's)
                t_mis = mis(VM.tr_mis(seg.tau))    # T̃ of the segment (vcm_media.py)
            first = t == 1
            cos_in = v.c(ray.d)
            seg2 = dr.squared_norm(v.p - prev_p)   # not si.t: see the light sub-paths
            # ---------------------- the eye path hits an emitter (eq. 43)
            if em is not None:
                ptr = si.emitter(scene, active)
                has = active & (dr.reinterpret_array(mi.UInt32, ptr) != 0)
                if media:
                    has &= ~vol
                le = ptr.eval(si, has)
                if lt_only:
                    w_hit = dr.select(first, 0.0 if hide else 1.0, 0.0)
                else:
                    kind, pick, pos_pdf, _ = em.get(em.index(ptr), has)
                    env_pdf = mi.Float(0.0)
                    if em.has_env:    # (a call of every emitter, traced only where needed)
                        prev = dr.zeros(mi.Interaction3f, n_px)
                        prev.p = prev_p
                        ds = mi.DirectionSample3f(scene, si, prev)
                        env_pdf = scene.pdf_emitter_direction(prev, ds, has & ~valid)
                    is_area = kind == _AREA
                    pdf_direct = dr.select(is_area, pick * pos_pdf, env_pdf)
                    pdf_emit = dr.select(is_area, pick * pos_pdf * cos_in * dr.inv_pi,
                                         env_pdf * pos_pdf)
                    # At an area light, the hit's update first (eq. 34-36: dVCM takes d²/cos,
                    # dVC only 1/cos); an infinite one is reached without it.
                    inv_cos_e = 1.0 / mis(dr.maximum(cos_in, 1e-12))
                    g_vcm = dr.select(is_area, mis(seg2 * f["inv_L2"]) * inv_cos_e, 1.0)
                    if media:
                        g_vcm = g_vcm / t_mis
                    g_vc = dr.select(is_area, inv_cos_e, 1.0)
                    w_cam = mis(pdf_direct) * dvcm * g_vcm * self.c_nee + mis(pdf_emit) * dvc * g_vc
                    w_hit = dr.select(first, 0.0 if hide else 1.0, 1.0 / (1.0 + w_cam))
                value = beta * le * w_hit
                L_uni += dr.select(has & dr.all(dr.isfinite(value), axis=0), value, 0.0)
            # ---------------------- MIS update at the hit (eq. 34-36)
            inv_cos = 1.0 / mis(dr.maximum(cos_in, 1e-12))
            dvcm = dvcm * mis(seg2 * f["inv_L2"]) * inv_cos
            if media:
                dvcm = dvcm / t_mis
            dvc, dvm = dvc * inv_cos, dvm * inv_cos
            inner = valid & (t < max_len) & (not lt_only)
            smooth_lobe = mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            smooth = inner & ((vol | smooth_lobe) if media else smooth_lobe)
            sampled = None
            if not lt_only:
                # ---------------------- next event estimation (eq. 44, 45) and connections
                # to light vertices (eq. 40, 41): each technique picks its direction, the
                # eye vertex's BSDF answers for all of them and samples the continuation
                # in one call, then each computes its estimate. With media one technique
                # after another (a shadow's free flights draw from the path's stream).
                techs = []
                if self.c_nee and em is not None:
                    techs.append(("nee", lambda: self._nee_pick(scene, v, r, smooth, dvc)))
                if self.c_vc and n_verts:
                    techs += [("conn", lambda: self._connect_pick(v, r, verts, smooth, dvc, t,
                                                                  n_verts))] * self.connections
                acc = {"nee": L_uni, "conn": L_conn}

                def estimate(kind, pk, q):
                    if kind == "nee":
                        acc[kind] += self._next_event(scene, v, pk, q, r, beta, dvcm, dvc, ch)
                    else:
                        acc[kind] += self._connect(scene, v, pk, q, ctx_l, r, beta, dvcm, dvc,
                                                   n_verts, ch)
                picks = []
                for kind, pick in techs:
                    pk = pick()
                    if media:
                        estimate(kind, pk, v.queries(ctx, [pk["query"]])[0][0])
                    else:
                        picks.append((kind, pk))
                if not media:
                    res, sampled = v.queries(ctx, [pk["query"] for _, pk in picks],
                                             (r.next_1d(), r.next_2d(), inner))
                    for (kind, pk), q in zip(picks, res):
                        estimate(kind, pk, q)
                L_uni, L_conn = acc["nee"], acc["conn"]
                # ---------------------- merging (eq. 38, 39)
                grid_v = self._grid_v if media else None
                if self.c_vm and (grid is not None or grid_v is not None):
                    # Russian roulette on merging: probability q, weight 1/q (unbiased, the
                    # MIS weights unchanged). q = 1 after a delta bounce (dVCM = 0), where
                    # merging is what reaches S D S paths; merge_rate elsewhere, where
                    # connections carry most (measured on the Cornell box: merging 3 % of
                    # the light for a third of the iteration's time). The draw is shared by
                    # each 16 consecutive pixels (one SIMD packet of lanes), so whole
                    # packets skip the query: a per-lane draw saved nothing, a packet loops
                    # as long as its longest lane. (Tried: storing the merging vertices and
                    # querying them in a separate kernel, in grid order: 10-25 % slower.)
                    u = u_group + dr.opaque(mi.Float, 0.6180339887) * mi.Float(t)
                    u = u - dr.floor(u)          # a Weyl rotation per vertex: uniform
                    q_m = dr.select(dvcm == 0, 1.0, rate)
                    go_m = smooth & (u < q_m)
                    if grid is not None:
                        L_vm += self._merge(si, bsdf, ctx, grid, beta, dvcm, dvm,
                                            (go_m & ~vol) if media else go_m, t) / q_m
                    if grid_v is not None:
                        L_vv += self._merge_volume(v, grid_v, beta_walk, dvcm, dvm, go_m & vol,
                                                   t) / q_m
            # ---------------------- continue (eq. 34-36, the part known at scattering)
            out = self._scatter(v, ctx, r, inner, t >= rr_depth, False, ray, beta, dvcm, dvc,
                                dvm, prev_p, None, medium if media else None, sampled)
            alive, ray, beta, dvcm, dvc, dvm, prev_p = out[:7]
            if media:
                med = (out[7],) + med[1:-1] + (L_vv,)
            return (t + 1, alive, ray, beta, dvcm, dvc, dvm, prev_p, pcg, L_uni, L_conn, L_vm,
                    *med)

        zero = dr.zeros(mi.Spectrum, n_px)
        state = (dr.full(mi.UInt32, 1, n_px), dr.full(mi.Bool, True, n_px), mi.Ray3f(ray0),
                 mi.Spectrum(beta0), mis(f["n_light"] / dr.maximum(cam_pdf_w, 1e-30)),  # eq. 31
                 dr.zeros(mi.Float, n_px), dr.zeros(mi.Float, n_px), mi.Point3f(ray0.o),
                 rng.pcg, mi.Spectrum(zero), mi.Spectrum(zero), mi.Spectrum(zero))
        labels = ("t", "active", "ray", "beta", "dvcm", "dvc", "dvm", "prev_p", "pcg", "L_uni",
                  "L_conn", "L_vm")
        if media:
            state += (medium0,) + ((channel,) if media.spectral else ()) + (mi.Spectrum(zero),)
            labels += ("medium",) + (("channel",) if media.spectral else ()) + ("L_vv",)
        out = while_active(state, body, labels, "pmint.vcm.eye_path")
        L_uni, L_conn, L_vm = out[9:12]
        layers["unidirectional"] = layers["unidirectional"] + L_uni
        layers["connection"] = layers["connection"] + L_conn
        layers["merging"] = layers["merging"] + L_vm
        if media:
            layers["volume_merging"] = layers["volume_merging"] + out[-1]
        dr.eval(layers["unidirectional"], layers["connection"], layers["merging"],
                layers["volume_merging"])

    def _nee_pick(self, scene, v: Vertex, rng, smooth, dvc) -> dict:
        """Next event estimation's light sample at ``v`` and the BSDF query it needs
        (:meth:`Vertex.queries`: f, pdf and reverse pdf towards the light)."""
        ds, w_em = scene.sample_emitter_direction(v.interaction() if self._media else v.si,
                                                  rng.next_2d(), not self._media, smooth)
        ok = smooth & (ds.pdf > 0)
        # (dVC = 0 at the first vertex: no reverse pdf needed there)
        return {"ds": ds, "w_em": w_em, "ok": ok, "query": (ds.d, ok, ok & (dvc > 0))}

    def _next_event(self, scene, v: Vertex, nee, query, rng, beta, dvcm, dvc, channel=None):
        """Connection to a light sample (report eq. 44, 45; media: vcm_media.py): ``nee``
        from :meth:`_nee_pick`, ``query`` its BSDF query's answer."""
        mis, f, em, media = self.mis, self._f, self._emitters, self._media
        ds, w_em, ok = nee["ds"], nee["w_em"], nee["ok"]
        f_e, pdf_fwd, pdf_rev = query
        kind, pick, pos_pdf, dir_pdf = em.get(em.index(ds.emitter), ok)
        is_area = kind == _AREA
        is_env = kind == _ENV
        d2 = dr.square(ds.dist) * f["inv_L2"]     # in scene units, as every MIS quantity
        cos_light = dr.select(is_area, dr.abs(dr.dot(ds.n, ds.d)), 1.0)
        # Direct-sampling pdf (solid angle) and emission pdf of the light point towards x.
        pdf_direct_w = dr.select(is_area, pick * pos_pdf * d2 / dr.maximum(cos_light, 1e-12),
                                 dr.select(is_env, ds.pdf,
                                           dr.select(kind == _DELTA_POS, pick * d2, pick)))
        pdf_emit = dr.select(is_area, pick * pos_pdf * cos_light * dr.inv_pi,
                             dr.select(is_env, ds.pdf * pos_pdf, pick * pos_pdf * dir_pdf))
        cos_x = v.c(ds.d)
        if media:
            # The shadow segment's transmittance; T̃ in the pdfs of the techniques that fly it
            # (the eye path's hit, the light path's vertex x).
            o = v.origin(ds.d)
            far = ~dr.isfinite(ds.dist) | (ds.dist >= 0.1 * dr.largest(mi.Float))
            to = ds.p - o
            dist = dr.norm(to)
            d = dr.select(far, ds.d, to / dr.maximum(dist, 1e-30))
            left = dr.select(far, dr.inf, dr.maximum(dist * (1.0 - 1e-5) - surface_offset(ds.p),
                                                     0.0))
            tr, tau = VM.shadow(scene, o, d, left, v.medium_towards(ds.d), rng.pcg, channel, ok,
                                media.heterogeneous)
            t_s = VM.tr_mis(tau)
            pdf_fwd_mis, cos_x = pdf_fwd * t_s, cos_x * t_s
        else:
            pdf_fwd_mis = pdf_fwd
        w_light = dr.select(ds.delta, 0.0, mis(pdf_fwd_mis / dr.maximum(pdf_direct_w, 1e-30)))
        w_cam = mis(pdf_emit * cos_x / dr.maximum(pdf_direct_w * cos_light, 1e-30)) * (
            self._fac("vm", v) + dvcm * self.c_vc + dvc * mis(pdf_rev))
        weight = 1.0 / (1.0 + w_light + w_cam)
        value = beta * f_e * w_em * weight
        if media:
            value = value * tr
        return dr.select(ok & dr.all(dr.isfinite(value), axis=0), value, 0.0)

    def _connect_pick(self, v: Vertex, rng, verts, smooth, dvc, t_op, n_verts) -> dict:
        """One light vertex drawn uniformly from the cache for a connection from ``v``, and
        the eye vertex's BSDF query it needs (towards the light vertex)."""
        media = self._media
        nv = dr.opaque(mi.UInt32, n_verts)      # opaque: the cache size changes every iteration
        j = dr.minimum(mi.UInt32(rng.next_1d() * mi.Float(nv)), nv - 1)
        ok = mi.Bool(smooth)
        extra = ("beta", "dvcm", "dvc", "depth", "bsdf") + (("medium", "sig") if media else ())
        si_l, rec = verts.interaction(j, ok, extra)
        beta_l, dvcm_l, dvc_l, depth_l = rec["beta"], rec["dvcm"], rec["dvc"], rec["depth"]
        if media:
            v_l = VM.light_vertex(si_l, rec, depth_l)
            depth_l = depth_l & (VM.VOL_BIT - 1)
        else:
            v_l = Vertex(si_l, rec["bsdf"])
        if self._transmission:
            depth_l = depth_l & _DEPTH_MASK
        if self.max_depth != -1:
            ok &= t_op + depth_l + 1 <= dr.opaque(mi.UInt32, self.max_depth)
        d = v_l.p - v.p
        d2 = dr.squared_norm(d)
        dist = dr.sqrt(d2)
        ok &= dist > 0
        dirv = d / dist
        return {"si_l": si_l, "v_l": v_l, "beta_l": beta_l, "dvcm_l": dvcm_l, "dvc_l": dvc_l,
                "d2": d2, "dirv": dirv, "ok": ok,
                "query": (dirv, ok, ok & (dvc > 0))}    # (the reverse pdf only multiplies dVC)

    def _connect(self, scene, v: Vertex, pick, query, ctx_l, rng, beta, dvcm, dvc, n_verts,
                 channel=None):
        """Connection to the light vertex of ``pick`` (:meth:`_connect_pick`; ``query``: the
        eye vertex's BSDF towards it) (report eq. 40, 41; media: vcm_media.py)."""
        mis, f, media = self.mis, self._f, self._media
        si, si_l, v_l, ok, dirv, d2 = (v.si, pick["si_l"], pick["v_l"], pick["ok"],
                                       pick["dirv"], pick["d2"])
        beta_l, dvcm_l, dvc_l = pick["beta_l"], pick["dvcm_l"], pick["dvc_l"]
        f_e, pdf_e, pdf_e_rev = query
        (q_l,), _ = v_l.queries(ctx_l, [(-dirv, ok, ok & (dvc_l > 0))])
        f_l, pdf_l, pdf_l_rev = q_l
        cos_e = v.c(dirv)
        cos_l = v_l.c(dirv)
        # Nearly in either surface's plane: the shadow ray grazes the surface and misses it
        # (a light vertex inside a closed box connected to an eye vertex outside, on the
        # same face, gave 1e-13); such connections carry a factor cos < 1e-4 anyway.
        if media:
            ok &= (v.vol | (cos_e > 1e-4)) & (v_l.vol | (cos_l > 1e-4))
            o, end = v.origin(dirv), v_l.origin(-dirv)
            tr, tau = VM.shadow(scene, o, dirv, dr.norm(end - o) * (1.0 - 1e-4),
                                v.medium_towards(dirv), rng.pcg, channel, ok, media.heterogeneous)
            t_s = VM.tr_mis(tau)
            cos_e, cos_l = cos_e * t_s, cos_l * t_s
        else:
            ok &= (cos_e > 1e-4) & (cos_l > 1e-4)
        d2_u = d2 * f["inv_L2"]
        pdf_e_a = pdf_e * cos_l / d2_u   # the eye sub-path would sample the light vertex
        pdf_l_a = pdf_l * cos_e / d2_u   # the light sub-path would sample the eye vertex
        w_light = mis(pdf_e_a) * (self._fac("vm", v_l) + dvcm_l + dvc_l * mis(pdf_l_rev))
        w_cam = mis(pdf_l_a) * (self._fac("vm", v) + dvcm + dvc * mis(pdf_e_rev))
        weight = 1.0 / (1.0 + w_light + w_cam)
        scale = dr.opaque(mi.Float, n_verts / self.connections) / f["n_light"]
        value = beta * f_e * f_l * beta_l * (weight * scale / d2)
        ok &= dr.max(value, axis=0) > 0
        if media:
            value = value * tr
            vis = ok
        else:
            vis = ok & ~scene.ray_test(_ray_between(si, si_l), ok)
        return dr.select(vis & dr.all(dr.isfinite(value), axis=0), value, 0.0)

    def _merge(self, si, bsdf, ctx, grid, beta, dvcm, dvm, smooth, t_op):
        """Vertex merging with the light vertices within r (report eq. 38, 39).

        Light vertices arriving from the other side of the surface than the viewer are
        skipped (the side test), except where the eye vertex's BSDF has a glossy or diffuse
        transmission lobe: there they are merged through it, f evaluated for the pair (ω of
        the light vertex on the far side, ω of the eye), in Radiance mode, which holds the
        1/η² of radiance crossing the interface (β of a light vertex, traced in Importance
        mode, is flux, which refraction does not scale).

        In scenes with such lobes, a light vertex on a transmissive surface merges only at
        eye vertices on its own shape, and an eye vertex on one only merges light vertices
        of its shape: a glass sphere resting on a floor is within r of the floor round
        the contact point, and the side and edge tests (normals nearly parallel: the
        floor's and the inside of the sphere's bottom) let the floor's vertices (the
        sphere's own bright caustic) into the sphere and the sphere's inner vertices onto
        the floor (measured on support.py's roughdielectric cell: +43 % in bpm, +31 % in
        vcm, the sphere's pixels +66 %; with this rule alone, without merging through the
        surface, bpm was -3 %). A small bias of its own where a transmissive object is
        made of several shapes; it vanishes with r like merging's. Scenes without these
        lobes compile the merge as before."""
        mis, f, s = self.mis, self._f, self._sorted
        view_side = dr.sign(dr.dot(si.to_world(si.wi), si.n))
        n_view = si.n * view_side
        limit = None if self.max_depth == -1 else dr.opaque(mi.UInt32, self.max_depth) - t_op
        trans = self._transmission
        names = ("wi", "n", "beta", "dvcm", "dvm", "depth") + (("shape",) if trans else ())
        if trans:
            eye_trans = _smooth_transmissive(bsdf)
            eye_shape = dr.reinterpret_array(mi.UInt32, si.shape)

        def term(i, d2, mask, x):
            rec = s.load(names, i, mask)
            wi_l = rec["wi"]
            same = dr.dot(wi_l, si.n) * view_side > 0
            depth_l = rec["depth"]
            n_side = n_view
            if trans:
                l_trans = (depth_l & _TRANS_BIT) != 0
                depth_l = depth_l & _DEPTH_MASK
                ok = mask & (same | eye_trans)
                # The normal of the light vertex's side: n_view, or its opposite when it
                # arrives through the surface.
                n_side = dr.select(same, n_view, -n_view)
                ok &= ~(eye_trans | l_trans) | \
                    (dr.reinterpret_array(mi.UInt32, rec["shape"]) == eye_shape)
            else:
                ok = mask & same
            # Convex edges (as pmint.estimators.photon_term): a vertex on the inside of an
            # adjacent face passes the side test; it lies behind the viewer's tangent plane
            # and faces another way (a light in a closed box leaked round its edges).
            ok &= (dr.dot(rec["n"], n_side) >= 0.5) | (dr.dot(x - si.p, n_side) >= 0.0)
            if limit is not None:
                ok &= depth_l <= limit
            beta_l, dvcm_l, dvm_l = rec["beta"], rec["dvcm"], rec["dvm"]
            # The reverse pdf is only needed where dVM > 0: not at the first eye vertex,
            # where most queries are.
            ((f_e, pdf_e, pdf_e_rev),), _ = VM.bsdf_queries(bsdf, ctx, si,
                                                            [(wi_l, ok, ok & (dvm > 0))])
            # BSDF.eval returns f·|cos θ_o|; the density estimate needs f alone.
            f_e = f_e / dr.maximum(dr.abs(dr.dot(wi_l, si.sh_frame.n)), 1e-6)
            w_light = dvcm_l * f["vc"] + dvm_l * mis(pdf_e)
            w_cam = dvcm * f["vc"] + dvm * mis(pdf_e_rev)
            value = f_e * beta_l / (1.0 + w_light + w_cam)
            return dr.select(ok & dr.all(dr.isfinite(value), axis=0), value, 0.0)

        # (x: the light vertex's position, as the query read it from the grid)
        acc, _ = grid.range_query(si.p, f["r"], term, mi.Spectrum(0.0), smooth,
                                  sorted_index=True, position=True, scan=SCAN_HEAVY)
        value = beta * acc * f["norm_vm"]
        return dr.select(smooth & dr.all(dr.isfinite(value), axis=0), value, 0.0)

    def _mergeable(self, p) -> mi.Bool:
        """Medium vertices that merge: within VM.MERGE_REACH scene radii of the centre."""
        c = mi.Point3f(self._center)
        return dr.squared_norm(p - c) < dr.opaque(mi.Float, (VM.MERGE_REACH * self._unit) ** 2)

    def _merge_volume(self, v: Vertex, grid, beta, dvcm, dvm, go, t_op):
        """Vertex merging at medium vertices with the light sub-paths' medium vertices within
        r_v: a ball kernel, 1 / ((4/3) π r_v³ N_L), the point-point ("P-P") estimate of
        Křivánek et al. 2014, with the weights of report eq. 38, 39 and η_v in place of η
        (:meth:`_fac`). A light vertex's β holds σ_s at its collision (its stored flux is
        the scattered one, as a volume photon's); ``beta``, the eye sub-path's, must not."""
        mis, f, s = self.mis, self._f, self._sorted_v
        limit = None if self.max_depth == -1 else dr.opaque(mi.UInt32, self.max_depth) - t_op
        pctx = VM.phase_context()

        def term(i, d2, mask):
            rec = s.load(("wi", "beta", "dvcm", "dvm", "depth"), i, mask)
            wi_l = rec["wi"]
            ok = mi.Bool(mask)
            if limit is not None:
                ok &= (rec["depth"] & _DEPTH_MASK & (VM.VOL_BIT - 1)) <= limit
            f_e, pdf_e = v.phase.eval_pdf(pctx, v.mei, wi_l, ok)
            pdf_e_rev = v.phase_rev(wi_l, ok & (dvm > 0))
            w_light = rec["dvcm"] * f["vc_v"] + rec["dvm"] * mis(pdf_e)
            w_cam = dvcm * f["vc_v"] + dvm * mis(pdf_e_rev)
            value = f_e * rec["beta"] / (1.0 + w_light + w_cam)
            return dr.select(ok & dr.all(dr.isfinite(value), axis=0), value, 0.0)

        go = go & self._mergeable(v.p)
        acc, _ = grid.range_query(v.p, f["r_v"], term, mi.Spectrum(0.0), go, sorted_index=True)
        value = beta * acc * f["norm_vm_v"]
        return dr.select(go & dr.all(dr.isfinite(value), axis=0), value, 0.0)

    # ------------------------------------------------------------------ output
    def _develop(self, film: Film, acc=None, done=None) -> mi.TensorXf:
        """Per-pixel means (and technique layers) through the film with a box filter."""
        acc = self._acc if acc is None else acc
        done = self._done if done is None else done
        inv = dr.opaque(mi.Float, 1.0 / max(done, 1))
        f = film.film
        f.prepare(self.aov_names())
        base = f.create_block()
        block = mi.ImageBlock(base.size(), base.offset(), base.channel_count(),
                              rfilter=mi.load_dict({"type": "box"}))
        w = int(film.size[0])
        idx = dr.arange(mi.UInt32, film.n_pixels)
        pos = mi.Vector2f(mi.Vector2u(idx % w, idx // w)) + mi.Vector2f(f.crop_offset())
        ch = list(_rgb(acc["sum"] * inv))
        if mi.has_flag(f.flags(), mi.FilmFlags.Alpha):
            ch.append(mi.Float(1.0))
        ch.append(mi.Float(1.0))
        if self.techniques:
            for k in self._layer_names():
                ch.extend(_rgb(acc[k] * inv))
        block.put(pos, ch)
        f.put_block(block)
        return f.develop()

    def to_string(self):
        return f"{type(self).__name__}[mode={self.mode}, light_path_count={self.light_path_count}]"


class BDPT(VCM):
    __doc__ = r"""
    .. _integrator-bdpt:

    Bidirectional path tracing (:monosp:`bdpt`)
    -------------------------------------------

    The :monosp:`vcm` core with ``mode=bpt``: light tracing, next event estimation, eye-path
    emitter hits and connections to light vertices, combined by MIS (Veach 1997 with the
    recursive weights of Georgiev 2012). Unbiased. Same parameters as :monosp:`vcm`
    (``mode`` may only be ``bpt``; merging parameters have no effect).

    .. tabs::

        .. code-tab:: python

            {'type': 'bdpt', 'max_depth': 8}
    """
    NAME = "bdpt"
    DEFAULT_MODE = "bpt"


# ---------------------------------------------------------------------- helpers

def _rgb(value):
    if mi.is_monochromatic:
        return [value[0]] * 3
    return [value[0], value[1], value[2]]


def _has_smooth_transmission(scene) -> bool:
    """Whether a BSDF of the scene (instances' shape groups included) has a glossy or
    diffuse transmission lobe."""
    for shape, _, _ in scene_shapes(scene):
        bsdf = shape.bsdf()
        if bsdf is not None and any(int(bsdf.flags(c)) & _SMOOTH_TRANSMISSION
                                    for c in range(bsdf.component_count())):
            return True
    return False


def _smooth_transmissive(bsdf) -> mi.Bool:
    """Per lane: the BSDF has a glossy or diffuse transmission lobe."""
    return mi.has_flag(bsdf.flags(), mi.BSDFFlags.GlossyTransmission) | \
        mi.has_flag(bsdf.flags(), mi.BSDFFlags.DiffuseTransmission)


def _reads_uv_partials(scene, bsdfs=None) -> bool:
    """Whether a BSDF of the scene reads dp_du, dp_dv (bump and normal maps, at any depth of
    a BSDF's hierarchy, and BSDFs written in Python: light vertices then store them).
    Instances' shape groups count: the top-level shapes alone missed a bump map inside an
    instance, whose light vertices then evaluated to 0 (dp_du = 0 spans no frame).
    ``bsdfs``: :func:`_scene_bsdfs` of the scene, if the caller has walked it already."""
    walk = _scene_bsdfs(scene) if bsdfs is None else bsdfs
    return any(_reads_partials(obj) for _, objects in walk for obj in objects)


#: BSDFs that perturb the shading frame from dp_du and dp_dv.
_PERTURBING = ("BumpMap", "NormalMap")


def _reads_partials(obj) -> bool:
    """Whether ``obj`` (an object of a BSDF's hierarchy) is a BSDF that may read dp_du and
    dp_dv: a bump or normal map, or one written in Python."""
    return isinstance(obj, mi.BSDF) and (type(obj) is not mi.BSDF or
                                         obj.class_name() in _PERTURBING)


def _scene_bsdfs(scene):
    """(BSDF, the objects of its ``mi.traverse`` hierarchy) for each distinct BSDF of the
    shapes the scene renders (instances' shape groups included): shapes that share a BSDF
    share its Python object, and a traversal costs ~0.2 ms, so a scene of many shapes
    traverses each BSDF once, not once per shape."""
    seen = {}
    for shape, _, _ in scene_shapes(scene):
        bsdf = shape.bsdf()
        if bsdf is not None and id(bsdf) not in seen:
            seen[id(bsdf)] = bsdf               # (kept alive: ids stay unique)
            yield bsdf, list(mi.traverse(bsdf).hierarchy)


#: Bits of the fixed-point sums of :func:`_add_in_any_order` (int64, one bit of headroom).
_FIXED_BITS = 62


def _add_in_any_order(target, values, index, active, n: int):
    """``target[index[i]] += values[i]`` for the ``n`` lanes of ``values`` (one finite
    mi.Float per channel of the mi.Spectrum ``target``), with sums that do not depend on
    the order in which the adds run.

    Float atomic adds do not associate: a pixel's light splats, added by two threads, made
    ``vcm`` and ``bdpt`` images differ by 1-2 ulp from run to run at a fixed seed. Here each
    value is rounded to a multiple of u = 2^(ceil(log2 max|v|) + ceil(log2 n) - 62), at most
    2^62 / n units each, so n of them cannot overflow int64; the multiples are added as
    int64, which associates, and each pixel's sum is scaled back (a power of two). A value
    loses at most u/2 <= 2^-61 n max|v|: less than float32's own rounding of it (2^-24 of
    it) for values above 2^-37 n max|v|, i.e. 2^-19 of the largest splat with 2^18 splats
    (256²); a darker splat, at most 2^-43 of the largest.
    """
    Float64 = dr.float64_array_t(mi.Float)
    Int64 = dr.int64_array_t(mi.Float)
    m = mi.Float(0.0)
    for v in values:
        m = dr.maximum(m, dr.select(active, dr.abs(v), 0.0))
    # 1/u; the largest value at least 2^-160 (below any float32, not 0: no 0 x inf), the
    # bits opaque (n changes every iteration and must not compile a new kernel).
    top = dr.maximum(Float64(dr.max(m)), 2.0 ** -160)
    bits = dr.opaque(Float64, _FIXED_BITS - math.ceil(math.log2(max(n, 2))))
    scale = dr.exp2(bits - dr.ceil(dr.log2(top)))
    k = len(values)
    acc = dr.zeros(Int64, k * dr.width(target))
    for c, v in enumerate(values):    # (every add before any read: one kernel)
        dr.scatter_add(acc, Int64(dr.round(Float64(v) * scale)), index * k + c, active,
                       mode=dr.ReduceMode.Direct)
    for c in range(k):
        target[c] = target[c] + mi.Float(Float64(dr.gather(Int64, acc, dr.arange(
            mi.UInt32, dr.width(target)) * k + c)) / scale)


#: Ray origins are offset off their surface by SPAWN_OFFSET (1 + max|p|) along the normal.
#: Mitsuba's spawn_ray uses 1500 float32 epsilons (8.9e-5): 0.9 units at 1e4 from the
#: origin, where the sub-paths' rays then started far from their vertices and the MIS
#: weights (computed from the vertices) no longer summed to one (bdpt lost 10 % on a unit
#: sphere at 1e4). 2^-18 is still ~60 float32 spacings of the position.
SPAWN_OFFSET = 2.0 ** -18


def _spawn(si, d) -> mi.Ray3f:
    """A ray from ``si`` in direction ``d``, its origin moved off the surface to d's side."""
    n = mi.Vector3f(si.n)
    off = (1.0 + dr.max(dr.abs(si.p))) * SPAWN_OFFSET
    o = si.p + n * dr.select(dr.dot(n, d) >= 0, off, -off)
    return mi.Ray3f(o, d, dr.largest(mi.Float), si.time, si.wavelengths)


def _ray_between(a: mi.SurfaceInteraction3f, b: mi.SurfaceInteraction3f) -> mi.Ray3f:
    """A shadow ray from ``a`` to ``b`` with both ends offset off their surfaces."""
    ray = a.spawn_ray_to(b.p)
    # spawn_ray_to offsets the origin only and ends the ray a relative 1e-3 short of b, less
    # than b's own surface uncertainty far from the origin (float32 spacing ~1e-3 at 1e4):
    # end it short by b's spawn offset too, or such connections were found occluded by b's
    # surface.
    off_b = (1.0 + dr.max(dr.abs(b.p))) * (dr.epsilon(mi.Float) * 1500.0)
    ray.maxt = dr.maximum(dr.minimum(ray.maxt * (1.0 - 1e-4), dr.norm(b.p - ray.o) - 2.0 * off_b), 0.0)
    return ray
