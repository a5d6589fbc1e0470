"""Ray (beam) queries against spheres of per-point radius: the search of the beam radiance
estimate (Jarosz, Zwicker & Jensen 2008, "The beam radiance estimate for volumetric photon
mapping").

The beam radiance estimate asks, for a ray segment, which volume photons' spheres (radius
r_i each, from the photon's k nearest neighbours) the segment crosses. A point query grid
(:mod:`pmint.search.grid`) answers balls around points; this one answers segments:

Build (numpy, once per photon map)
    A uniform grid of cell ``h`` over the spheres' bounding box. Each point is entered into
    every cell its sphere's bounding box touches (widened by a few ulps), so a cell's list
    holds every sphere that reaches into it: ``(2 r / h + 1)^3`` entries per point, at most
    8 when ``h >= 2 r``. ``h`` is twice the median radius (most points in <= 8 cells), grown
    until the entries are at most ``MAX_ENTRIES_PER_POINT`` times the points. The entries
    are sorted by hash slot (Teschner et al. 2003, the primes of :mod:`pmint.search.grid`)
    with an exclusive prefix sum of the per-slot counts; each entry stores its point and its
    cell's linear index (8 bytes), because two cells on one ray may share a slot.

Query (one flattened symbolic loop, as ``HashGrid._traverse``)
    A 3D digital differential analyser (Amanatides & Woo 1987) steps through the cells the
    segment crosses, in order of distance; the loop state is the cell, the distances at
    which the ray leaves it along each axis, the cell's entry distance ``t_in``, the cursor
    into its slot's entries and the accumulator. A point is counted in the cell whose
    interval ``[t_in, t_out)`` holds the distance ``t_c`` of its closest approach: those
    intervals partition the ray, and the cell holding the closest point lies in the sphere
    (``d < r``), so it lists the point. Every sphere the segment crosses is thus counted
    exactly once (entries of other cells sharing the slot are skipped by their cell index).
    A sphere counts when its closest approach lies on the segment, ``0 <= t_c <= t_max``
    (Jarosz et al.'s beam: photons whose disc the beam crosses).
"""
from __future__ import annotations

import math
from typing import Callable

import drjit as dr
import mitsuba as mi
import numpy as np

from .grid import _HASH_PRIMES, _fresh_leaf, _masked_add, _next_pow2, _tree_map

__all__ = ["BeamGrid", "MAX_ENTRIES_PER_POINT"]

#: Entries (point, cell) per point at most; the cell grows until the grid fits it.
MAX_ENTRIES_PER_POINT = 64
#: Cells per axis at most (the linear cell index is a uint32).
_MAX_DIM = 1 << 10
#: Entries taken per loop iteration before the cell step (as grid._UNROLL_FN).
_UNROLL = 2


def _np_hash(cx, cy, cz, mask: int):
    a, b, c = (np.uint32(p) for p in _HASH_PRIMES)
    with np.errstate(over="ignore"):
        h = (cx.astype(np.uint32) * a) ^ (cy.astype(np.uint32) * b) ^ (cz.astype(np.uint32) * c)
    return h & np.uint32(mask)


