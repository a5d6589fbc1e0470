"""Photon tracing, shared by every pmint integrator (seed document, "Phase 1").

Photons are emitted with :mod:`pmint.tracing.emission`, traced as a wavefront
(one batch of rays per bounce, compacted with ``dr.compress`` so that dead paths
cost nothing: measured faster than one symbolic loop, see DRJIT_NOTES) until
Russian roulette has left a few thousand paths, which one symbolic loop finishes
(``_trace_tail``: a launch per bounce costs more than such a bounce), and at
each interaction:

1. stored at every non-delta surface (also where the photon is then absorbed):
   position, incident direction, flux, depth, and whether the path so far is
   L S+ (a caustic photon), encoded in 24 bytes (:mod:`pmint.tracing.records`). Delta
   BSDFs store nothing;
2. scattered by sampling the BSDF in ``TransportMode.Importance``, so refraction
   changes no flux (seed, "Attention to light refraction"); a sampled null component
   (``mask`` cut-outs, ``thindielectric`` transmission) is a pass, no bounce: it changes
   neither the depth nor the caustic flag (:mod:`pmint.tracing.transport`);
3. Φ_tentative = Φ · f·|cos θ| / p, then Russian roulette with survival
   q = min(1, max_c Φ_tentative / max_c Φ) and Φ = Φ_tentative / q on survival,
   which keeps the photon flux roughly constant.

Random numbers come from one PCG32 stream per *global* photon path index, so a
pass gives the same photons whatever the chunk size, and passes with different
seeds are independent.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi

from ..integrators.common import while_active
from ..search.grid import PACKET_POINTS, gather_interleaved, interleave
from ..util import concat, no_single_lane
from .emission import EmitterPowers, emitter_powers, sample_emission
from .rays import spawn_ray
from .media import (SceneMedia, after_surface, emitter_media, free_flight, medium_table,
                    phase_context, sample_channel, scene_media, spawn_from_medium)
from .transport import has_null, is_null_pass, scene_lobes
from .records import (SCALE_HEADROOM_BITS, WI_BITS, decode_flux, encode_flux, flux_clamped,
                      flux_scale_for, oct_decode, oct_encode, pack_normal_depth, position_key,
                      record_bytes, unpack_caustic, unpack_depth, unpack_normal)

log = logging.getLogger("pmint")

#: Hard cap on path length when max_depth is -1 (infinite); paths cut by it are counted.
SAFETY_MAX_DEPTH = 1024
#: Photon paths traced per wavefront chunk (bounds the memory of in-flight state).
DEFAULT_CHUNK = 1 << 21
#: Paths traced first to predict the records of a whole pass (memory-budget check).
PILOT_PATHS = 1 << 14
#: No pilot where even the longest paths (every path ``max_depth`` records) stay within this
#: many bytes at the peak: the pilot's chunk runs every bounce kernel a second time, ~12 ms
#: of a 250 K-path pass at max_depth 10 (16 %, cornell-box-spheres). A constant, not the
#: machine's budget, so that a pass is chunked alike on every machine (one seed, one image).
PILOT_FREE_BYTES = 1 << 30
#: Bytes of in-flight state per path of a chunk (ray, flux, depth, flags, PCG32 state,
#: compaction indices and their gathered copies; an upper estimate).
PATH_STATE_BYTES = 256
#: Peak bytes per record while a pass is assembled, in units of record_bytes: each bounce
#: encodes its records in its own kernel and compacts them (per-bounce arrays are bounded by
#: the chunk, not by the pass), and past the pilot they are written into reserved arrays
#: (_RecordStore); bench/bench_memory.py measured 32 B of peak per extra record (1.33 x 24).
RECORD_PEAK_FACTOR = 2
#: Records reserved after the pilot: the predicted count times 1 + RESERVE_MARGIN (the
#: pilot's 16 K paths predict a pass to ~1 %); arrays that fill up grow by RESERVE_GROWTH.
RESERVE_MARGIN = 0.05
RESERVE_GROWTH = 1.25
#: A chunk's wavefront of at most this many live paths (Russian roulette's tail) is traced
#: on in one symbolic loop (_trace_tail), TAIL_STEPS bounces at a time, its records written
#: to TAIL_STEPS slots per path: 13 MB at most (twice in scenes with media, whose volume
#: records have arrays of their own). Measured at 250 K paths (/tmp A/B, one
#: process, three scenes): 1.03-1.06x at max_depth 10, 1.24-1.61x unbounded (sppm's and
#: photonmapper's default); 4 K-32 K lanes were alike. A constant, like PILOT_FREE_BYTES:
#: the records' order, hence float sums, is the same on every machine. In scenes with media
#: too (free flights and phase sampling in the loop, volume records in arrays of their
#: own), since 2026-12-24: paths in media are long (albedos near 1), and their tail as a
#: wavefront was mostly tracing and launching. scenes/glass-of-liquid.xml at 32², sppm, 4
#: iterations of 100 K paths: 2,900 kernels and 3.2-3.7 s per render (0.6 s in kernels)
#: as a wavefront, 465 kernels and 1.1 s with the loop; sppm iterations of 250 K paths at
#: 128² 1.3-2.9x faster (/tmp A/B, fog box, glass of liquid, volumetric caustic),
#: photonmapper renders 1.1-1.2x. Media were left out on 2026-12-22 after a full-suite
#: run aborted in Dr.Jit 1.5 ("jit_llvm_compile(): ... invalid redefinition of function
#: func_...", in SPPM's volume gather, a later kernel than the loop's, of
#: tests/test_media.py::test_medium_inside_a_dielectric_against_its_reference); the full
#: suites of 2026-12-24 with media in the loop did not abort.
TAIL_LANES = 1 << 14
TAIL_STEPS = 32
#: After this many delta scatterings in a row, Russian roulette survives with at most
#: DELTA_RUN_Q (flux / q: unbiased). Far from the origin a ray offset can start a photon
#: inside a glass sphere that rests on the floor, at an angle of total internal reflection:
#: q = min(1, Φ_new/Φ) is then 1 forever, and ~20 such photons per 50 000 paths ran to the
#: safety cap of 1024 bounces, 20x the time of the pass (issue 16). Paths of diffuse
#: scattering (the albedo-1 furnace) are unaffected.
DELTA_RUN = 16
DELTA_RUN_Q = 0.8


@dataclass
class PhotonMap:
    """Stored photon records (structure of arrays, 24 bytes each in RGB: tracing/records.py)
    and the bookkeeping of the pass.

    Kernels read the records with the ``gather_*`` methods, which decode in the kernel that
    gathers them; the decoded whole-map arrays (``flux``, ``wi``, ``normal``, ``depth``,
    ``caustic``) are for tests and tools.
    """
    position: object        # mi.Point3f, float32
    flux_code: object       # flux (already divided by n_paths): records.encode_flux
    wi_code: object         # mi.UInt32, octahedral unit vector pointing back along the photon
    nd_code: object         # mi.UInt32: normal (turned to the side the photon came from),
                            # depth (segments from the light, 1 = direct) and the caustic flag
    n_paths: int            # N in Φ_total / N: photon paths emitted for this map
    flux_scale: float = 1.0  # S of the shared-exponent flux (records.flux_scale_for)
    n_dropped: int = 0      # records dropped because their flux was not finite
    n_capped: int = 0       # paths cut by SAFETY_MAX_DEPTH
    n_rays: int = 0         # rays traced (one per path segment, for speed reports)
    n_clamped: int = 0      # records whose flux exceeded the scale (clamped)
    emitted_flux: list = field(default_factory=list)  # Φ_total per channel
    #: The volume photons of the same paths (scenes with media; None otherwise): records at
    #: real medium collisions, flux Φ·σ_s·Tr/p (the power scattered there: Σ_p Φ_p / V
    #: estimates σ_s times the fluence, tracing/media.py), wi pointing back along the
    #: photon, depth; the normal word carries no normal.
    volume: "PhotonMap | None" = None
    #: A packed map (:meth:`pack`): the grid whose packets hold the positions and the
    #: direction codes, and (``nd_code``, ``flux_code``) as 8-byte pairs.
    packed_in: object = None
    pairs: object = None

    def __len__(self) -> int:
        if self.pairs is not None:
            return dr.width(self.pairs) // 2
        return dr.width(self.nd_code) if self.nd_code is not None else 0

    # ------------------------------------------------------------------ in kernels
    @property
    def _scale(self):
        return dr.opaque(mi.Float, self.flux_scale)   # a literal would recompile per map

    @property
    def packed(self) -> bool:
        """Positions and direction codes in the grid's packets (:meth:`pack`)."""
        return self.pairs is not None

    def gather_position(self, j, mask=True) -> mi.Point3f:
        if self.packed:
            return self.packed_in.read(j, mask)[0]
        return dr.gather(mi.Point3f, self.position, j, mask)

    def _wi_code(self, j, mask):
        if self.packed:
            return self.packed_in.read(j, mask)[1]
        return dr.gather(mi.UInt32, self.wi_code, j, mask)

    def gather_codes(self, j, mask=True) -> tuple:
        """The raw (flux, wi, nd) codes of records ``j``."""
        if self.packed:
            nd, code = self._pair(j, mask)
            return code, self._wi_code(j, mask), nd
        return tuple(dr.gather(type(x), x, j, mask)
                     for x in (self.flux_code, self.wi_code, self.nd_code))

    def _pair(self, j, mask):
        q = dr.gather(mi.Vector2f, self.pairs, j, mask)
        code = q.y if dr.size_v(mi.Spectrum) == 1 else dr.reinterpret_array(mi.UInt32, q.y)
        return dr.reinterpret_array(mi.UInt32, q.x), code

    def gather_flux(self, j, mask=True) -> mi.Spectrum:
        if self.packed:
            return decode_flux(self._pair(j, mask)[1], self._scale)
        return decode_flux(dr.gather(type(self.flux_code), self.flux_code, j, mask), self._scale)

    def gather_wi(self, j, mask=True, code=None) -> mi.Vector3f:
        """The directions of records ``j``; ``code``: their codes where a query over a packed
        map's grid handed them (``range_query(word=True)``), None reads them."""
        return oct_decode(self._wi_code(j, mask) if code is None else code, WI_BITS)

    def gather_nd(self, j, mask=True) -> mi.UInt32:
        """The packed normal | depth | caustic word (unpack_normal / unpack_depth)."""
        if self.packed:
            return self._pair(j, mask)[0]
        return dr.gather(mi.UInt32, self.nd_code, j, mask)

    def gather_nd_flux(self, j, mask=True):
        """(normal | depth | caustic word, ``flux(ok)``): the word read where ``mask``
        holds, and a function giving the flux where ``ok`` (a subset of ``mask``) holds:
        one 8-byte packet read for both in a packed map, else the flux read by ``ok`` only."""
        if not self.packed:
            return self.gather_nd(j, mask), lambda ok: self.gather_flux(j, ok)
        nd, code = self._pair(j, mask)
        return nd, lambda ok: decode_flux(code, self._scale)

    def gather_normal(self, j, mask=True) -> mi.Normal3f:
        return unpack_normal(self.gather_nd(j, mask))

    def gather_depth(self, j, mask=True) -> mi.UInt32:
        return unpack_depth(self.gather_nd(j, mask))

    def pack(self, grid) -> "PhotonMap":
        """This map (in the order of the index-free ``grid``, :meth:`in_grid_order`) packed
        for queries over ``grid`` that read the records they visit (SPPM's gather, the
        photonmapper's estimates): ``wi_code`` goes beside each position in the grid's
        16-byte packets (``HashGrid.pack``; a query hands it to ``fn`` with ``word=True``),
        ``nd_code`` and ``flux_code`` into one 8-byte pair per record: a photon is read with
        two packet gathers instead of six 4-byte ones, at the same 24 bytes per record.
        Measured on an AMD EPYC (AVX2): SPPM's gather kernel 61 -> 40 ms (pool, 256², 250 K
        paths), images bit-identical. The packed map reads its records through the
        ``gather_*`` methods and the views (``position``, ``wi_code``, ``nd_code`` and
        ``flux_code`` are None); :meth:`take` gives an unpacked map.

        Consumes this map (its arrays are released as their packed copies exist: 16 bytes
        per record above the map's 24 while it runs). Returns it unchanged where the grid
        does not pack (``HashGrid.pack``: not with ``search.grid.PACKED_POINTS`` false, nor
        above ``PACKET_POINTS`` records, where the peak decides how large a pass fits in
        memory, as in :meth:`in_grid_order`)."""
        if len(self) == 0 or self.packed or not grid.pack(self.wi_code):
            return self
        # (the positions were the grid's arrays, which it dropped once packed)
        self.position = self.wi_code = None
        pairs = interleave([self.nd_code, self.flux_code], width=2)
        self.nd_code = self.flux_code = None
        return PhotonMap(None, None, None, None, self.n_paths, self.flux_scale, self.n_dropped,
                         self.n_capped, self.n_rays, self.n_clamped, list(self.emitted_flux),
                         packed_in=grid, pairs=pairs)

    # ------------------------------------------------------------------ whole-map views
    def _all(self):
        return dr.arange(mi.UInt32, len(self))

    def points(self) -> mi.Point3f:
        """The positions (a copy out of the grid's packets where the map is packed)."""
        return self.packed_in.points if self.packed else self.position

    @property
    def flux(self) -> mi.Spectrum:
        if self.packed:
            return self.gather_flux(self._all())
        return decode_flux(self.flux_code, self._scale)

    def _nd_codes(self) -> mi.UInt32:
        """Every record's normal | depth | caustic word (a copy where the map is packed)."""
        return self.gather_nd(self._all()) if self.packed else self.nd_code

    @property
    def wi(self) -> mi.Vector3f:
        return oct_decode(self._wi_code(self._all(), True) if self.packed else self.wi_code,
                          WI_BITS)

    @property
    def normal(self) -> mi.Normal3f:
        return unpack_normal(self._nd_codes())

    @property
    def depth(self) -> mi.UInt32:
        return unpack_depth(self._nd_codes())

    @property
    def caustic(self) -> mi.Bool:
        return unpack_caustic(self._nd_codes())

    def select(self, mask) -> "PhotonMap":
        """The records where ``mask`` holds (same bookkeeping; unpacked)."""
        return self.take(dr.compress(mask))

    def take(self, idx) -> "PhotonMap":
        """The records at indices ``idx``, in that order (same bookkeeping; unpacked)."""
        return PhotonMap(self.gather_position(idx), *self.gather_codes(idx),
                         self.n_paths, self.flux_scale, self.n_dropped, self.n_capped,
                         self.n_rays, self.n_clamped, list(self.emitted_flux))

    def in_grid_order(self, grid) -> "PhotonMap":
        """The records of an index-free grid (``HashGrid(..., index=False)`` over this map's
        positions) in its order, sharing its sorted positions; releases the grid's order.
        The grid then passes queries' callbacks indices into the returned map.

        Consumes this map. Up to ``PACKET_POINTS`` records the three codes are read through
        one 16-byte packet per record (search/grid.py's ``gather_interleaved``: one random
        read instead of three; the packets are 16 bytes per record while it runs); past it
        each array is released once its reordered copy exists, so the peak is the map plus
        one array, not two maps."""
        self.position = None          # the grid holds the sorted positions
        names = ("flux_code", "wi_code", "nd_code")
        if grid.n_points <= PACKET_POINTS:
            types = [type(getattr(self, k)) for k in names]
            flat = interleave([getattr(self, k) for k in names])
            for k in names:
                setattr(self, k, None)
            cols = gather_interleaved(flat, grid.order, types)
            del flat
            names = ()
        else:
            cols = []
        for name in names:
            x = getattr(self, name)
            y = dr.gather(type(x), x, grid.order)
            dr.eval(y)
            setattr(self, name, None)
            del x
            cols.append(y)
        grid.release_order()
        return PhotonMap(grid.points, *cols, self.n_paths, self.flux_scale, self.n_dropped,
                         self.n_capped, self.n_rays, self.n_clamped, list(self.emitted_flux))

    def total_flux(self) -> list:
        """Σ Φ_p per channel over all records (python floats)."""
        if len(self) == 0:
            return [0.0] * dr.size_v(mi.Spectrum)
        f = self.flux
        return [float(dr.sum(f[c])[0]) for c in range(dr.size_v(mi.Spectrum))]


