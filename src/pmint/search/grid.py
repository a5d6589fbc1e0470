"""Hashed uniform grid over points: the one spatial search every density estimate uses.

Photon mapping, SPPM and VCM's vertex merging all ask the same question: which stored
points lie within a radius of a query point? This module answers it with the hashed uniform
grid of SmallVCM's ``HashGrid`` (Georgiev and Davidovic), written for Dr.Jit.

Build (sort by slot, count per slot, exclusive prefix sum)
    Each point gets an integer cell ``c = floor((x - origin) / cell_size)``, measured from the
    bounding-box minimum of the points so that float32 positions far from the world origin
    still give small, exact cell coordinates. The cell is hashed into one of ``table_size``
    slots. The points are sorted by slot, so that each slot owns the contiguous range
    ``[cell_offsets[h], cell_offsets[h + 1])`` of the sorted arrays; the offsets are the
    exclusive prefix sum of the per-slot counts.

    SmallVCM places points with one counting-sort scatter; here the sort is a stable LSD
    radix sort over the slot's bits only (``_argsort_below``: the counting-sort passes of
    ``dr.argsort``, two instead of its three for tables up to 2^24 slots). An atomic placement
    (``scatter_inc``) orders the points of a slot by thread scheduling, so float sums over a
    cell would change from run to run; the radix sort is deterministic, keeps increasing
    point index within a slot, and measured about 3x faster for 4 M points on LLVM. The grid
    keeps the sorted points (12 bytes) and the order (original index per sorted position,
    4 bytes; handed to the caller in the index-free mode) plus 4 bytes per slot.

Layout of the sorted points (``PACKED_POINTS``)
    Where ``PACKED_POINTS`` holds (machines without AVX-512), an indexed grid stores each
    sorted point as one 16-byte packet (x, y, z, original index) and a query reads it with one
    packet gather, the index with it; otherwise as three float arrays and the order, a query
    reading three 4-byte gathers. Same 16 bytes per point, same results bit for bit. An
    index-free grid keeps the three arrays (its caller shares them as its positions) until
    :meth:`HashGrid.pack` puts one word of the caller's per point beside them (photon maps'
    directions, the irradiance cache's normals). On an AMD EPYC with AVX2 (2026-12-24,
    ``bench/bench_grid.py --baseline``, one process) the packets made k-NN 1.6-1.75x faster
    (k = 50, 1 M points: 0.34-0.37 -> 0.55-0.62 M queries/s) and SPPM's gather kernel 1.5x
    (pool, 250 K paths); on an Intel Xeon with AVX-512, whose gathers are fast, the arrays had
    measured 1.3-1.4x faster (2026-12-15). ``bench/bench_speed.py --layouts`` compares the two
    on the integrators, in one process.

    The slot of a cell is its Morton code inside blocks of ``2^b`` cells per axis, plus
    Teschner et al.'s (2003) hash of the block coordinates (SmallVCM's hash). Neighbouring
    cells thus land in nearby slots and their points in nearby memory. Queries are bound by
    memory latency: for spatially coherent queries this measured 1.6x faster than the plain
    hash.

Query (one flattened loop)
    A query visits every cell of the box ``floor((p -+ r - origin) / cell_size)`` (per axis,
    clamped to the occupied cells): about 2 x 2 x 2 cells when ``r = cell_size / 2``, fewer
    for smaller radii. The visit is ONE symbolic ``dr.while_loop`` whose state is the current
    cell, the cursor ``j`` into the sorted arrays, the end of the current slot's range and the
    accumulator. Each iteration processes the next few points of the range (2 or 4, unrolled:
    the cell step below runs on every SIMD lane every iteration, so it is amortised) and,
    once the range is exhausted, steps to the next cell of the box and loads its slot range.
    A range query whose callback costs more than looking at a point (``scan``) instead looks
    at up to a few points per iteration and calls the callback once, on the first inside.
    Nested symbolic loops are avoided on purpose: they gave wrong results in this project's
    experiments (``shared/guide/DRJIT_NOTES.md``), and a flat loop keeps SIMD lanes busier.
    A query may itself run inside a caller's symbolic loop (VCM merging at camera vertices).

    Two cells of a box may hash to the same slot. Each point's own cell is recomputed from its
    stored position (the build's float expression, so bit-identical) and a point is accepted
    only while its own cell is being visited: every point is seen at most once, whatever the
    collisions and however many cells the box has.

Exactness
    A point ``x_j`` is inside a query ``(p, r)`` iff ``|x_j - p|^2 <= r^2`` in float32
    (inclusive). The cell box is widened by a few float32 ulps of ``p`` and ``r`` so that every
    point passing that test lies in a visited cell; the widening may visit an extra cell but
    never changes a result.

k nearest neighbours
    ``HashGrid.knn`` finds the exact float32 k-th smallest squared distance by histogram
    refinement (a radix select): each pass visits the points whose squared distance lies in the
    current bracket ``(lo, hi]``, counts them into ``KNN_BINS`` sub-brackets and keeps the
    ``KNN_LIST`` smallest values in registers. A lane is done when the wanted rank falls in
    that list (or the bracket holds a single value); otherwise its bracket shrinks to the
    sub-bracket holding the rank. Per-lane heaps in ``dr.alloc_local`` were wrong in symbolic
    mode here (DRJIT_NOTES.md); this design keeps every per-lane datum in loop registers.
"""

from __future__ import annotations

import math
import warnings
from typing import Callable

import drjit as dr
import mitsuba as mi

from ..util import no_single_lane

__all__ = ["HashGrid", "KNN_BINS", "KNN_LIST", "KNN_MAX_PASSES", "PACKED_POINTS",
           "PACKET_POINTS", "SCAN_HEAVY", "gather_interleaved", "interleave"]

# Teschner et al., "Optimized Spatial Hashing for Collision Detection of Deformable Objects"
# (2003); the primes of SmallVCM's HashGrid::GetCellIndex.
_HASH_PRIMES = (73856093, 19349663, 83492791)

# Cell coordinates are converted to int32; keep a margin below 2^31 for the clamp at +1 cell.
_MAX_CELLS_PER_AXIS = 2 ** 31 - 1024

# Points taken per loop iteration before the cell step: the step (hash, two gathers) runs
# every iteration on every SIMD lane, so amortising it measured 1.4x (2) and 1.8x (4)
# faster. range_query calls the user's fn that many times per iteration, so it takes 2.
_UNROLL = 4
_UNROLL_FN = 2
_UNROLL_KNN = 4
#: ``range_query``'s ``scan`` for callbacks that decode a stored photon or light vertex and
#: evaluate its BSDF term, where most points looked at lie outside the radius: SPPM's gather
#: (1.2-1.3x faster), VCM's merging (1-6 % of an iteration) and the photonmapper's irradiance
#: precomputation (1.07-1.19x, 2026-12-24; an earlier measurement had seen no gain). Measured
#: no faster: the photonmapper's k-NN estimates (r_k holds the k photons; again on
#: 2026-12-24), its cache lookups (cheap callbacks), merging and gathering at medium vertices.
SCAN_HEAVY = 2