class BeamGrid:
    """Spheres (``positions``, ``radii``) indexed for segment queries (module docstring).

    Args:
        positions: sphere centres (``mi.Point3f``, n lanes).
        radii: per-sphere radius (``mi.Float``, n lanes), finite and > 0.
        cell_size: the cell edge (None: twice the median radius, grown as needed).

    Attributes:
        n_points, cell_size, n_entries, positions (mi.Point3f), radii (mi.Float).
    """

    def __init__(self, positions: mi.Point3f, radii: mi.Float, cell_size: float | None = None):
        # Component by component: converting the Point3f at once runs a kernel that
        # interleaves its components at offsets baked in (a new kernel per point count).
        P = np.stack([np.asarray(dr.detach(c).numpy(), dtype=np.float64).reshape(-1)
                      for c in (positions.x, positions.y, positions.z)])
        R = np.asarray(dr.detach(mi.Float(radii)).numpy(), dtype=np.float64).reshape(-1)
        n = P.shape[1]
        if R.shape[0] != n:
            raise ValueError(f"BeamGrid(): {R.shape[0]} radii for {n} points")
        ok = np.all(np.isfinite(P), axis=0) & np.isfinite(R) & (R > 0)
        if not np.all(ok):
            raise ValueError(f"BeamGrid(): {int(np.sum(~ok))} points have a non-finite position "
                             "or a radius that is not finite and > 0")
        self.n_points = n
        self.positions = mi.Point3f(positions)
        self.radii = mi.Float(radii)
        if n == 0:
            self.cell_size, self.n_entries = 1.0, 0
            return
        # Widened boxes: a sphere reaching a cell by less than float32 rounding still lists there.
        Rw = R * (1.0 + 2.0 ** -12) + np.max(np.abs(P), axis=0) * 2.0 ** -20
        lo_b = (P - Rw).min(axis=1)
        hi_b = (P + Rw).max(axis=1)
        extent = float(np.max(hi_b - lo_b))
        h = float(cell_size) if cell_size is not None else 2.0 * float(np.median(R))
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"BeamGrid(): `cell_size` must be finite and > 0, got {cell_size!r}")
        h = max(h, extent / (_MAX_DIM - 2))
        while True:
            inv = 1.0 / h
            lo_c = np.floor((P - Rw - lo_b[:, None]) * inv).astype(np.int64)
            hi_c = np.floor((P + Rw - lo_b[:, None]) * inv).astype(np.int64)
            span = hi_c - lo_c + 1
            count = span.prod(axis=0)
            total = int(count.sum())
            if total <= MAX_ENTRIES_PER_POINT * n or cell_size is not None:
                break
            h *= 1.5
        dims = np.floor((hi_b - lo_b) * inv).astype(np.int64) + 1
        self.cell_size, self.n_entries = h, total
        # ---------------------- one entry per (point, cell) ----------------------
        owner = np.repeat(np.arange(n, dtype=np.int64), count)
        first = np.cumsum(count) - count
        q = np.arange(total, dtype=np.int64) - first[owner]
        sx, sy = span[0][owner], span[1][owner]
        cx = lo_c[0][owner] + q % sx
        cy = lo_c[1][owner] + (q // sx) % sy
        cz = lo_c[2][owner] + q // (sx * sy)
        lin = (cx + dims[0] * (cy + dims[1] * cz)).astype(np.uint32)
        T = _next_pow2(max(2 * total, 1024))
        slot = _np_hash(cx, cy, cz, T - 1)
        order = np.argsort(slot, kind="stable")
        counts = np.bincount(slot, minlength=T).astype(np.uint32)
        offsets = np.concatenate([[0], np.cumsum(counts, dtype=np.uint64)]).astype(np.uint32)
        self._entry_point = mi.UInt32(owner[order].astype(np.uint32))
        self._entry_cell = mi.UInt32(lin[order])
        self._offsets = mi.UInt32(offsets)
        self._origin = mi.Point3f(*[dr.opaque(mi.Float, float(v)) for v in lo_b])
        self._dims = mi.Vector3i(*[dr.opaque(mi.Int32, int(v)) for v in dims])
        self._inv_h = dr.opaque(mi.Float, inv)
        self._h = dr.opaque(mi.Float, h)
        self._mask = dr.opaque(mi.UInt32, T - 1)
        dr.eval(self._entry_point, self._entry_cell, self._offsets)

    def _slot(self, c: mi.Vector3i) -> mi.UInt32:
        u = mi.Vector3u(c)
        a, b, d = _HASH_PRIMES
        return ((u.x * a) ^ (u.y * b) ^ (u.z * d)) & self._mask

    def _linear(self, c: mi.Vector3i) -> mi.UInt32:
        return mi.UInt32(c.x + self._dims.x * (c.y + self._dims.y * c.z))

    def query(self, o: mi.Point3f, d: mi.Vector3f, t_max, fn: Callable, init, active=None):
        """Accumulate ``fn`` over the spheres the segments ``o + t d``, 0 <= t <= ``t_max``
        cross (``d`` a unit vector; ``t_max`` may be inf): ``init + Σ fn(j, t_c, d2, r2, mask)``
        with ``j`` the point, ``t_c`` the distance along the ray of its closest approach,
        ``d2`` the squared distance there and ``r2`` its squared radius; ``mask`` marks the
        lanes with a sphere. ``fn`` runs inside the loop (traced twice per iteration).
        Returns ``(acc, count)``; evaluates nothing."""
        o = mi.Point3f(dr.detach(o))
        d = mi.Vector3f(dr.detach(d))
        n_q = dr.width(o) if dr.width(o) > 1 else dr.width(d)
        init = _tree_map(_fresh_leaf, init)
        zero_count = dr.zeros(mi.UInt32, n_q)
        if self.n_points == 0:
            return _tree_map(lambda v: v + dr.zeros(type(v), n_q), init), zero_count
        act = mi.Bool(True) if active is None else mi.Bool(active)
        t_max = mi.Float(t_max)
        # ---------------------- clip the segment to the grid ----------------------
        lo = self._origin
        hi = lo + mi.Vector3f(self._dims) * self._h
        inv_d = dr.rcp(d)   # ±inf on axes the ray does not move along
        ta = (lo - o) * inv_d
        tb = (hi - o) * inv_d
        t_near = dr.maximum(dr.max(dr.minimum(ta, tb)), 0.0)
        t_far = dr.minimum(dr.min(dr.maximum(ta, tb)), t_max)
        # (0 * inf = NaN on axes where o lies on a slab plane: such lanes are dropped)
        act &= dr.isfinite(t_near) & (t_near <= t_far) & dr.all(dr.isfinite(o)) & \
            dr.all(dr.isfinite(d))
        t_near = dr.select(act, t_near, 0.0)
        x0 = o + t_near * d
        dmax = mi.Vector3f(self._dims) - 1.0
        u = dr.clip(dr.floor((x0 - lo) * self._inv_h), 0.0, dmax)
        u = dr.select(dr.isfinite(u), u, 0.0)
        cell = mi.Vector3i(u)
        step = dr.select(d > 0, mi.Vector3i(1), mi.Vector3i(-1))
        moving = d != 0
        boundary = lo + (mi.Vector3f(cell) + dr.select(d > 0, 1.0, 0.0)) * self._h
        t_next = dr.select(moving, (boundary - o) * inv_d, dr.inf)
        t_delta = dr.select(moving, self._h * dr.abs(inv_d), dr.inf)
        h0 = self._slot(cell)
        j0 = dr.gather(mi.UInt32, self._offsets, h0, act)
        e0 = dr.gather(mi.UInt32, self._offsets, h0 + 1, act)
        j0 = dr.select(act, j0, 0)
        e0 = dr.select(act, e0, 0)

        def cond(cell, t_next, t_in, j, end, live, st):
            return live

        def body(cell, t_next, t_in, j, end, live, st):
            acc, cnt = st
            t_out = dr.min(t_next)
            lin = self._linear(cell)
            for _ in range(_UNROLL):
                has = live & (j < end)
                pi = dr.gather(mi.UInt32, self._entry_point, j, has)
                own = has & (dr.gather(mi.UInt32, self._entry_cell, j, has) == lin)
                x = dr.gather(mi.Point3f, self.positions, pi, own)
                r = dr.gather(mi.Float, self.radii, pi, own)
                v = x - o
                t_c = dr.dot(v, d)
                d2 = dr.squared_norm(v - t_c * d)
                r2 = r * r
                mask = own & (d2 < r2) & (t_c >= t_in) & (t_c < t_out) & (t_c >= 0.0) & \
                    (t_c <= t_max)
                acc = _masked_add(acc, fn(dr.select(mask, pi, 0), t_c, d2, r2, mask), mask)
                cnt = dr.select(mask, cnt + 1, cnt)
                j = dr.select(has, j + 1, j)
            # ---------------------- next cell along the ray ----------------------
            adv = live & (j >= end)
            ax = dr.select(t_next.x <= dr.minimum(t_next.y, t_next.z), 0,
                           dr.select(t_next.y <= t_next.z, 1, 2))
            ncell = mi.Vector3i(cell)
            nnext = mi.Vector3f(t_next)
            for a in range(3):
                on = adv & (ax == a)
                ncell[a] = dr.select(on, cell[a] + step[a], cell[a])
                nnext[a] = dr.select(on, t_next[a] + t_delta[a], t_next[a])
            inside = dr.all((ncell >= 0) & (ncell < self._dims))
            go = adv & inside & (t_out < t_far)
            live = dr.select(adv, go, live)
            hs = self._slot(ncell)
            j = dr.select(go, dr.gather(mi.UInt32, self._offsets, hs, go), j)
            end = dr.select(go, dr.gather(mi.UInt32, self._offsets, hs + 1, go), end)
            t_in = dr.select(go, t_out, t_in)
            cell = dr.select(go, ncell, cell)
            t_next = dr.select(go, nnext, t_next)
            return cell, t_next, t_in, j, end, live, (acc, cnt)

        state = (cell, t_next, mi.Float(t_near), j0, e0, mi.Bool(act), (init, zero_count))
        out = dr.while_loop(state=state, cond=cond, body=body, label="pmint.BeamGrid.query")
        return out[-1]

    def point_query(self, p: mi.Point3f, fn: Callable, init, active=None):
        """Accumulate ``fn`` over the spheres that contain ``p``: ``init + Σ fn(j, d2, r2,
        mask)`` (``d2`` the squared distance from the centre, ``r2`` the squared radius).
        One cell's entries: the cell of ``p`` lists every sphere reaching into it.
        Returns ``(acc, count)``; evaluates nothing."""
        p = mi.Point3f(dr.detach(p))
        n_q = dr.width(p)
        init = _tree_map(_fresh_leaf, init)
        zero_count = dr.zeros(mi.UInt32, n_q)
        if self.n_points == 0:
            return _tree_map(lambda v: v + dr.zeros(type(v), n_q), init), zero_count
        act = mi.Bool(True) if active is None else mi.Bool(active)
        u = dr.floor((p - self._origin) * self._inv_h)
        dmax = mi.Vector3f(self._dims) - 1.0
        act &= dr.all(dr.isfinite(u) & (u >= 0.0) & (u <= dmax))
        cell = mi.Vector3i(dr.select(act, u, 0.0))
        lin = self._linear(cell)
        hs = self._slot(cell)
        j0 = dr.select(act, dr.gather(mi.UInt32, self._offsets, hs, act), 0)
        e0 = dr.select(act, dr.gather(mi.UInt32, self._offsets, hs + 1, act), 0)

        def body(j, end, st):
            acc, cnt = st
            for _ in range(_UNROLL):
                has = j < end
                pi = dr.gather(mi.UInt32, self._entry_point, j, has)
                own = has & (dr.gather(mi.UInt32, self._entry_cell, j, has) == lin)
                x = dr.gather(mi.Point3f, self.positions, pi, own)
                r = dr.gather(mi.Float, self.radii, pi, own)
                d2 = dr.squared_norm(x - p)
                r2 = r * r
                mask = own & (d2 < r2)
                acc = _masked_add(acc, fn(dr.select(mask, pi, 0), d2, r2, mask), mask)
                cnt = dr.select(mask, cnt + 1, cnt)
                j = dr.select(has, j + 1, j)
            return j, end, (acc, cnt)

        out = dr.while_loop(state=(j0, e0, (init, zero_count)), cond=lambda j, e, s: j < e,
                            body=body, label="pmint.BeamGrid.point_query")
        return out[-1]