def empty_map(n_paths: int, emitted=None) -> PhotonMap:
    flux_t = mi.Float if dr.size_v(mi.Spectrum) == 1 else mi.UInt32
    return PhotonMap(mi.Point3f(), flux_t(), mi.UInt32(), mi.UInt32(), n_paths,
                     emitted_flux=list(emitted or []))


def check_count(name: str, value, minimum: int = 1) -> int:
    """Validate an integer count parameter; raise ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value \
            or math.isinf(value) or int(value) != value or int(value) < minimum:
        raise ValueError(f"pmint: '{name}' must be an integer >= {minimum}, got {value!r}")
    return int(value)


def trace_photons(scene: mi.Scene, n_paths: int, seed: int = 0, max_depth: int = -1,
                  rr_depth: int = 1, caustic_only: bool = False,
                  powers: EmitterPowers | None = None, chunk_size: int = DEFAULT_CHUNK,
                  memory_budget: int | None = None, name: str = "n_paths",
                  null: bool | None = None, media: SceneMedia | None = None) -> PhotonMap:
    """Trace ``n_paths`` photon paths through ``scene`` and return the stored records.

    max_depth:    longest path in segments (-1: unbounded, cut at SAFETY_MAX_DEPTH and counted);
                  a photon reaching depth d is stored at depth d, so max_depth=1 stores direct light only.
    rr_depth:     Russian roulette starts at this depth (1: at every bounce, as in the seed).
    caustic_only: store only L S+ D records and end each path at its first non-delta
                  vertex (caustic map: nothing after that can be a caustic photon).
    memory_budget: bytes the records may take (default: half the machine's memory);
                  exceeding it raises MemoryError naming ``name`` (the caller's parameter,
                  e.g. ``photon_count``). A pilot of the first PILOT_PATHS paths predicts the
                  records of the whole pass, so a pass that cannot fit is refused before the
                  rest is traced (the running total is checked after every chunk too); no
                  pilot where the most records the pass could store fit PILOT_FREE_BYTES.
    null:         the scene has null BSDF components (None: from its BSDFs' flags); a pass
                  through one counts no segment (tracing/transport.py).
    media:        the scene's media (None: :func:`pmint.tracing.media.scene_media`). With
                  media, photons sample free flights and scatter in them, and the records
                  of real medium collisions form ``PhotonMap.volume`` (not stored with
                  ``caustic_only``, whose paths end at their first non-delta vertex).
    """
    n_paths = check_count(name, n_paths)
    if max_depth != -1:
        check_count("max_depth", max_depth, 1)
    check_count("rr_depth", rr_depth, 1)
    chunk_size = check_count("chunk_size", chunk_size)
    powers = powers or emitter_powers(scene)
    emitted = [sum(ch) for ch in zip(*powers.power_rgb)]   # Φ_total per channel
    if powers.distribution is None:
        log.warning("pmint: the scene has no emitter with positive power; no photons traced")
        return empty_map(n_paths, emitted)
    cap = SAFETY_MAX_DEPTH if max_depth < 0 else max_depth
    channels = dr.size_v(mi.Spectrum)
    budget = memory_budget if memory_budget is not None else _default_budget()

    rec_b = record_bytes(channels)
    if null is None:   # static: null passes are no bounce (tracing/transport.py)
        null = scene_lobes(scene).null
    if media is None:
        media = scene_media(scene)
    # Per emitter, the medium its photons start in (a table gathered by emitter index).
    em_media = medium_table(emitter_media(scene) + [None]) if media else None
    # The shared exponent's scale: from the emitted flux per path (known before tracing).
    scale = flux_scale_for(max(emitted) / n_paths if emitted else 0.0)

    def refuse(records, paths, what):
        return MemoryError(
            f"pmint: {name}={n_paths} photon paths would store more than the memory budget "
            f"({budget / 2**30:.1f} GiB at {RECORD_PEAK_FACTOR} x {rec_b} bytes per record; "
            f"{what} {records} records after {paths} paths): use fewer photons per pass")

    # Before anything is allocated: a pass needs at least the in-flight state of one chunk.
    if min(chunk_size, n_paths) * PATH_STATE_BYTES > budget:
        raise refuse(0, 0, "the wavefront alone exceeds it;")
    # The records of a path are known only by tracing it: the pilot chunk (the pass's first
    # PILOT_PATHS paths, the same photons whatever the chunking) predicts the pass.
    # Without it when the most records a pass could store fit anyway: one per path in the
    # caustic map (its paths end at their first store), else one per bounce. Null passes
    # count no bounce and may store (a mask's cut-outs): scenes with them keep the pilot.
    offsets = list(range(0, n_paths, chunk_size))
    worst = n_paths * (1 if caustic_only else cap) * rec_b * RECORD_PEAK_FACTOR
    if n_paths > PILOT_PATHS and chunk_size > PILOT_PATHS and \
            (null or worst > min(budget, PILOT_FREE_BYTES)):
        offsets = [0] + list(range(PILOT_PATHS, n_paths, chunk_size))
    store = _RecordStore()
    vstore = _RecordStore() if media else None
    n_dropped, n_capped, n_clamped, n_rays = 0, 0, 0, 0
    for i, offset in enumerate(offsets):
        n = (offsets[i + 1] if i + 1 < len(offsets) else n_paths) - offset
        dropped, capped, clamped, rays = _trace_chunk(
            scene, powers, n_paths, offset, n, seed, cap, rr_depth, caustic_only, scale,
            store.append, null, media, em_media, vstore.append if vstore is not None else None)
        n_rays += rays
        n_dropped += dropped
        n_capped += capped
        n_clamped += clamped
        stored = store.size + (vstore.size if vstore is not None else 0)
        done = offset + n
        if stored * rec_b * RECORD_PEAK_FACTOR > budget:
            raise refuse(stored, done, "stored")
        if i == 0 and done < n_paths:
            predicted = stored * n_paths // done
            if predicted * rec_b * RECORD_PEAK_FACTOR > budget:
                raise refuse(predicted, n_paths, f"predicted from {stored} records of the first "
                             f"{done} paths:")
            # The rest of the pass writes into arrays of the predicted size (+ the pilot's
            # noise): no list of parts and no concatenation, whose copy doubled the peak.
            for st in (store, vstore):
                if st is not None:
                    st.reserve(int(st.size * n_paths // done * (1.0 + RESERVE_MARGIN)) + 1024)
    if n_dropped:
        log.warning("pmint: dropped %d photon records with non-finite flux", n_dropped)
    if n_capped:
        log.warning("pmint: %d photon paths reached the safety cap of %d bounces",
                    n_capped, SAFETY_MAX_DEPTH)
    if n_clamped:
        log.warning("pmint: %d photon records had a flux over %g times the emitted flux per "
                    "path and were clamped to it (the records' shared-exponent range)",
                    n_clamped, 2.0 ** SCALE_HEADROOM_BITS)
    volume = None
    if vstore is not None:
        volume = (PhotonMap(*vstore.finish(), n_paths=n_paths, flux_scale=scale,
                            emitted_flux=emitted) if vstore.size else empty_map(n_paths, emitted))
    if store.size == 0:
        if volume is None or len(volume) == 0:
            log.warning("pmint: %d photon paths stored no photon: no path reached a non-delta "
                        "surface (a scene of only mirrors and glass, or lights facing nothing)",
                        n_paths)
        pm = empty_map(n_paths, emitted)
    else:
        pm = PhotonMap(*store.finish(), n_paths=n_paths, flux_scale=scale, emitted_flux=emitted)
    pm.n_dropped, pm.n_capped, pm.n_rays, pm.n_clamped = n_dropped, n_capped, n_rays, n_clamped
    pm.volume = volume
    return pm


class _RecordStore:
    """The records of a pass, appended bounce by bounce.

    Until :meth:`reserve` (the pilot chunk) the parts are kept in a list; afterwards they
    are written at opaque offsets (one kernel for every part) into preallocated arrays,
    which grow by RESERVE_GROWTH when the prediction was short, and :meth:`finish` returns
    views of the written prefix (``dr.reshape(..., shrink=True)``: no copy). The peak is the
    reserved records plus one bounce's part, instead of the parts and their concatenation.
    """

    def __init__(self):
        self.parts, self.buf, self.cap, self.size = [], None, 0, 0

    @staticmethod
    def types():
        return (mi.Point3f, mi.Float if dr.size_v(mi.Spectrum) == 1 else mi.UInt32,
                mi.UInt32, mi.UInt32)

    def append(self, rec) -> None:
        w = dr.width(rec[3])
        if self.buf is None:
            self.parts.append(rec)
        else:
            self._write(rec, w)
        self.size += w

    def reserve(self, capacity: int) -> None:
        self.buf = [dr.empty(t, capacity) for t in self.types()]
        self.cap, at = capacity, self.size
        self.size = 0
        parts, self.parts = self.parts, []
        for rec in parts:
            w = dr.width(rec[3])
            self._write(rec, w)
            self.size += w
        assert self.size == at

    def _write(self, rec, w: int) -> None:
        if self.size + w > self.cap:
            cap = max(int(self.cap * RESERVE_GROWTH), self.size + w)
            log.info("pmint: photon records exceed the reserved %d; growing to %d", self.cap, cap)
            old, self.buf = self.buf, [dr.empty(t, cap) for t in self.types()]
            self.cap = cap
            idx = dr.arange(mi.UInt32, self.size)
            for b, x in zip(self.buf, old):
                dr.scatter(b, dr.gather(type(x), x, idx), idx)
            dr.eval(*self.buf)
            del old
        idx = dr.arange(mi.UInt32, w) + dr.opaque(mi.UInt32, self.size)
        for b, x in zip(self.buf, rec):
            dr.scatter(b, x, idx)
        dr.eval(*self.buf)

    def finish(self) -> list:
        if self.buf is None:
            # Column by column, each part's column released once copied. One part is
            # copied too: a small pass is one part, or two where its tail loop handed paths
            # back (_trace_tail), and both run the same kernels (none new in a later pass).
            cols = []
            for c in range(4):
                col = [p[c] for p in self.parts]
                for p in self.parts:
                    p[c] = None
                cols.append(concat(col, copy=True))
                del col
            self.parts = []
            return cols
        n = self.size
        view = lambda x: dr.reshape(x, n, shrink=True)
        p = self.buf[0]
        out = [mi.Point3f(view(p.x), view(p.y), view(p.z))] + [view(b) for b in self.buf[1:]]
        self.buf = None
        return out


def _default_budget() -> int:
    try:
        import os
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def _trace_chunk(scene, powers, n_total, offset, n, seed, cap, rr_depth, caustic_only, scale,
                 sink, null=False, media=None, em_media=None, vsink=None):
    """One chunk of photon paths [offset, offset + n) of the pass; ``sink`` gets its encoded
    records, lists [position, flux, wi, normal|depth|caustic]. A wavefront (one compacted
    kernel per bounce) while more than TAIL_LANES paths are alive, then
    :func:`_trace_tail`, one symbolic loop: the same bounce (:func:`_bounce`) and,
    per path, the same random numbers, so the same records either way (in another order).
    ``null``: the scene has null BSDF components; a photon sampling one passes through and
    the pass counts no segment (depth) and no delta scattering (tracing/transport.py).
    ``media`` (a SceneMedia that is present): photons carry their medium, sample a free
    flight on every segment and scatter at real collisions (tracing/media.py), whose records
    go to ``vsink``; ``em_media`` is the table of the emitters' media."""
    has_media = bool(media)
    # One PCG32 stream per global path index (the constructor adds arange(n) to both).
    init = (int(seed) * 0x9E3779B97F4A7C15 + 0x853C49E6748FEA9B) % (1 << 64)
    # PCG32(n, ...) adds arange(n) to both arguments: offset them so stream = global index.
    rng = mi.PCG32(n, initstate=dr.opaque(mi.UInt64, (init + offset) % (1 << 64)),
                   initseq=dr.opaque(mi.UInt64, offset))
    ray, flux, em_idx = sample_emission(scene, powers, n_total, rng)
    depth = dr.full(mi.UInt32, 1, n)       # segments travelled when the ray hits
    specular = dr.full(mi.Bool, True, n)   # only delta (or null) scattering so far
    bent = dr.full(mi.Bool, False, n)      # at least one delta reflection/refraction
    run = dr.zeros(mi.UInt32, n)           # delta scatterings in a row just before the hit
    alive = dr.max(flux, axis=0) > 0
    state = [ray, flux, depth, specular, bent, run]
    if has_media:
        medium = dr.gather(mi.MediumPtr, em_media, em_idx)
        state += [medium, sample_channel(rng.next_float32(), media.spectral)]
    k = _Pass(scene, cap, rr_depth, caustic_only, scale, null, media)
    volume = has_media and not caustic_only
    # Stored, every lane its own (literals such as depth 1, one-lane fields such as the
    # rays' time, would stay broadcasts): the tail loop's kernel is then the same on the
    # pass's first bounce and on paths that come back to it after TAIL_STEPS.
    state = [_widen(x, n) for x in state]
    dr.make_opaque(*state, rng.state, rng.inc, alive)
    rays = 0

    while True:
        # ----------------------- compact the wavefront -----------------------
        idx = dr.compress(alive)
        live = dr.width(idx)
        if live == 0:
            break
        # A lone lane goes in twice, the copy masked out of storing and scattering below.
        idx = no_single_lane(idx)
        pad = dr.arange(mi.UInt32, dr.width(idx)) >= dr.opaque(mi.UInt32, live)
        g = lambda x: dr.gather(type(x), x, idx)
        state = [g(x) for x in state]
        rng_state, rng_inc = g(rng.state), g(rng.inc)
        rng = mi.PCG32(rng)
        rng.state, rng.inc = rng_state, rng_inc
        if live <= TAIL_LANES:
            state, rng, alive, steps = _trace_tail(k, state, rng, ~pad, sink,
                                                   vsink if volume else None)
            rays += steps
            continue
        rays += live
        b = _bounce(k, state, rng, ~pad)
        # One kernel per bounce: intersection, BSDF sampling and the records to store.
        dr.eval(b.alive, *b.state, rng.state, rng.inc, *b.rec, b.keep,
                *((*b.vrec, b.vkeep) if volume else ()))
        for rec, keep, out in ((b.rec, b.keep, sink),) + (((b.vrec, b.vkeep, vsink),)
                                                          if volume else ()):
            sidx = dr.compress(keep)
            if dr.width(sidx) > 0:
                rec = [dr.gather(type(x), x, sidx) for x in rec]
                dr.eval(*rec)
                out(rec)
        state, alive = b.state, b.alive
        del b, rec   # the wavefront's arrays go before the next bounce's are made
    dropped, capped, clamped = (int(c) for c in k.counts.numpy())
    return dropped, (capped if cap == SAFETY_MAX_DEPTH else 0), clamped, rays


def _widen(x, n: int):
    """``x`` (an array or a Dr.Jit struct such as Ray3f) with its one-lane leaves made ``n``
    lanes wide."""
    fields = getattr(type(x), "DRJIT_STRUCT", None)
    if fields:
        for f in fields:
            setattr(x, f, _widen(getattr(x, f), n))
        return x
    return dr.gather(type(x), x, dr.zeros(mi.UInt32, n)) if dr.width(x) == 1 < n else x


class _Pass:
    """What every bounce of a chunk shares: the scene, the pass's parameters, the contexts,
    and ``counts`` (dropped, capped, clamped records), added to by the bounce kernels
    themselves (atomics on rare events: no reduction and host read per bounce)."""

    def __init__(self, scene, cap, rr_depth, caustic_only, scale, null, media):
        self.scene, self.cap, self.rr_depth = scene, cap, rr_depth
        self.caustic_only, self.null, self.media = caustic_only, null, media
        self.scale = dr.opaque(mi.Float, scale)
        self.ctx = mi.BSDFContext(mi.TransportMode.Importance)
        if media:
            self.pctx = phase_context()
            self.pctx.mode = mi.TransportMode.Importance
        self.counts = dr.zeros(mi.UInt32, 3)
        dr.make_opaque(self.counts)

    def count(self, which: int, mask) -> None:
        dr.scatter_add(self.counts, mi.UInt32(1), mi.UInt32(which), mask,
                       mode=dr.ReduceMode.Direct)


@dataclass
class _Bounced:
    state: list      # the next segment's [ray, flux, depth, specular, bent, run]
                     # (+ [medium, channel] in scenes with media)
    alive: object    # the path goes on
    rec: list        # the surface record of this hit, encoded; stored where ``keep``
    keep: object
    vrec: list = None   # the volume record of a real medium collision; stored where ``vkeep``
    vkeep: object = None


def _bounce(k: _Pass, state, rng, active) -> _Bounced:
    """One bounce of the lanes in ``active``: intersect (and the free flight in media),
    encode the record to store, sample the BSDF (or the phase function) in importance
    transport, Russian roulette. Random numbers from ``rng`` (advanced in place) in the
    order free flight, BSDF (3), phase function (3), roulette (1)."""
    scene, media, null, caustic_only = k.scene, k.media, k.null, k.caustic_only
    has_media = bool(media)
    ray, flux, depth, specular, bent, run = state[:6]
    si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=False, active=active)
    flux0 = flux   # before the free flight: Russian roulette compares against it
    if has_media:
        medium, channel = state[6], state[7]
        # The free flight to the surface: a real collision first, or the surface with
        # the weight Tr/p (1 in gray homogeneous media).
        mei, scat, fw = free_flight(medium, ray, si.t, rng, channel, active,
                                    media.heterogeneous)
        flux = flux * fw
        scat &= active
    hit = si.is_valid() & active
    if has_media:
        hit &= ~scat
    bsdf = si.bsdf(ray)
    smooth = mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
    caustic = specular & bent   # L S+ so far: a caustic photon
    finite = dr.all(dr.isfinite(flux), axis=0)
    store = hit & smooth
    if caustic_only:
        store &= caustic
    keep = store & finite
    bad = store & ~finite
    n_side = dr.mulsign(si.n, dr.dot(si.n, -ray.d))
    # Encoded in the bounce's kernel: 24 bytes per lane.
    rec = [si.p, encode_flux(flux, k.scale, position_key(si.p)), oct_encode(-ray.d, WI_BITS),
           pack_normal_depth(n_side, depth, caustic)]
    over = keep & flux_clamped(flux, k.scale)
    vrec = vkeep = None
    if has_media and not caustic_only:
        # The scattered flux Φ σ_s Tr/p (σ_s/σ_t = the albedo in gray homogeneous media:
        # no more than the photon's flux, whatever σ_t; Jensen & Christensen 1998).
        flux_s = flux * mi.Spectrum(mei.sigma_s)
        finite_s = dr.all(dr.isfinite(flux_s), axis=0)
        vkeep = scat & finite_s & (dr.max(flux_s, axis=0) > 0)
        bad |= scat & ~finite_s
        vrec = [mei.p, encode_flux(flux_s, k.scale, position_key(mei.p)),
                oct_encode(-ray.d, WI_BITS), pack_normal_depth(-ray.d, depth, caustic)]
        over |= vkeep & flux_clamped(flux_s, k.scale)

    # ----------------------- scatter (importance transport) -----------------------
    go = hit & finite
    if caustic_only:
        # Nothing after a non-delta vertex can be a caustic photon (a null pass through
        # one, e.g. a mask's cut-outs, is no vertex: checked once sampled, below).
        go &= (~smooth | has_null(bsdf.flags())) if null else ~smooth
    bs, bsdf_w = bsdf.sample(k.ctx, si, rng.next_float32(),
                             mi.Point2f(rng.next_float32(), rng.next_float32()), go)
    flux_new = flux * bsdf_w
    go &= (bs.pdf > 0) & (dr.max(flux_new, axis=0) > 0)
    if caustic_only and null:
        go &= ~smooth | is_null_pass(bs)
    wo = si.to_world(bs.wo)
    n_ray = spawn_ray(si, wo)
    is_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
    if has_media and not caustic_only:
        # A real collision scatters: σ_s times the phase function's sampling weight.
        go_m = scat & finite_s
        phase = mei.medium.phase_function()
        wo_m, phase_w, phase_pdf = phase.sample(
            k.pctx, mei, rng.next_float32(), mi.Point2f(rng.next_float32(), rng.next_float32()),
            go_m)
        flux_m = flux_s * phase_w
        go_m &= (phase_pdf > 0) & (dr.max(flux_m, axis=0) > 0)
        flux_new = dr.select(go_m, flux_m, flux_new)
        n_ray = dr.select(go_m, spawn_from_medium(mei, wo_m), n_ray)
        is_delta &= ~go_m
        go |= go_m
    # Russian roulette (seed: q = min(1, max Φ_tentative / max Φ)).
    q = dr.minimum(1.0, dr.max(flux_new, axis=0) / dr.maximum(dr.max(flux0, axis=0), 1e-30))
    q = dr.select(depth >= k.rr_depth, q, 1.0)
    q = dr.select(run >= DELTA_RUN, dr.minimum(q, DELTA_RUN_Q), q)
    go &= rng.next_float32() < q
    n_flux = dr.select(go, flux_new / dr.maximum(q, 1e-30), 0.0)
    n_specular = specular & is_delta   # (a null pass keeps a caustic path caustic)
    n_run = dr.select(is_delta, run + 1, 0)
    n_depth = depth + 1
    if null:
        passed = is_null_pass(bs) & hit
        n_run = dr.select(passed, run, n_run)
        n_depth = dr.select(passed, depth, n_depth)
    n_bent = bent | (hit & (mi.has_flag(bs.sampled_type, mi.BSDFFlags.DeltaReflection)
                            | mi.has_flag(bs.sampled_type, mi.BSDFFlags.DeltaTransmission)))
    k.count(0, bad)
    k.count(1, go & (depth >= k.cap))
    k.count(2, over)
    n_state = [n_ray, n_flux, n_depth, n_specular, n_bent, n_run]
    if has_media:
        # Leaving a surface that bounds a medium: the medium of the side it leaves into.
        n_state += [dr.select(hit, after_surface(si, wo, medium), medium), channel]
    return _Bounced(n_state, go & (depth < k.cap), rec, keep, vrec, vkeep)


def _trace_tail(k: _Pass, state, rng, go, sink, vsink=None):
    """Russian roulette's tail: the paths ``go`` of a small wavefront (at most TAIL_LANES),
    traced on in ONE symbolic loop of :func:`_bounce` for up to TAIL_STEPS bounces each,
    instead of a compacted kernel per bounce (each costs ~1 ms of tracing and launching
    however few its lanes: a 250 K-path pass had 40 of its 49 bounces below 5 K lanes).
    Records go to slot (lane, step) of TAIL_STEPS x lanes arrays (surface records; with a
    ``vsink``, the volume records to arrays of their own, given to it) and are compacted
    once (a deterministic order, unlike atomic counters). Returns the state after the loop,
    the paths still alive (they reached TAIL_STEPS: the loop takes them on again) and the
    rays traced."""
    w = dr.width(go)
    base = dr.arange(mi.UInt32, w) * TAIL_STEPS
    outs = [(sink, [dr.empty(t, w * TAIL_STEPS) for t in _RecordStore.types()],
             dr.zeros(mi.Bool, w * TAIL_STEPS))]
    if vsink is not None:
        outs.append((vsink, [dr.empty(t, w * TAIL_STEPS) for t in _RecordStore.types()],
                     dr.zeros(mi.Bool, w * TAIL_STEPS)))
    for _, buf, kept in outs:
        dr.make_opaque(kept)
        dr.eval(*buf)

    def body(step, running, go, rng, *st):
        b = _bounce(k, list(st), rng, running)
        slot = base + step
        for (_, buf, kept), rec, keep in zip(outs, (b.rec, b.vrec), (b.keep, b.vkeep)):
            for x, y in zip(buf, rec):
                dr.scatter(x, y, slot, keep)
            dr.scatter(kept, True, slot, keep)
        step = step + 1
        return (step, b.alive & (step < TAIL_STEPS), b.alive, rng, *b.state)

    start = (dr.opaque(mi.UInt32, 0, w), mi.Bool(go), mi.Bool(go), mi.PCG32(rng), *state)
    labels = ("step", "running", "go", "rng") + tuple(f"s{i}" for i in range(len(state)))
    step, _, go, rng, *state = while_active(start, body, labels, "pmint photon tail")
    # One eval of every output: an output left lazy would run the loop's kernel (and its
    # scatters) again when read. rng.inc is the input's (common.keep_increments), a gather
    # of the compaction: stored here, in the loop's kernel, it needs no kernel of its own
    # when paths come back to the loop (one that only such passes would run).
    dr.eval(step, go, rng.state, rng.inc, *state, *(x for o in outs for x in o[1] + [o[2]]))
    steps = int(dr.sum(step)[0])
    for out, buf, kept in outs:
        sidx = dr.compress(kept)
        if dr.width(sidx) > 0:
            rec = [dr.gather(type(x), x, sidx) for x in buf]
            dr.eval(*rec)
            out(rec)
    return list(state), rng, go, steps