def _has_avx512() -> bool:
    """Whether this x86 CPU has AVX-512 (Dr.Jit's LLVM backend then runs 16 lanes wide with
    fast hardware gathers); False elsewhere and where /proc/cpuinfo cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


#: Sorted points as 16-byte packets (x, y, z, w), read by one packet gather per point
#: (module docstring, "Layout"): on machines without AVX-512. Read when a grid is built, so a
#: test or a measurement may set it; results are the same either way.
PACKED_POINTS = not _has_avx512()

#: Sub-brackets counted per k-NN pass (one register counter each).
KNN_BINS = 16
#: Smallest squared distances kept per lane and k-NN pass (two min/max ops each per point).
KNN_LIST = 16
#: Bound on k-NN refinement passes; see :meth:`HashGrid.knn` for what happens past it.
KNN_MAX_PASSES = 6
# List passes by rank kk inside the bracket: (kk from, kk to, list length). A list one longer
# than the rank also tells the count within r_k (no count pass) unless values tie.
_KNN_LIST_GROUPS = ((1, 3, 4), (4, 7, 8), (8, KNN_LIST, KNN_LIST))


# ---------------------------------------------------------------------- helpers

def _part1by2(v):
    """Spread the low 10 bits of ``v`` to every third bit (one Morton code component)."""
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


def _next_pow2(v: int) -> int:
    return 1 << max(0, int(v) - 1).bit_length()


#: Widest digit of :func:`_argsort_below`'s radix passes, per backend. On LLVM the number of
#: passes is what costs: digits of 10 to 16 bits measured alike at equal passes, one 19-bit
#: pass 3.4x slower than two of 10 and 9 bits; 12 keeps tables up to 2^24 slots at two. On
#: CUDA, Dr.Jit's own 8 bits (its bucket counts live in shared memory).
_DIGIT_BITS = {dr.JitBackend.LLVM: 12, dr.JitBackend.CUDA: 8}


def _argsort_below(keys: mi.UInt32, bound: int) -> mi.UInt32:
    """``dr.argsort(keys)`` for keys known to lie in ``[0, bound)``: the same permutation
    (stable: equal keys keep increasing index), by LSD radix passes over only the
    ``ceil(log2 bound)`` bits the keys use, in digits of even width.

    ``dr.argsort`` sorts all 32 bits, three 11-bit passes on LLVM; a grid's slots
    (``table_size`` <= 2^23 here) need two: 1.7-1.9x faster for 0.24-4 M keys (the hashed
    slots of surface points, /tmp micro-benchmark on AVX-512). Each pass is
    ``dr.detail.block_mkperm`` (the counting sort under ``dr.argsort``) on one digit of the
    keys in the order so far."""
    n = dr.width(keys)
    bits = max(1, (int(bound) - 1).bit_length())
    digit = _DIGIT_BITS.get(dr.backend_v(keys))
    mkperm = getattr(getattr(dr, "detail", None), "block_mkperm", None)
    if n <= 1 or digit is None or mkperm is None:
        return dr.argsort(keys)
    passes = -(-bits // digit)
    widths = [bits // passes + (i < bits % passes) for i in range(passes)]
    perm, shift = None, 0
    for w in widths:
        # (opaque shift and mask: tables of any size share the digit kernels)
        d = (keys if perm is None else dr.gather(mi.UInt32, keys, perm)) >> \
            dr.opaque(mi.UInt32, shift)
        d = d & dr.opaque(mi.UInt32, (1 << w) - 1)
        dr.eval(d, perm)   # (one kernel: this digit and the order so far)
        p = mkperm(d, n, 1 << w)
        perm = p if perm is None else dr.gather(mi.UInt32, perm, p)
        shift += w
    return perm


#: Most points whose per-point arrays are reordered through 16-byte packets
#: (:func:`interleave`, :func:`gather_interleaved`: the grid's sorted points, photon records
#: in grid order, the irradiance cache); more gather each array apart. The packets' copy
#: raised the peak of an SPPM pass by 12 bytes per photon record (of ~120;
#: bench/bench_memory.py --what sppm_pass): below this size that is at most 64 MiB, above
#: it the peak decides how large a pass fits in memory.
PACKET_POINTS = 1 << 22

def _is_word_array(x) -> bool:
    """A flat Dr.Jit array of 32-bit floats or integers."""
    return dr.is_jit_v(x) and dr.depth_v(x) == 1 and dr.type_v(x) in (
        dr.VarType.Float32, dr.VarType.UInt32, dr.VarType.Int32)


def interleave(arrays, width: int = 4) -> mi.Float:
    """Up to ``width`` (4, or 2) 32-bit arrays of one width (``mi.Float``, ``mi.UInt32``,
    ``mi.Int32``) as one packet of ``width`` words per index (16 or 8 bytes), in their order
    (one kernel of sequential writes), to be read in another order by
    :func:`gather_interleaved` (``width`` 4) or a ``dr.gather`` of ``mi.Vector2f``."""
    arrays = list(arrays)
    if width not in (2, 4) or not 1 <= len(arrays) <= width or \
            not all(_is_word_array(x) for x in arrays):
        raise ValueError(f"interleave(): one to {width} mi.Float/UInt32/Int32 arrays "
                         f"(width 2 or 4), got {[type(x).__name__ for x in arrays]}")
    n = dr.width(arrays[0])
    words = [x if type(x) is mi.Float else dr.reinterpret_array(mi.Float, x) for x in arrays]
    words += [mi.Float(0.0)] * (width - len(words))
    flat = dr.empty(mi.Float, width * n)
    dr.scatter(flat, (mi.Vector4f if width == 4 else mi.Vector2f)(*words),
               dr.arange(mi.UInt32, n))
    dr.eval(flat)
    return flat


def gather_interleaved(flat: mi.Float, perm: mi.UInt32, types) -> list:
    """``[a[perm] for a in arrays]`` of :func:`interleave`'s packets (``types``: the arrays'
    types): one packet gather per lane, a single cache line, instead of one random 4-byte
    gather per array: the grid's points 2.7-4.5x faster for 0.25-4 M points in random order
    (/tmp micro-benchmark on AVX-512)."""
    q = dr.gather(mi.Vector4f, flat, perm)
    out = [q[i] if tp is mi.Float else dr.reinterpret_array(tp, q[i])
           for i, tp in enumerate(types)]
    dr.eval(*out)
    return out


def _tree_map(f, tree):
    """Apply ``f`` to every leaf of a tuple/list/dict/NamedTuple PyTree."""
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        return type(tree)(*(_tree_map(f, t) for t in tree))
    if isinstance(tree, (tuple, list)):
        return type(tree)(_tree_map(f, t) for t in tree)
    if isinstance(tree, dict):
        return {k: _tree_map(f, v) for k, v in tree.items()}
    return f(tree)


def _fresh_leaf(x):
    # Two loop-state slots that are one Python object (an `init` such as (z, z)) could give
    # wrong results in dr.while_loop until drjit PRs #505/#510 (after 1.5); a copy is free.
    if not isinstance(x, dr.ArrayBase):
        raise TypeError(
            "range_query(): every leaf of `init` must be a Dr.Jit array (e.g. mi.Float(0), "
            f"mi.Color3f(0)), got {type(x).__name__}: symbolic loops do not track Python "
            "scalars")
    return type(x)(x)


def _masked_add(acc, value, mask):
    """``acc + value`` on lanes where ``mask`` holds, leaf by leaf over a PyTree."""
    if isinstance(acc, tuple) and hasattr(acc, "_fields"):
        return type(acc)(*(_masked_add(a, v, mask) for a, v in zip(acc, value)))
    if isinstance(acc, (tuple, list)):
        if not isinstance(value, (tuple, list)) or len(value) != len(acc):
            raise TypeError("range_query(): `fn` must return the PyTree structure of `init`")
        return type(acc)(_masked_add(a, v, mask) for a, v in zip(acc, value))
    if isinstance(acc, dict):
        return {k: _masked_add(acc[k], value[k], mask) for k in acc}
    return dr.select(mask, acc + value, acc)


def _next_up(x):
    """Smallest float32 above ``x`` (finite ``x >= 0``)."""
    return dr.reinterpret_array(mi.Float, dr.reinterpret_array(mi.UInt32, x) + 1)


def _next_down(x):
    """Largest float32 below ``x`` (finite ``x > 0``)."""
    return dr.reinterpret_array(mi.Float, dr.reinterpret_array(mi.UInt32, x) - 1)


def _radius_of(d2):
    """Smallest float32 ``r >= 0`` with ``fl(r * r) >= d2``, so that a range query of radius
    ``r`` includes a point at squared distance ``d2``: ``sqrt`` alone may land one ulp short
    (or, with an approximate sqrt, long)."""
    r = dr.sqrt(d2)
    for _ in range(2):
        r = dr.select(r * r < d2, _next_up(r), r)
    down = _next_down(r)
    return dr.select((r > 0.0) & dr.isfinite(r) & (down * down >= d2), down, r)


# ---------------------------------------------------------------------- the grid

class HashGrid:
    """Hashed uniform grid over points (sort by slot, count per slot, exclusive prefix sum).

    Args:
        positions: the points (``mi.Point3f``, ``n`` lanes), copied and detached.
        cell_size: edge length of a grid cell; choose ``2 * max radius``. A query of radius
            ``r <= cell_size / 2`` then visits about 2 x 2 x 2 cells; any larger radius is
            still answered exactly, visiting about ``(2 r / cell_size + 1)^3`` cells. (Cells
            down to ~``radius`` can be faster for points filling a volume: fewer rejected
            points, more cells.) Must be finite and positive.
        table_size: number of hash-table slots, rounded up to a power of two. Default: the
            next power of two ``>= max(2 n, 1024)``. A small table only costs time (more
            points per slot, rejected by their cell); results do not change.
        active: optional mask of the points to include; the others are excluded from every
            query. Points with a non-finite coordinate are always excluded.

    Raises:
        ValueError: ``cell_size`` is not finite and positive, or the points span
            ``2**31`` cells or more along an axis; ``table_size`` is not positive.

    Attributes:
        n_points (int): number of points stored (active and finite).
        cell_size (float): the cell edge.
        table_size (int): number of hash-table slots (a power of two).
        origin (mi.Point3f): one lane, the bounding-box minimum of the stored points (0 for
            an empty grid); cell coordinates are measured from it.
        order (mi.UInt32): ``n_points`` lanes, original point indices sorted by slot
            (increasing within a slot); with ``index=False`` until :meth:`release_order`.
        points (mi.Point3f): the stored points in sorted order (with ``index=False`` the
            grid's only per-point array; callers may share it as their positions). Packed
            grids (module docstring, "Layout") read it out of their packets on each access.
        cell_offsets (mi.UInt32): ``table_size + 1`` lanes; slot ``h`` owns sorted positions
            ``[cell_offsets[h], cell_offsets[h + 1])``. ``cell_start`` / ``cell_end`` are the
            same as two ``table_size``-lane views.
    """

    def __init__(self, positions: mi.Point3f, cell_size: float,
                 table_size: int | None = None, active: mi.Bool | None = None,
                 index: bool = True):
        """``index=False``: the caller keeps its per-point data in the grid's order (it
        permutes it once with :meth:`permute`, then calls :meth:`release_order`), and every
        query passes ``fn`` the sorted position as ``j`` (as ``sorted_index=True``). The grid
        then holds the sorted points (12 bytes, shareable with the caller) and the slot
        offsets (4 bytes per slot) only, without the order (4 bytes per point): photon maps
        keep their positions in it."""
        self._indexed = bool(index)
        self._points = None     # mi.Point3f, or None where the points are packed
        self._packed = None     # mi.Float, 4 words per sorted point: x, y, z, w
        self._word = False      # w is a word of the caller's (pack), not the original index
        self._order = None
        try:
            cs = float(cell_size)
        except (TypeError, ValueError):
            raise ValueError(f"HashGrid(): `cell_size` must be a number, got {cell_size!r}")
        if not (math.isfinite(cs) and cs > 0.0):
            raise ValueError(f"HashGrid(): `cell_size` must be finite and > 0, got {cell_size!r}")
        if table_size is not None and int(table_size) < 1:
            raise ValueError(f"HashGrid(): `table_size` must be >= 1, got {table_size!r}")

        pos = mi.Point3f(dr.detach(positions))
        n_in = dr.width(pos)
        n, idx = 0, None
        if n_in > 0:
            finite = dr.isfinite(pos.x) & dr.isfinite(pos.y) & dr.isfinite(pos.z)
            bad = dr.count(~finite)
            dr.eval(bad)
            if active is None and int(bad[0]) == 0:
                n = n_in   # every point: no index array (4 bytes per point less at the peak)
            else:
                idx = dr.compress(finite if active is None else mi.Bool(active) & finite)
                n = dr.width(idx)
            del finite

        self.cell_size = cs
        self.n_points = int(n)
        self.table_size = _next_pow2(max(2 * n, 1024) if table_size is None else int(table_size))
        T = self.table_size
        # Opaque, not literals: grids of any size, cell or table share the query kernels
        # (SPPM rebuilds its grid every pass; literals would recompile every pass).
        self._inv_cs = dr.opaque(mi.Float, 1.0 / cs)
        self._hash_mask = dr.opaque(mi.UInt32, T - 1)
        # Morton blocks of 2^b cells per axis fill about the table (3 b <= log2 T).
        bits = min(10, max(1, (T.bit_length() - 1) // 3))
        self._block_bits = dr.opaque(mi.UInt32, bits)
        self._block_mask = dr.opaque(mi.UInt32, (1 << bits) - 1)

        if n == 0:
            self.origin = dr.opaque(mi.Point3f, 0.0)
            self._dims = dr.opaque(mi.Vector3i, 0)
            self._order = dr.zeros(mi.UInt32, 0)
            self._points = mi.Point3f()
            self.cell_offsets = dr.opaque(mi.UInt32, 0, T + 1)
            return

        if n < n_in:
            pos = dr.gather(mi.Point3f, pos, idx)
            dr.eval(pos)  # read by seven kernels below
        lo = mi.Point3f(dr.min(pos.x), dr.min(pos.y), dr.min(pos.z))
        hi = mi.Point3f(dr.max(pos.x), dr.max(pos.y), dr.max(pos.z))
        dr.eval(lo, hi)
        lo_h = [lo.x[0], lo.y[0], lo.z[0]]
        hi_h = [hi.x[0], hi.y[0], hi.z[0]]
        extent = max(b - a for a, b in zip(lo_h, hi_h))
        if extent / cs >= _MAX_CELLS_PER_AXIS:
            raise ValueError(
                f"HashGrid(): `cell_size`={cs!r} is too small for the point extent "
                f"{extent!r}: extent / cell_size must stay below 2**31")
        # Below the float32 spacing of the coordinates, distances are quantised
        # (DRJIT_NOTES.md: ~1e-3 at 1e4).
        spacing = max(abs(v) for v in lo_h + hi_h) * 2.0 ** -23
        if cs < 4.0 * spacing:
            warnings.warn(
                f"HashGrid(): cell_size {cs:g} is close to the float32 position spacing "
                f"{spacing:g} of these points", RuntimeWarning, stacklevel=2)
        self.origin = lo

        # The largest cell is that of the bounding-box maximum (the cell expression is
        # monotone per axis): no per-point cell array (12 bytes per point) is stored.
        self._dims = self._cell_of(hi) + 1
        slot = self._hash(self._cell_of(pos))
        dr.eval(slot, self._dims)

        # ---------------------- Sort points by slot ----------------------
        perm = _argsort_below(slot, T)  # stable: equal slots keep increasing original index
        del slot
        # The sorted points and the order (with index=False it goes to the caller, see
        # release_order): 16-byte packets or three float arrays and the order (module
        # docstring, "Layout"); index-free grids keep the arrays (callers share them).
        if self._indexed and PACKED_POINTS:
            # One 16-byte packet (x, y, z, original index) per sorted point, gathered and
            # written in one kernel.
            x = dr.gather(mi.Point3f, pos, perm)
            self._packed = interleave([x.x, x.y, x.z,
                                       perm if n == n_in else dr.gather(mi.UInt32, idx, perm)])
            del perm, pos, idx, x
        elif n <= PACKET_POINTS:
            # Through packets (16 bytes per point while it runs; the compressed copy of the
            # positions is freed first).
            cols = [pos.x, pos.y, pos.z] + ([] if n == n_in else [idx])
            flat = interleave(cols)
            pos = idx = cols = None
            out = gather_interleaved(flat, perm, [mi.Float] * 3 + ([] if n == n_in else [mi.UInt32]))
            self._points = mi.Point3f(*out[:3])
            order = out[3] if n < n_in else None
            del flat, out
        else:
            self._points = dr.gather(mi.Point3f, pos, perm)
            order = None if n == n_in else dr.gather(mi.UInt32, idx, perm)
        if self._packed is None:
            self._order = perm if n == n_in else order
            del perm, pos, order
            dr.eval(self._points, self._order)

        # ---------------------- Count per slot, exclusive prefix sum ----------------------
        # Slots recomputed from the sorted points: coherent atomics; integer sums are exact.
        # ReduceMode.Local (a packet's equal slots summed, then one atomic each): Dr.Jit's
        # default gives each thread its own copy of a table below some size, which put the
        # table's size in the kernel as a literal (a new kernel per table size) and measured
        # 2.2x slower at 2^19 slots (3.2 against 1.4 ms, 250 K sorted points; alike at 2^23).
        sorted_slot = self._hash(self._cell_of(self._sorted_points()))
        counts = dr.zeros(mi.UInt32, T + 1)
        dr.scatter_add(counts, mi.UInt32(1), sorted_slot, mode=dr.ReduceMode.Local)
        self.cell_offsets = dr.prefix_sum(counts)
        dr.eval(self.cell_offsets, self.origin, self._dims)

    # ------------------------------------------------------------------ views

    @property
    def cell_start(self) -> mi.UInt32:
        """First sorted position of each slot (``table_size`` lanes)."""
        return dr.gather(mi.UInt32, self.cell_offsets, dr.arange(mi.UInt32, self.table_size))

    @property
    def cell_end(self) -> mi.UInt32:
        """One past the last sorted position of each slot (``table_size`` lanes)."""
        return dr.gather(mi.UInt32, self.cell_offsets,
                         dr.arange(mi.UInt32, self.table_size) + 1)

    def _packed_view(self) -> mi.Vector4f:
        """The packets as a Vector4f of ``n_points`` lanes (lazy: no copy until read)."""
        return dr.gather(mi.Vector4f, self._packed, dr.arange(mi.UInt32, self.n_points))

    def _sorted_points(self) -> mi.Point3f:
        """The sorted points, lazily read out of the packets of a packed grid."""
        if self._points is not None:
            return self._points
        q = self._packed_view()
        return mi.Point3f(q.x, q.y, q.z)

    @property
    def points(self) -> mi.Point3f:
        """The stored points in sorted order (a packed grid reads them out of its packets
        on each access: a 12-byte-per-point copy)."""
        x = self._sorted_points()
        dr.eval(x)
        return x

    @property
    def order(self):
        """Original point index per sorted position (``mi.UInt32``); None once released."""
        if self._packed is not None and self._indexed:
            o = dr.reinterpret_array(mi.UInt32, self._packed_view().w)
            dr.eval(o)
            return o
        return self._order

    @property
    def packed(self) -> bool:
        """Whether queries read the points as 16-byte packets (module docstring, "Layout")."""
        return self._packed is not None

    def read(self, j, mask=True) -> tuple:
        """(points, words) at sorted positions ``j``: ``mi.Point3f``, and the words
        :meth:`pack` put beside them (``mi.UInt32``; None where it put none). One packet
        gather where the grid is packed."""
        x, w = self._read(j, mask)
        return x, (w if self._word else None)

    def _read(self, j, mask):
        """(points, fourth words) at sorted positions ``j``; the word (the original index or
        the caller's) None for unpacked points. What queries and :meth:`read` read."""
        if self._packed is None:
            return dr.gather(mi.Point3f, self._points, j, mask), None
        q = dr.gather(mi.Vector4f, self._packed, j, mask)
        return mi.Point3f(q.x, q.y, q.z), dr.reinterpret_array(mi.UInt32, q.w)

    def release_order(self) -> None:
        """Drop ``order`` (``index=False`` grids, once the caller has permuted its data)."""
        if self._indexed:
            raise ValueError("HashGrid.release_order(): an indexed grid needs its order")
        self._order = None

    def pack(self, word) -> bool:
        """Put one 32-bit word per point (``mi.UInt32``, ``mi.Int32`` or ``mi.Float``, in the
        grid's sorted order) beside each point: 16-byte packets (x, y, z, word) that a query
        reads with one packet gather, handing ``fn`` the word (``range_query(word=True)``).

        Index-free grids only, where ``PACKED_POINTS`` holds and for at most
        ``PACKET_POINTS`` points (above, the peak while the packets are written, 16 bytes per
        point beside the arrays, decides how large a set fits in memory: as the build's
        packets); returns whether it packed (otherwise the grid is unchanged and the caller
        keeps its word array). The grid drops its point arrays: a caller that shares them as
        its positions releases its reference too, and the grid's 12 bytes plus the caller's 4
        per point become 16."""
        if self._indexed:
            raise ValueError("HashGrid.pack(): only an index-free grid (index=False) takes a word")
        if not PACKED_POINTS or not 0 < self.n_points <= PACKET_POINTS:
            return False
        if not _is_word_array(word) or dr.width(word) != self.n_points:
            raise ValueError(f"HashGrid.pack(): `word` must be one mi.UInt32/Int32/Float of "
                             f"{self.n_points} lanes, got {type(word).__name__}")
        x = self._sorted_points()
        self._packed = interleave([x.x, x.y, x.z, word])
        self._points, self._word = None, True
        return True

    @property
    def sorted_positions(self) -> mi.Point3f:
        """``positions[order]``: the stored points in sorted order."""
        return self.points

    def permute(self, values):
        """``values[order]`` for every leaf of a PyTree of per-point arrays.

        Data permuted once this way can be read in ``fn`` with ``sorted_index=True``: a cell's
        points are then contiguous in memory, which measured about 2x faster than gathering
        by original index (4 M points, 50 per query).
        """
        order = self.order
        if order is None:
            raise ValueError("HashGrid.permute(): the order was released")
        leaves = []
        _tree_map(leaves.append, values)
        if 1 < len(leaves) <= 4 and self.n_points <= PACKET_POINTS and \
                all(_is_word_array(x) and dr.width(x) == dr.width(order)
                    for x in leaves):
            # Through packets (gather_interleaved): one random read per point, not per array.
            it = iter(gather_interleaved(interleave(leaves), order,
                                         [type(x) for x in leaves]))
            return _tree_map(lambda v: next(it), values)
        return _tree_map(lambda v: dr.gather(type(v), v, order), values)

    def coherent_order(self, p: mi.Point3f) -> mi.UInt32:
        """Permutation of query points that sorts them by grid slot.

        Queries arriving in random order (light-path vertices, random test points) run about
        2x faster after ``p = dr.gather(mi.Point3f, p, perm)``; camera-ordered queries (SPPM
        visible points) are coherent already. Evaluates (a sort): not for symbolic code.
        """
        p = mi.Point3f(dr.detach(p))
        if self.n_points == 0:
            return dr.arange(mi.UInt32, dr.width(p))
        u = dr.floor((p - self.origin) * self._inv_cs)
        u = dr.clip(u, 0.0, mi.Vector3f(self._dims) - 1.0)
        u = dr.select(dr.isfinite(u), u, 0.0)
        return _argsort_below(self._hash(mi.Vector3i(u)), self.table_size)

    # ------------------------------------------------------------------ internals

    def _cell_of(self, x: mi.Point3f) -> mi.Vector3i:
        """Integer cell of points in the bounding box. Build and query share this one
        expression, so a stored point's cell is reproduced bit for bit."""
        u = dr.floor((x - self.origin) * self._inv_cs)
        return mi.Vector3i(mi.Int32(u.x), mi.Int32(u.y), mi.Int32(u.z))

    def _hash(self, c: mi.Vector3i) -> mi.UInt32:
        """Slot of a cell: Morton order inside blocks of ``2^b`` cells per axis, each block
        offset by Teschner's hash of its block coordinates."""
        u = mi.Vector3u(c)
        low = u & self._block_mask
        morton = _part1by2(low.x) | (_part1by2(low.y) << 1) | (_part1by2(low.z) << 2)
        blk = u >> self._block_bits
        a, b, d = _HASH_PRIMES
        return (morton + ((blk.x * a) ^ (blk.y * b) ^ (blk.z * d))) & self._hash_mask

    @staticmethod
    def _radius_array(radius, n_q: int, name: str) -> mi.Float:
        """A radius as an opaque scalar or per-query ``mi.Float``; bad Python values raise."""
        if isinstance(radius, (int, float)) and not isinstance(radius, bool):
            r = float(radius)
            if not r >= 0.0:
                raise ValueError(f"`{name}` must be >= 0 (inf allowed), got {radius!r}")
            return dr.opaque(mi.Float, r)
        r = mi.Float(dr.detach(radius))
        w = dr.width(r)
        if w not in (1, n_q):
            raise ValueError(f"`{name}` has {w} lanes; expected 1 or {n_q} (one per query)")
        if r.state == dr.VarState.Literal:
            # A literal is baked into the kernel: changing it would recompile.
            r = dr.opaque(mi.Float, r[0], w)
        return r

    @staticmethod
    def _query_mask(p: mi.Point3f, r: mi.Float, active) -> mi.Bool:
        m = dr.isfinite(p.x) & dr.isfinite(p.y) & dr.isfinite(p.z) & (r >= 0.0)
        if active is not None:
            m &= mi.Bool(active)
        return m

    def _cell_box(self, p: mi.Point3f, r: mi.Float, active: mi.Bool):
        """Per-axis inclusive cell range holding every point with ``|x - p|^2 <= r^2``.

        An accepted point has ``|x - p| <= r (1 + 2^-22)`` (float32 rounding of ``d2`` and of
        ``r * r``), and ``fl(p -+ s)`` errs by at most half an ulp of ``|p| + s``; the
        widening ``s = r (1 + 2^-16) + |p| 2^-22`` covers both with margin.
        """
        dmax = mi.Vector3f(self._dims) - 1.0
        s = r * (1.0 + 2.0 ** -16) + dr.abs(p) * 2.0 ** -22
        u_lo = dr.floor(((p - s) - self.origin) * self._inv_cs)
        u_hi = dr.floor(((p + s) - self.origin) * self._inv_cs)
        # Clamp in float: far queries must not overflow the int conversion.
        u_lo = dr.clip(u_lo, 0.0, dmax + 1.0)
        u_hi = dr.clip(u_hi, -1.0, dmax)
        lo = mi.Vector3i(mi.Int32(u_lo.x), mi.Int32(u_lo.y), mi.Int32(u_lo.z))
        hi = mi.Vector3i(mi.Int32(u_hi.x), mi.Int32(u_hi.y), mi.Int32(u_hi.z))
        ok = active & (lo.x <= hi.x) & (lo.y <= hi.y) & (lo.z <= hi.z)
        return lo, hi, ok

    def _traverse(self, p: mi.Point3f, r: mi.Float, r2: mi.Float, state, step: Callable,
                  active: mi.Bool, sorted_index: bool, label: str, unroll: int,
                  scan: int = 0):
        """Run ``state = step(state, j, d2, mask, x, w)`` over the points within ``r2`` of
        ``p``; ``w`` the caller's word where :meth:`pack` put one, else None.

        One symbolic loop (module docstring). Each iteration either takes the next
        ``unroll`` points of the current range, calling ``step`` on each, or (``scan`` > 0)
        looks at up to ``scan`` points, stopping at the first one inside, and calls ``step``
        once, on it; then the cell step. ``j`` is the original point index, or the sorted
        position if ``sorted_index``; it is 0 on lanes without a point. ``mask`` marks the
        lanes whose point is inside; ``x`` is its position. Either way every point inside is
        stepped on once, in increasing sorted position, so the two give the same sums.
        """
        lo, hi, ok = self._cell_box(p, r, active)
        h0 = self._hash(lo)
        j0 = dr.gather(mi.UInt32, self.cell_offsets, h0, ok)
        e0 = dr.gather(mi.UInt32, self.cell_offsets, h0 + 1, ok)
        cell0 = mi.Vector3i(lo)

        def more_cells(cell):
            return ok & ~((cell.x == hi.x) & (cell.y == hi.y) & (cell.z == hi.z))

        def cond(cell, j, end, st):
            return (j < end) | more_cells(cell)

        packed, order = self._packed, self._order

        def point(cell, j, end, free):
            """The point at the cursor: (there is one, it is inside, d2, x, w); w is the
            packet's fourth word (None for unpacked points)."""
            has_pt = (j < end) & free
            x, w = self._read(j, has_pt)
            cj = self._cell_of(x)
            own = (cj.x == cell.x) & (cj.y == cell.y) & (cj.z == cell.z)
            d2 = dr.squared_norm(x - p)
            return has_pt, has_pt & own & (d2 <= r2), d2, x, w

        def index(j, w, mask):
            # The original index is read only for points inside (masked gather), or comes
            # with the packet.
            if sorted_index or not self._indexed:
                return j
            return w if packed is not None else dr.gather(mi.UInt32, order, j, mask)

        def word(w):
            return w if self._word else None

        def body(cell, j, end, st):
            # ---------------------- Points at the cursor ----------------------
            if scan:
                found, sel = mi.Bool(False), mi.UInt32(0)
                d2_sel, x_sel = mi.Float(0.0), mi.Point3f(0.0)
                w_sel = None if packed is None else mi.UInt32(0)
                for _ in range(scan):
                    has_pt, inside, d2, x, w = point(cell, j, end, ~found)
                    sel = dr.select(inside, j, sel)
                    d2_sel = dr.select(inside, d2, d2_sel)
                    x_sel = dr.select(inside, x, x_sel)
                    if w is not None:
                        w_sel = dr.select(inside, w, w_sel)
                    found |= inside
                    j = dr.select(has_pt, j + 1, j)
                st = step(st, dr.select(found, index(sel, w_sel, found), 0), d2_sel, found,
                          x_sel, word(w_sel))
            for _ in range(0 if scan else unroll):
                has_pt, mask, d2, x, w = point(cell, j, end, True)
                st = step(st, dr.select(has_pt, index(j, w, mask), 0), d2, mask, x, word(w))
                j = dr.select(has_pt, j + 1, j)

            # ---------------------- Range exhausted: next cell of the box ----------------------
            adv = (j >= end) & more_cells(cell)
            nx = cell.x + 1
            wx = nx > hi.x
            ny = dr.select(wx, cell.y + 1, cell.y)
            wy = ny > hi.y
            nz = dr.select(wy, cell.z + 1, cell.z)
            nxt = mi.Vector3i(dr.select(wx, lo.x, nx), dr.select(wy, lo.y, ny), nz)
            h = self._hash(nxt)
            # Two 4-byte gathers measured faster than one packet gather of the pair.
            j = dr.select(adv, dr.gather(mi.UInt32, self.cell_offsets, h, adv), j)
            end = dr.select(adv, dr.gather(mi.UInt32, self.cell_offsets, h + 1, adv), end)
            cell = dr.select(adv, nxt, cell)
            return cell, j, end, st

        _, _, _, state = dr.while_loop(
            state=(cell0, j0, e0, state), cond=cond, body=body,
            labels=("cell", "j", "end", "state"), label=label)
        return state

    # ------------------------------------------------------------------ queries

    def range_query(self, p: mi.Point3f, radius, fn: Callable, init, active=None,
                    sorted_index: bool = False, position: bool = False, scan: int = 0,
                    word: bool = False):
        """Accumulate ``fn`` over every stored point within ``radius`` of each query point.

        For each query lane, visits every stored point ``j`` with
        ``|x_j - p|^2 <= radius^2`` (float32, inclusive) exactly once and returns
        ``init + sum_j fn(j, d2, mask)``.

        Args:
            p: query points (``mi.Point3f``, ``n_q`` lanes).
            radius: Python float, one-lane ``mi.Float``, or ``mi.Float`` with one radius per
                query (SPPM). Scalars are passed opaquely, so changing them does not
                recompile. A negative or NaN Python radius raises ``ValueError``; in an array,
                such lanes (and lanes with non-finite ``p``) count as inactive. ``inf`` visits
                every point.
            fn: ``fn(j, d2, mask) -> value``: ``j`` (``mi.UInt32``) the original point index,
                ``d2`` (``mi.Float``) the squared distance, ``mask`` (``mi.Bool``) the lanes
                whose point is inside the radius. Called inside the loop body (it may gather
                point data, evaluate a BSDF), traced twice per iteration (the loop is
                unrolled; once with ``scan``); must return the PyTree structure of ``init``.
                Values on lanes where ``mask`` is False are ignored.
            init: initial accumulator: a Dr.Jit array or a tuple/list/dict/NamedTuple of them.
            active: optional ``mi.Bool``; inactive query lanes return ``init`` and count 0.
            sorted_index: pass ``fn`` the sorted position ``i`` instead (point ``order[i]``),
                to read data prepared once with :meth:`permute` (faster: coherent memory).
            position: call ``fn(j, d2, mask, x)`` with the point's position ``x``
                (``mi.Point3f``), which the query has read already.
            word: call ``fn(j, d2, mask, x, w)`` (``position`` implied) with the word
                :meth:`pack` put beside the point, read with it (``mi.UInt32``), or None
                where the grid is not packed (``fn`` then reads the word by ``j`` itself).
            scan: 0 calls ``fn`` on each of the 2 points an iteration takes. ``k > 0``: an
                iteration looks at up to ``k`` points, stops at the first one inside and
                calls ``fn`` once, on it, so ``fn`` runs about once per point inside rather
                than once per point looked at (most lie outside: 4 in 5 in SPPM's gather).
                For an ``fn`` that costs more than looking at a point (a photon's decoding
                and BSDF: SPPM's gather with 2 measured 1.2-1.3x faster than 0; 3 and 4 were
                slower than 2); the sums are the same, bit for bit.

        Returns:
            ``(acc, count)``: the accumulated PyTree and the ``mi.UInt32`` number of points
            inside the radius. Evaluates nothing, so it may run inside a symbolic loop.
        """
        if isinstance(scan, bool) or not isinstance(scan, int) or scan < 0:
            raise ValueError(f"range_query(): `scan` must be an int >= 0, got {scan!r}")
        p = mi.Point3f(dr.detach(p))
        n_q = dr.width(p)
        r = self._radius_array(radius, n_q, "radius")
        init = _tree_map(_fresh_leaf, init)
        if self.n_points == 0:
            return (_tree_map(lambda v: v + dr.zeros(type(v), n_q), init),
                    dr.zeros(mi.UInt32, n_q))
        act = self._query_mask(p, r, active)

        def step(st, j, d2, mask, x, w):
            acc, cnt = st
            value = fn(j, d2, mask, x, w) if word else \
                fn(j, d2, mask, x) if position else fn(j, d2, mask)
            return _masked_add(acc, value, mask), dr.select(mask, cnt + 1, cnt)

        return self._traverse(p, r, r * r, (init, dr.zeros(mi.UInt32, n_q)), step, act,
                              sorted_index, "pmint.HashGrid.range_query", _UNROLL_FN,
                              scan=scan)

    def count(self, p: mi.Point3f, radius, active=None) -> mi.UInt32:
        """Number of stored points within ``radius`` of each query (as ``range_query``)."""
        p = mi.Point3f(dr.detach(p))
        n_q = dr.width(p)
        r = self._radius_array(radius, n_q, "radius")
        if self.n_points == 0:
            return dr.zeros(mi.UInt32, n_q)
        act = self._query_mask(p, r, active)
        return self._traverse(p, r, r * r, dr.zeros(mi.UInt32, n_q),
                              lambda c, j, d2, mask, x, w: dr.select(mask, c + 1, c), act, True,
                              "pmint.HashGrid.count", _UNROLL)

    def knn(self, p: mi.Point3f, k: int, r_max, active=None) -> tuple[mi.Float, mi.UInt32]:
        """Radius of the ``k`` nearest stored points (Jensen's ``locate_photons``).

        Args:
            p: query points (``mi.Point3f``, ``n_q`` lanes).
            k: number of neighbours, an int ``>= 1``.
            r_max: bound of the search, as ``radius`` in :meth:`range_query`. A finite bound
                is faster (``inf`` costs a pass over all points).
            active: optional mask of query lanes.

        Returns:
            ``(r_k, count)`` per query:

            - ``k`` or more points within ``r_max``: ``r_k`` is the distance of the k-th
              nearest, as the smallest float32 with ``r_k * r_k >= d2_k`` (``d2_k`` the exact
              float32 k-th smallest squared distance), so ``range_query(p, r_k, ...)`` includes
              it; ``count`` is the number of points within ``r_k`` (inclusive), ``>= k``:
              larger when points tie at the k-th distance.
            - fewer than ``k`` within ``r_max``: ``r_k = r_max`` (the search ball; Jensen's
              heap radius likewise stays ``max_dist`` until the heap is full) and
              ``count < k`` is the number found.
            - inactive lanes (mask, non-finite ``p``, negative or NaN ``r_max``): ``(0, 0)``.

            The k-th distance is exact unless more than ``KNN_LIST`` distinct squared
            distances fall within ``r_max^2 / KNN_BINS^(KNN_MAX_PASSES - 1)`` of it; such
            lanes get an upper bound that close to it.

        Passes: a lane whose rank is above ``KNN_LIST`` runs histogram passes (counts in
        ``KNN_BINS`` sub-brackets) until the rank inside its bracket is at most ``KNN_LIST``,
        then one list pass (the 4, 8 or ``KNN_LIST`` smallest values of the bracket: the
        shortest list longer than that rank, or ``KNN_LIST``) gives the exact value and,
        almost always, the count. Typically 2 passes (1 when ``k <= KNN_LIST``).
        Evaluates between passes: call it outside symbolic loops.

        Raises:
            ValueError: ``k`` is not an int ``>= 1``, or ``r_max`` is a negative/NaN float.
        """
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"knn(): `k` must be an int >= 1, got {k!r}")
        p = mi.Point3f(dr.detach(p))
        n_q = dr.width(p)
        rm = self._radius_array(r_max, n_q, "r_max")
        if self.n_points == 0 or n_q == 0:
            return dr.zeros(mi.Float, n_q), dr.zeros(mi.UInt32, n_q)
        act = self._query_mask(p, rm, active) & dr.full(mi.Bool, True, n_q)

        # Work in slot order: neighbouring lanes then read neighbouring memory (2x).
        perm = self.coherent_order(p)
        p = dr.gather(mi.Point3f, p, perm)
        rm = dr.gather(mi.Float, rm + dr.zeros(mi.Float, n_q), perm)
        act = dr.gather(mi.Bool, act, perm)
        dr.eval(p, rm, act)

        # Per lane: bracket (lo, hi] holding the squared distance of rank kk (lo = -1 opens
        # the first bracket at 0 inclusive); k - kk points lie at or below lo.
        lo = dr.full(mi.Float, -1.0, n_q)
        hi = rm * rm
        kk = dr.opaque(mi.UInt32, k, n_q)   # (a literal k: a first-pass kernel per k)
        k_op = dr.opaque(mi.UInt32, k)  # a literal k would recompile for every k
        r_k = dr.zeros(mi.Float, n_q)
        cnt = dr.zeros(mi.UInt32, n_q)
        done = ~act
        need_count = dr.zeros(mi.Bool, n_q)
        dr.eval(lo, hi, kk, r_k, cnt, done, need_count)

        for pass_ in range(KNN_MAX_PASSES):
            todo = ~done
            if not dr.any(todo)[0]:
                break
            last = pass_ == KNN_MAX_PASSES - 1
            # List lanes go to the shortest list that holds rank kk and one more value (so
            # that the count within r_k is known without a count pass, barring ties): the
            # list's min/max network dominates a list pass (a 4-list pass measured ~0.6x
            # the time of a 16-list pass).
            groups = [(True, lo_l, hi_l, size) for lo_l, hi_l, size in _KNN_LIST_GROUPS]
            for use_list, kk_lo, kk_hi, size in groups + [(False, KNN_LIST + 1, None, 0)]:
                sel = todo & (kk >= kk_lo)
                if kk_hi is not None:
                    sel &= kk <= kk_hi
                lanes = dr.compress(sel)
                if dr.width(lanes) == 0:
                    continue
                lanes = no_single_lane(lanes)   # (its scatters write the same values twice)
                g = lambda tp, v: dr.gather(tp, v, lanes)  # noqa: E731
                args = (g(mi.Point3f, p), g(mi.Float, lo), g(mi.Float, hi), g(mi.UInt32, kk),
                        k_op)
                if use_list:
                    found, rad, c, counted, fewer = self._knn_list_pass(*args, size)
                else:
                    found, rad, c, counted, fewer, lo_n, hi_n, kk_n = self._knn_hist_pass(*args)
                    dr.scatter(lo, lo_n, lanes)
                    dr.scatter(hi, hi_n, lanes)
                    dr.scatter(kk, kk_n, lanes)
                    if last:
                        # Out of passes: the bracket's upper edge (documented above).
                        rad = dr.select(found, rad, _radius_of(hi_n))
                        counted &= found
                        found = mi.Bool(True)
                # Fewer than k within r_max: the search ball (count: all points found).
                rad = dr.select(fewer, g(mi.Float, rm), rad)
                dr.scatter(r_k, rad, lanes, found)
                dr.scatter(cnt, c, lanes, found)
                dr.scatter(need_count, ~counted, lanes, found)
                dr.scatter(done, mi.Bool(True), lanes, found)
            dr.eval(r_k, cnt, need_count, done, lo, hi, kk)

        lanes = no_single_lane(dr.compress(need_count))
        if dr.width(lanes) > 0:
            c = self.count(dr.gather(mi.Point3f, p, lanes), dr.gather(mi.Float, r_k, lanes))
            dr.scatter(cnt, c, lanes)

        out_r = dr.zeros(mi.Float, n_q)
        out_c = dr.zeros(mi.UInt32, n_q)
        dr.scatter(out_r, r_k, perm)
        dr.scatter(out_c, cnt, perm)
        return out_r, out_c

    def _knn_traverse(self, p, lo, hi, init, update, label):
        """Traverse the points with ``lo < d2 <= hi`` and fold ``update`` over them, also
        tracking their number and maximum. Returns ``(state, total, mx)``."""
        n = dr.width(p)

        def step(st, j, d2, mask, x, w):
            inner, total, mx = st
            m = mask & (d2 > lo)
            return (update(inner, d2, m), dr.select(m, total + 1, total),
                    dr.select(m, dr.maximum(mx, d2), mx))

        st = (init, dr.zeros(mi.UInt32, n), dr.full(mi.Float, -1.0, n))
        return self._traverse(p, dr.sqrt(hi), hi, st, step, dr.full(mi.Bool, True, n), True,
                              label, _UNROLL_KNN)

    def _knn_list_pass(self, p, lo, hi, kk, k: mi.UInt32, size: int = KNN_LIST):
        """List pass of :meth:`knn` (lanes with ``kk <= size <= KNN_LIST``): keeps the
        ``size`` smallest ``d2`` of the bracket sorted in registers; the rank-kk entry is the
        answer. Returns ``(found, r_k, count, counted, fewer)``; ``count`` holds where
        ``counted``."""
        n = dr.width(p)
        L = int(size)

        def update(small, d2, m):
            v = dr.select(m, d2, dr.inf)
            # Insert v into the sorted list: new s_i = min(s_i, max(s_{i-1}, v)).
            out = [dr.minimum(small[0], v)]
            for i in range(1, L):
                out.append(dr.minimum(small[i], dr.maximum(small[i - 1], v)))
            return out

        init = [dr.full(mi.Float, dr.inf, n) for _ in range(L)]
        small, total, mx = self._knn_traverse(p, lo, hi, init, update,
                                              "pmint.HashGrid.knn_list")
        fewer = total < kk
        d2k = small[0]
        for i in range(1, L):
            d2k = dr.select(kk == i + 1, small[i], d2k)
        r_k = _radius_of(d2k)

        # Points within r_k: k - kk at or below lo, plus the bracket's values <= r_k^2,
        # countable from the list unless the list is full of them (ties beyond it) or r_k^2
        # reaches past hi (values there were not visited).
        x = r_k * r_k
        c_br = dr.zeros(mi.UInt32, n)
        for s in small:
            c_br += dr.select(s <= x, 1, 0)
        counted = ((x <= hi) & ((small[L - 1] > x) | (total <= L))) | fewer
        c = dr.select(fewer, total, (k - kk) + c_br)
        return dr.full(mi.Bool, True, n), r_k, c, counted, fewer

    def _knn_hist_pass(self, p, lo, hi, kk, k: mi.UInt32):
        """Histogram pass of :meth:`knn` (lanes with ``kk > KNN_LIST``): counts the bracket's
        values into ``KNN_BINS`` sub-brackets (cumulative ``C_i = #(d2 <= e_i)``) and moves
        the bracket to the one holding rank kk. Finishes a lane early when its bracket holds
        one distinct value or rank kk is the bracket's maximum. Returns ``(found, r_k, count,
        counted, fewer, lo', hi', kk')``."""
        n = dr.width(p)
        B = KNN_BINS
        base = dr.maximum(lo, 0.0)
        w = hi - base
        # fma is rounded once: if the loop and the selection below land in different kernels,
        # both recompute bit-identical edges.
        edges = [dr.minimum(dr.fma(w, i / B, base), hi) for i in range(1, B)]

        def update(st, d2, m):
            mn, cum = st
            return (dr.select(m, dr.minimum(mn, d2), mn),
                    [dr.select(m & (d2 <= e), c + 1, c) for c, e in zip(cum, edges)])

        init = (dr.full(mi.Float, dr.inf, n), [dr.zeros(mi.UInt32, n) for _ in range(B - 1)])
        (mn, cum), total, mx = self._knn_traverse(p, lo, hi, init, update,
                                                  "pmint.HashGrid.knn_hist")
        fewer = total < kk
        # All the bracket's values are <= mx, so the rank-kk value is mx when the bracket
        # holds one distinct value or kk is its top rank; every bracket value is within r_k.
        found = ~fewer & ((mn == mx) | (kk == total))
        r_k = _radius_of(mx)
        counted = (r_k * r_k <= hi) | fewer
        c = dr.select(fewer, total, (k - kk) + total)

        # Sub-bracket i is (e_{i-1}, e_i], e_0 = lo, e_B = hi; scanning downwards leaves the
        # first whose cumulative count reaches kk.
        lows = [lo] + edges
        highs = edges + [hi]
        cums = [dr.zeros(mi.UInt32, n)] + cum
        tops = cum + [total]
        new_lo, new_hi, below = mi.Float(lo), mi.Float(hi), dr.zeros(mi.UInt32, n)
        for i in reversed(range(B)):
            take = tops[i] >= kk
            new_lo = dr.select(take, lows[i], new_lo)
            new_hi = dr.select(take, highs[i], new_hi)
            below = dr.select(take, cums[i], below)
        # No value exceeds mx: tightening to it lets an infinite r_max refine.
        new_hi = dr.minimum(new_hi, dr.maximum(mx, new_lo))
        return found | fewer, r_k, c, counted, fewer, new_lo, new_hi, kk - below
