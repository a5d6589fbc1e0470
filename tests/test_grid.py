"""pmint.search.grid.HashGrid against a numpy brute force.

Reference distances are computed in float64 from the float32 coordinates, which is exact up
to 2^-53. The grid works in float32: its squared distance carries a relative error of a few
units of u = 2^-24, and r*r one more. A point whose exact squared distance lies within
BAND * r^2 of r^2 may therefore fall on either side; query lanes holding such a point are
checked against the [strictly inside, inside-or-on-band] range instead of exact equality
(random data almost never produce one; the test asserts so).
"""

from __future__ import annotations

import math
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "src"))
try:  # Sets DRJIT_LIBLLVM_PATH to a working LLVM if nothing imported drjit yet.
    import _pmint_llvm  # noqa: F401
except ImportError:
    pass

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import pmint.search.grid as grid_module  # noqa: E402
from pmint.search.grid import KNN_LIST, HashGrid  # noqa: E402

U = 2.0 ** -24
BAND = 8 * U  # decision band around r^2, relative (float32 d2: <= ~5u, r*r: u)


@pytest.fixture(autouse=True)
def _variant():
    mi.set_variant("llvm_ad_rgb")
    yield


@pytest.fixture(autouse=True, params=[True, False], ids=["packets", "arrays"])
def layout(request, monkeypatch):
    """Every test in both layouts of the sorted points (search/grid.py, "Layout"): 16-byte
    packets or three float arrays, whichever PACKED_POINTS chooses on this machine."""
    monkeypatch.setattr(grid_module, "PACKED_POINTS", request.param)
    return request.param


# ---------------------------------------------------------------------- helpers

def point3f(a):
    a = np.asarray(a, dtype=np.float32).reshape(-1, 3)
    return mi.Point3f(mi.Float(a[:, 0]), mi.Float(a[:, 1]), mi.Float(a[:, 2]))


def exact_d2(P, Q):
    """(n_q, n) exact squared distances of float32 points."""
    if len(P) == 0:
        return np.zeros((len(Q), 0))
    P = np.asarray(P, np.float32).astype(np.float64)
    Q = np.asarray(Q, np.float32).astype(np.float64)
    return ((Q[:, None, :] - P[None, :, :]) ** 2).sum(-1)


def reference(P, Q, r, w):
    """Inside masks (strict and loose) and the lanes where they differ."""
    r = np.broadcast_to(np.asarray(r, np.float32).astype(np.float64), (len(Q),))[:, None]
    d2 = exact_d2(P, Q)
    r2 = r * r
    strict = d2 <= r2 * (1 - BAND)
    loose = d2 <= r2 * (1 + BAND)
    ambiguous = (strict != loose).any(1)
    return d2, strict, loose, ambiguous


def sum_tol(count, abs_sum):
    # Recursive float32 summation: |error| <= count * u * sum|terms| (Higham's gamma_n).
    return 2.0 * (count + 2) * U * abs_sum + 1e-30


def check_range(grid, P, Q, r, w, active_pts=None, **kw):
    """range_query's count, weight sum and a tuple output against numpy."""
    W = mi.Float(w)

    def fn(j, d2, m):
        wj = dr.gather(mi.Float, W, j, m)
        return (wj, mi.Color3f(1.0, wj * 2.0, d2))

    radius = mi.Float(np.asarray(r, np.float32)) if np.ndim(r) else float(r)
    (acc_w, acc_c), cnt = grid.range_query(point3f(Q), radius, fn,
                                           (mi.Float(0.0), mi.Color3f(0.0)), **kw)
    cnt = cnt.numpy()
    acc_w = acc_w.numpy()
    acc_c = np.stack([acc_c.x.numpy(), acc_c.y.numpy(), acc_c.z.numpy()], 1)

    d2, strict, loose, amb = reference(P, Q, r, w)
    if active_pts is not None:
        strict &= active_pts[None]
        loose &= active_pts[None]
    assert amb.mean() < 0.05, "test data too close to the decision boundary"
    ok = ~amb
    n_ref = strict.sum(1)
    np.testing.assert_array_equal(cnt[ok], n_ref[ok])
    assert np.all((cnt[amb] >= n_ref[amb]) & (cnt[amb] <= loose.sum(1)[amb]))

    ref_w = (strict * w[None].astype(np.float64)).sum(1)
    ref_d2 = (strict * d2).sum(1)
    tol_w = sum_tol(n_ref, np.abs(ref_w))
    np.testing.assert_array_less(np.abs(acc_w - ref_w)[ok], tol_w[ok] * 2 + 1e-30)
    np.testing.assert_array_less(np.abs(acc_c[:, 1] - 2 * ref_w)[ok], 2 * tol_w[ok] * 2 + 1e-30)
    np.testing.assert_array_equal(acc_c[:, 0][ok], n_ref[ok])
    # d2 itself carries ~5u relative error per term on top of the summation.
    tol_d2 = sum_tol(n_ref, ref_d2) + 8 * U * ref_d2
    np.testing.assert_array_less(np.abs(acc_c[:, 2] - ref_d2)[ok], tol_d2[ok] + 1e-30)
    return cnt


def knn_reference(P, Q, k, r_max):
    """Exact k-th nearest distance, or r_max when fewer than k lie within r_max."""
    d2 = exact_d2(P, Q)
    r2 = np.float64(np.float32(r_max)) ** 2
    out = np.full(len(Q), np.float32(r_max), np.float64)
    n_in = (d2 <= r2).sum(1)
    srt = np.sort(np.where(d2 <= r2, d2, np.inf), 1)
    have = n_in >= k
    if srt.shape[1] >= k:
        out[have] = np.sqrt(srt[have, k - 1])
    return out, n_in, d2


def check_knn(grid, P, Q, k, r_max):
    rk, cnt = grid.knn(point3f(Q), k, r_max)
    rk, cnt = rk.numpy().astype(np.float64), cnt.numpy()
    ref, n_in, d2 = knn_reference(P, Q, k, r_max)
    have = n_in >= k
    # Distances: 5u relative in d2 (2.5u in r), sqrt rounding u, round-up step 2u.
    np.testing.assert_allclose(rk, ref, rtol=1e-6, atol=0)
    # Fewer than k within r_max: r_max itself and every point found.
    np.testing.assert_array_equal(rk[~have], np.float32(r_max))
    # count == points within r_k, as a range query with r_k counts them.
    again = grid.count(point3f(Q), mi.Float(rk.astype(np.float32))).numpy()
    np.testing.assert_array_equal(cnt, again)
    near = np.abs(d2 - rk[:, None] ** 2) <= BAND * rk[:, None] ** 2
    lo = (d2 <= rk[:, None] ** 2 * (1 - BAND)).sum(1)
    hi = (d2 <= rk[:, None] ** 2 * (1 + BAND)).sum(1)
    assert np.all((cnt >= lo) & (cnt <= hi))
    exact = ~near.any(1) | ~have
    np.testing.assert_array_equal(cnt[exact & ~have], n_in[exact & ~have])
    assert np.all(cnt[have] >= k)
    assert np.all(cnt[~have] < k)
    return rk, cnt


def queries(rng, P, cell, n=160):
    """Random queries around the points (some outside), on points, on cell borders, far."""
    if len(P):
        lo, hi = P.min(0), P.max(0)
    else:
        lo, hi = np.zeros(3, np.float32), np.ones(3, np.float32)
    ext = np.maximum(hi - lo, cell)
    q = [lo - 0.2 * ext + rng.random((n, 3)) * 1.4 * ext]
    if len(P):
        q.append(P[rng.integers(0, len(P), 40)])
        border = P[rng.integers(0, len(P), 40)].astype(np.float64)
        k = np.round((border - lo) / cell)
        q.append(lo + k * cell)  # on cell borders (up to float rounding)
    q.append(np.array([[1e3, 1e3, 1e3], [-1e3, 0, 0]]) + lo)
    return np.concatenate(q).astype(np.float32)


# ---------------------------------------------------------------------- point sets

def uniform(rng, n=3000):
    return rng.random((n, 3)).astype(np.float32)


def clustered(rng, n=3000):
    centres = rng.random((5, 3))
    return (centres[rng.integers(0, 5, n)] + 0.02 * rng.standard_normal((n, 3))).astype(np.float32)


def duplicates(rng, n=3000):
    base = rng.random((200, 3)).astype(np.float32)
    return base[rng.integers(0, 200, n)]


def plane(rng, n=3000):
    p = rng.random((n, 3)).astype(np.float32)
    p[:, 2] = 0.5
    return p


def offset(rng, n=3000):
    return (rng.random((n, 3)) + 1e4).astype(np.float32)


def tiny(rng):
    return np.array([[0.3, 0.6, 0.9]], np.float32)


SETS = {"uniform": uniform, "clustered": clustered, "duplicates": duplicates,
        "plane": plane, "offset": offset, "tiny": tiny}


@pytest.mark.parametrize("scan", [0, 2, 3])
@pytest.mark.parametrize("name", list(SETS))
def test_range_query_matches_brute_force(name, scan):
    rng = np.random.default_rng(sum(map(ord, name)))
    P = SETS[name](rng)
    cell = 0.1
    grid = HashGrid(point3f(P), cell)
    assert grid.n_points == len(P)
    Q = queries(rng, P, cell)
    w = rng.random(len(P)).astype(np.float32)
    for r in (0.05, 0.031, 0.17):  # r = cell/2, smaller, larger than cell/2 (3-4 cells)
        check_range(grid, P, Q, r, w, scan=scan)
    # SPPM-style per-query radii up to twice cell / 2.
    radii = (rng.random(len(Q)) * 0.1).astype(np.float32)
    cnt = check_range(grid, P, Q, radii, w, scan=scan)
    np.testing.assert_array_equal(grid.count(point3f(Q), mi.Float(radii)).numpy(), cnt)
    if name == "duplicates":
        assert cnt.max() >= 30  # tied copies really were counted together


@pytest.mark.parametrize("index", [True, False])
def test_scan_gives_the_same_sums_bit_for_bit_and_position_the_point(index):
    """``scan`` only changes how many points an iteration looks at: every point inside is
    still summed once, in the same order, so the sums are bit-identical to scan 0's; with
    ``position`` the callback's x is the point's stored position."""
    rng = np.random.default_rng(21)
    P = clustered(rng)
    grid = HashGrid(point3f(P), 0.1, index=index)
    data = mi.Float(rng.random(len(P)).astype(np.float32))
    pos = point3f(P)
    if not index:
        data, pos = grid.permute((data, pos))
        grid.release_order()
    Q = queries(rng, P, 0.1)
    radii = mi.Float((rng.random(len(Q)) * 0.12).astype(np.float32))

    def fn(j, d2, m, x):
        # a sum whose float rounding depends on the order of the terms
        wj = dr.gather(mi.Float, data, j, m)
        off = dr.squared_norm(x - dr.gather(mi.Point3f, pos, j, m))
        return wj * 1e3 + dr.sqrt(d2), mi.Float(off)

    out = {}
    for scan in (0, 1, 2, 4):
        (acc, off), cnt = grid.range_query(point3f(Q), radii, fn, (mi.Float(0.0), mi.Float(0.0)),
                                           position=True, scan=scan)
        out[scan] = (acc.numpy(), cnt.numpy())
        assert np.all(off.numpy() == 0.0)   # x is the point's own position, exactly
    assert out[0][1].sum() > 10 * len(Q)   # the queries do find points
    for scan in (1, 2, 4):
        np.testing.assert_array_equal(out[scan][0], out[0][0])
        np.testing.assert_array_equal(out[scan][1], out[0][1])


def test_small_table_collisions():
    rng = np.random.default_rng(3)
    P = uniform(rng, 2000)
    grid = HashGrid(point3f(P), 0.1, table_size=4)
    assert grid.table_size == 4
    # 1000 cells in 4 slots: every box holds colliding cells; the result must not change.
    Q = queries(rng, P, 0.1)
    w = rng.random(len(P)).astype(np.float32)
    check_range(grid, P, Q, 0.05, w)
    check_range(grid, P, Q, 0.23, w)
    check_knn(grid, P, Q, 7, 0.12)


def test_table_size_rounds_up_and_default():
    P = point3f(np.random.default_rng(0).random((700, 3)))
    assert HashGrid(P, 0.1, table_size=1000).table_size == 1024
    assert HashGrid(P, 0.1).table_size == 2048  # next power of two >= max(2 * 700, 1024)
    P = point3f(np.random.default_rng(0).random((3000, 3)))
    assert HashGrid(P, 0.1).table_size == 8192


def test_offsets_and_order_are_a_counting_sort():
    rng = np.random.default_rng(5)
    P = clustered(rng, 2500)
    grid = HashGrid(point3f(P), 0.05, table_size=256)
    order = grid.order.numpy()
    off = grid.cell_offsets.numpy()
    assert sorted(order.tolist()) == list(range(len(P)))
    assert off[0] == 0 and off[-1] == len(P) and np.all(np.diff(off.astype(np.int64)) >= 0)
    np.testing.assert_array_equal(grid.cell_start.numpy(), off[:-1])
    np.testing.assert_array_equal(grid.cell_end.numpy(), off[1:])
    # Every point of a slot range hashes to that slot; indices increase (stable sort).
    o = grid.origin.numpy().ravel()
    sp = np.stack([c.numpy() for c in (grid.sorted_positions.x, grid.sorted_positions.y,
                                       grid.sorted_positions.z)], 1)
    np.testing.assert_array_equal(sp, P[order])
    cells = np.floor((sp - o) * np.float32(1 / 0.05)).astype(np.int32)
    slots = grid._hash(mi.Vector3i(*[mi.Int32(cells[:, i]) for i in range(3)])).numpy()
    for h in np.unique(slots):
        a, b = off[h], off[h + 1]
        assert np.all(slots[a:b] == h)
        assert np.all(np.diff(order[a:b]) > 0)


@pytest.mark.parametrize("digit", [None, 3])
def test_slot_sort_is_a_stable_argsort(digit, monkeypatch):
    """The build's radix sort over the bits below a bound (grid._argsort_below) gives numpy's
    stable argsort: one pass, two, three (bound 2^32), and with 3-bit digits many passes."""
    if digit is not None:
        monkeypatch.setitem(grid_module._DIGIT_BITS, dr.JitBackend.LLVM, digit)
    rng = np.random.default_rng(21)
    for bound in (1, 2, 1000, 4096, 4097, 2 ** 19, 2 ** 24 + 1, 2 ** 32):
        for n in (0, 1, 2, 3000):
            # Few distinct values: long runs of ties, whose order the sort must keep.
            vals = rng.integers(0, bound, max(1, n // 8), dtype=np.uint64)
            keys = vals[rng.integers(0, len(vals), n)].astype(np.uint32)
            keys[: min(n, 2)] = bound - 1       # the largest key
            perm = grid_module._argsort_below(mi.UInt32(keys), bound).numpy()
            np.testing.assert_array_equal(perm, np.argsort(keys, kind="stable"),
                                          err_msg=f"bound {bound}, n {n}")


@pytest.mark.parametrize("masked", [False, True])
def test_packet_and_coordinate_gathers_build_the_same_grid(masked, monkeypatch):
    """Grids up to PACKET_POINTS read their sorted points through packets, larger ones
    coordinate by coordinate: the same points, order and offsets (with a mask: the order
    rides in the packets' fourth word)."""
    rng = np.random.default_rng(23)
    P = clustered(rng, 3000)
    P[::7, 1] = np.nan                                   # compressed out, as a mask would
    mask = mi.Bool(rng.random(len(P)) < 0.6) if masked else None

    def build():
        g = HashGrid(point3f(P), 0.05, table_size=512, active=mask)
        return (g.order.numpy(), g.cell_offsets.numpy(),
                np.stack([c.numpy() for c in (g.points.x, g.points.y, g.points.z)], 1))
    packets = build()
    monkeypatch.setattr(grid_module, "PACKET_POINTS", 0)
    coords = build()
    for a, b in zip(packets, coords):
        np.testing.assert_array_equal(a, b)
    keep = np.isfinite(P[:, 1]) & (mask.numpy() if masked else True)
    np.testing.assert_array_equal(np.sort(packets[0]), np.flatnonzero(keep))
    np.testing.assert_array_equal(packets[2], P[packets[0]])


def test_slot_sorts_of_other_table_sizes_share_kernels():
    def keys(bound):
        # Made by Dr.Jit, of one size: the alignment Dr.Jit finds for an input (an array
        # over numpy's memory: any) is part of the kernel.
        k = (dr.arange(mi.UInt32, 4096) * 2654435761) % bound
        dr.eval(k)
        return k

    small, large = keys(2 ** 13), keys(2 ** 20)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory):
        dr.kernel_history_clear()
        dr.eval(grid_module._argsort_below(small, 2 ** 13))      # two passes of 7 and 6 bits
        first = {h["hash"] for h in dr.kernel_history([dr.KernelType.JIT])}
        dr.kernel_history_clear()
        dr.eval(grid_module._argsort_below(large, 2 ** 20))      # two of 10 bits
        hist = dr.kernel_history([dr.KernelType.JIT])
    assert first and hist
    assert not [h for h in hist if h["hash"] not in first]


@pytest.mark.parametrize("name", ["uniform", "clustered", "duplicates", "plane", "offset"])
def test_knn_matches_brute_force(name):
    rng = np.random.default_rng(100 + sum(map(ord, name)))
    P = SETS[name](rng, 2000)
    grid = HashGrid(point3f(P), 0.1)
    Q = queries(rng, P, 0.1, n=120)
    for k, r_max in ((1, 0.05), (KNN_LIST, 0.08), (KNN_LIST + 1, 0.08), (40, 0.12)):
        rk, cnt = check_knn(grid, P, Q, k, r_max)
        if name == "duplicates" and k > 1:
            assert np.any(cnt > k)  # ties at the k-th distance are all counted
        if name == "uniform" and k == 40:
            assert np.mean(rk < r_max) > 0.5  # the test exercises the refinement


@pytest.mark.parametrize("growth", [None, 2.0, 4.0])
def test_knn_radius_by_growing_radii_is_the_same_knn(growth):
    """estimators.knn_radius: a first radius, then (growth) larger ones for the lanes that
    did not find k, gives grid.knn's answer at r_max bit for bit, on clustered points where
    some lanes need every radius and some find fewer than k within r_max."""
    from pmint.estimators import knn_radius
    rng = np.random.default_rng(23)
    P = clustered(rng, 3000)
    grid = HashGrid(point3f(P), 0.02)
    Q = queries(rng, P, 0.02, n=400)
    k, r_max = 12, 0.3
    calls = []
    knn = grid.knn
    grid.knn = lambda q, kk, r, *a: (calls.append(float(r)), knn(q, kk, r, *a))[1]
    r, found = knn_radius(grid, point3f(Q), k, r_max, r_guess=0.02, growth=growth)
    del grid.knn
    ref_r, ref_n = grid.knn(point3f(Q), k, r_max)
    np.testing.assert_array_equal(r.numpy(), ref_r.numpy())
    np.testing.assert_array_equal(found.numpy(), ref_n.numpy() >= k)
    f = found.numpy()
    assert 0 < f.sum() < len(f)      # some lanes find fewer than k within r_max
    expected = [0.02, r_max] if growth is None else \
        [min(r_max, 0.02 * growth ** i) for i in range(1 + math.ceil(math.log(r_max / 0.02, growth)))]
    np.testing.assert_allclose(calls, expected)
    with pytest.raises(ValueError, match="growth"):
        knn_radius(grid, point3f(Q), k, r_max, r_guess=0.02, growth=1.0)


def test_knn_unbounded_and_large_k():
    rng = np.random.default_rng(11)
    P = clustered(rng, 1500)
    grid = HashGrid(point3f(P), 0.05)
    Q = queries(rng, P, 0.05, n=60)
    check_knn(grid, P, Q, 5, math.inf)
    calls = []
    hist = grid._knn_hist_pass
    grid._knn_hist_pass = lambda *a: (calls.append(dr.width(a[0])), hist(*a))[1]
    check_knn(grid, P, Q, 300, 0.2)
    assert len(calls) >= 2  # the rank needed more than one histogram refinement
    del grid._knn_hist_pass
    rk, cnt = check_knn(grid, P, Q, 2000, 0.3)  # more than exist: r_max, all found
    assert np.all(rk == np.float32(0.3)) and np.all(cnt < 2000)


def test_tiny_and_empty_sets():
    rng = np.random.default_rng(2)
    P = tiny(rng)
    grid = HashGrid(point3f(P), 0.1)
    Q = np.concatenate([P, P + np.float32(0.04), queries(rng, P, 0.1, n=20)])
    check_range(grid, P, Q, 0.05, np.ones(1, np.float32))
    rk, cnt = check_knn(grid, P, Q, 1, 0.05)
    assert rk[0] == 0.0 and cnt[0] == 1

    for pos, act in ((np.zeros((0, 3)), None), (P, mi.Bool(False))):
        empty = HashGrid(point3f(pos), 0.1, active=act)
        assert empty.n_points == 0
        q = point3f(Q)
        (acc, col), cnt = empty.range_query(q, 0.2, lambda j, d2, m: (d2, mi.Color3f(d2)),
                                            (mi.Float(1.5), mi.Color3f(0.0)))
        assert np.all(acc.numpy() == 1.5) and dr.width(acc) == len(Q)
        assert np.all(cnt.numpy() == 0) and dr.width(cnt) == len(Q)
        assert np.all(empty.count(q, 0.2).numpy() == 0)
        rk, c = empty.knn(q, 3, 0.2)
        assert np.all(rk.numpy() == 0) and np.all(c.numpy() == 0)


def test_boundary_is_inclusive():
    # Dyadic coordinates: every squared distance is exact in float32.
    c = np.array([0.5, 0.5, 0.5], np.float32)
    axes = np.concatenate([np.eye(3), -np.eye(3)]).astype(np.float32)
    P = np.concatenate([c + 0.25 * axes, c + 0.5 * axes[:2], [c + 0.125]]).astype(np.float32)
    grid = HashGrid(point3f(P), 0.5)
    q = point3f(c)
    assert grid.count(q, 0.25).numpy()[0] == 7  # six at exactly 0.25, one at 0.2165
    below = float(np.nextafter(np.float32(0.25), np.float32(0)))
    assert grid.count(q, below).numpy()[0] == 1
    assert grid.count(q, 0.5).numpy()[0] == 9
    rk, cnt = grid.knn(q, 2, 1.0)
    assert rk.numpy()[0] == 0.25 and cnt.numpy()[0] == 7  # ties all counted
    rk, cnt = grid.knn(q, 8, 1.0)
    assert rk.numpy()[0] == 0.5 and cnt.numpy()[0] == 9
    rk, cnt = grid.knn(q, 1, 0.2)  # nothing within r_max -> r_max, none found
    assert rk.numpy()[0] == np.float32(0.2) and cnt.numpy()[0] == 0


def test_masks_and_non_finite_points():
    rng = np.random.default_rng(8)
    P = uniform(rng, 2000)
    keep = rng.random(len(P)) < 0.5
    bad = P.copy()
    bad[:50] = np.nan  # non-finite points are dropped as well
    keep_all = keep.copy()
    keep_all[:50] = False
    grid = HashGrid(point3f(bad), 0.1, active=mi.Bool(keep))
    assert grid.n_points == keep_all.sum()
    Q = queries(rng, P, 0.1)
    w = rng.random(len(P)).astype(np.float32)
    check_range(grid, P, Q, 0.05, w, active_pts=keep_all)
    # Query mask: inactive lanes return init and count 0.
    qmask = rng.random(len(Q)) < 0.5
    acc, cnt = grid.range_query(point3f(Q), 0.05, lambda j, d2, m: mi.Float(1.0),
                                mi.Float(0.25), active=mi.Bool(qmask))
    full = grid.count(point3f(Q), 0.05).numpy()
    np.testing.assert_array_equal(cnt.numpy(), np.where(qmask, full, 0))
    np.testing.assert_array_equal(acc.numpy(), np.float32(0.25) + np.where(qmask, full, 0))
    # Non-finite query points and negative / NaN per-query radii count as inactive.
    Qn = Q.copy()
    Qn[0] = np.inf
    radii = np.full(len(Q), 0.05, np.float32)
    radii[1], radii[2] = -1.0, np.nan
    c = grid.count(point3f(Qn), mi.Float(radii)).numpy()
    assert c[0] == 0 and c[1] == 0 and c[2] == 0
    np.testing.assert_array_equal(c[3:], full[3:])


def test_sorted_index_and_coherent_order():
    rng = np.random.default_rng(9)
    P = clustered(rng, 2000)
    grid = HashGrid(point3f(P), 0.05)
    Q = queries(rng, P, 0.05)
    w = mi.Float(rng.random(len(P)).astype(np.float32))
    ws = grid.permute(w)
    q = point3f(Q)
    a, c = grid.range_query(q, 0.025, lambda j, d2, m: dr.gather(mi.Float, w, j, m),
                            mi.Float(0.0))
    b, c2 = grid.range_query(q, 0.025, lambda j, d2, m: dr.gather(mi.Float, ws, j, m),
                             mi.Float(0.0), sorted_index=True)
    np.testing.assert_array_equal(c.numpy(), c2.numpy())
    # Same points, same order of summation: bit-identical.
    np.testing.assert_array_equal(a.numpy(), b.numpy())
    perm = grid.coherent_order(q).numpy()
    assert sorted(perm.tolist()) == list(range(len(Q)))


def test_inside_an_outer_symbolic_loop():
    # VCM merges at every camera vertex: range_query inside the caller's loop.
    rng = np.random.default_rng(10)
    P = uniform(rng, 1500)
    grid = HashGrid(point3f(P), 0.1)
    Q = queries(rng, P, 0.1, n=80)
    q = point3f(Q)
    n_q = len(Q)
    W = mi.Float(rng.random(len(P)).astype(np.float32))

    def body(i, total, tcnt):
        r = 0.02 + mi.Float(i) * 0.01  # radius changes per outer iteration
        acc, c = grid.range_query(q, r, lambda j, d2, m: dr.gather(mi.Float, W, j, m),
                                  mi.Float(0.0))
        return i + 1, total + acc, tcnt + c

    i0 = dr.zeros(mi.UInt32, n_q)
    _, total, tcnt = dr.while_loop((i0, dr.zeros(mi.Float, n_q), dr.zeros(mi.UInt32, n_q)),
                                   lambda i, t, c: i < 3, body)
    ref_t = np.zeros(n_q)
    ref_c = np.zeros(n_q, np.int64)
    for i in range(3):
        r = float(np.float32(0.02) + np.float32(i) * np.float32(0.01))
        acc, c = grid.range_query(q, r, lambda j, d2, m: dr.gather(mi.Float, W, j, m),
                                  mi.Float(0.0))
        ref_t += acc.numpy()
        ref_c += c.numpy()
    np.testing.assert_array_equal(tcnt.numpy(), ref_c)
    np.testing.assert_allclose(total.numpy(), ref_t, rtol=1e-5, atol=1e-6)


def test_changing_radius_or_grid_compiles_no_new_kernel():
    rng = np.random.default_rng(12)
    P = uniform(rng, 2000)
    q = point3f(queries(rng, P, 0.1, n=50))
    W = mi.Float(rng.random(len(P)).astype(np.float32))

    def fn(j, d2, m):
        return dr.gather(mi.Float, W, j, m)

    def run(grid, r, k):
        acc, cnt = grid.range_query(q, r, fn, mi.Float(0.0))
        rk, kc = grid.knn(q, k, 2 * r)
        dr.eval(acc, cnt, rk, kc, grid.count(q, r))

    # Compared by IR hash: cache_hit is also true for a kernel an earlier process left in
    # Dr.Jit's disk cache (a baked value met before would go unseen).
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory):
        dr.kernel_history_clear()
        run(HashGrid(point3f(P), 0.1), 0.05, 5)
        first = {h["hash"] for h in dr.kernel_history([dr.KernelType.JIT])}
        g2 = HashGrid(point3f(P[:1500] * 2.0), 0.3, table_size=4096)
        dr.kernel_history_clear()   # (the queries are checked, not the build)
        run(g2, 0.13, 7)  # other radius, k, cell size, table size, origin, point count
        hist = dr.kernel_history([dr.KernelType.JIT])
    assert hist, "kernel history captured nothing"
    misses = [h for h in hist if h["hash"] not in first and h["size"] > 1]
    assert not misses, f"{len(misses)} of {len(hist)} kernels new"


def test_warns_when_cells_reach_position_precision():
    P = point3f(np.random.default_rng(0).random((100, 3)) + 1e4)  # spacing ~1e-3
    with pytest.warns(RuntimeWarning, match="spacing"):
        HashGrid(P, 2e-3)


def test_bad_input_raises():
    P = point3f(np.random.default_rng(0).random((10, 3)))
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="cell_size"):
            HashGrid(P, bad)
    with pytest.raises(ValueError, match="table_size"):
        HashGrid(P, 0.1, table_size=0)
    with pytest.raises(ValueError, match="cell_size"):
        HashGrid(point3f([[0, 0, 0], [1e6, 0, 0]]), 1e-4)  # 1e10 cells along x
    grid = HashGrid(P, 0.1)
    q = point3f([[0.5, 0.5, 0.5]])
    for k in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="`k`"):
            grid.knn(q, k, 0.1)
    for r in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="radius"):
            grid.count(q, r)
        with pytest.raises(ValueError, match="r_max"):
            grid.knn(q, 1, r)
    with pytest.raises(ValueError, match="radius"):
        grid.count(point3f(np.zeros((3, 3))), mi.Float([0.1, 0.2]))
    for scan in (-1, 1.5, True):
        with pytest.raises(ValueError, match="`scan`"):
            grid.range_query(q, 0.1, lambda j, d2, m: mi.Float(1.0), mi.Float(0.0), scan=scan)


def test_mono_variant():
    mi.set_variant("llvm_ad_mono")
    rng = np.random.default_rng(13)
    P = plane(rng, 1500)
    grid = HashGrid(point3f(P), 0.1)
    Q = queries(rng, P, 0.1, n=60)
    check_range(grid, P, Q, 0.05, rng.random(len(P)).astype(np.float32))
    check_knn(grid, P, Q, 20, 0.1)


def test_index_free_grid_answers_like_the_indexed_one():
    """``index=False``: the caller's data permuted once into the grid's order, ``j`` the
    sorted position; counts, sums and k-NN radii equal those of the indexed grid, and the
    grid's only per-point array is the sorted points (plus 4 bytes per slot)."""
    rng = np.random.default_rng(11)
    n = 20_000
    pts = rng.random((3, n)).astype(np.float32)
    val = rng.random(n).astype(np.float32)
    keep = rng.random(n) < 0.8
    P = mi.Point3f(pts)
    q = mi.Point3f(rng.random((3, 500)).astype(np.float32))
    a = HashGrid(P, 0.05, active=mi.Bool(keep))
    b = HashGrid(P, 0.05, table_size=n, active=mi.Bool(keep), index=False)
    vb = b.permute(mi.Float(val))
    assert np.array_equal(np.array(b.order), np.array(a.order))
    b.release_order()
    assert b.order is None and b.table_size == 32768
    fa = lambda j, d2, m: dr.gather(mi.Float, mi.Float(val), j, m)
    fb = lambda j, d2, m: dr.gather(mi.Float, vb, j, m)
    (sa, ca), (sb, cb) = (a.range_query(q, 0.07, fa, mi.Float(0)),
                          b.range_query(q, 0.07, fb, mi.Float(0)))
    assert np.array_equal(np.array(ca), np.array(cb)) and np.array(ca).sum() > 0
    assert np.allclose(np.array(sa), np.array(sb), rtol=1e-6)
    ra, na = a.knn(q, 10, 0.2)
    rb, nb = b.knn(q, 10, 0.2)
    assert np.array_equal(np.array(ra), np.array(rb)) and np.array_equal(np.array(na), np.array(nb))
    assert np.array_equal(np.array(b.sorted_positions.x), np.array(a.sorted_positions.x))
    with pytest.raises(ValueError):
        b.permute(mi.Float(val))


def test_indexed_grid_stores_sorted_points_and_order_only():
    """An indexed grid keeps the sorted points (12 bytes) and the order (4 bytes) per point:
    ``points[i] == positions[order[i]]``, and ``fn`` of ``range_query`` still receives the
    original index (read from the order for the points inside only) for every point inside,
    each exactly once, also where cells share a slot (a tiny table)."""
    rng = np.random.default_rng(12)
    n = 5_000
    P = rng.random((n, 3)).astype(np.float32)
    keep = rng.random(n) < 0.9
    for table in (None, 8):
        g = HashGrid(point3f(P), 0.08, table_size=table, active=mi.Bool(keep))
        assert not hasattr(g, "_records") or g._records is None
        order = np.array(g.order)
        pts = np.stack([np.array(g.points.x), np.array(g.points.y), np.array(g.points.z)], 1)
        assert np.array_equal(pts, P[order])
        assert np.array_equal(np.sort(order), np.flatnonzero(keep))
        Q = rng.random((300, 3)).astype(np.float32)
        # A weight per original index (j mod 7 + 1): the sum checks which indices fn saw.
        ids = mi.Float((np.arange(n) % 7 + 1).astype(np.float32))
        acc, cnt = g.range_query(point3f(Q), 0.05, lambda j, d2, m: dr.gather(mi.Float, ids, j, m),
                                 mi.Float(0))
        d2 = exact_d2(P, Q)
        inside = (d2 <= np.float64(np.float32(0.05)) ** 2) & keep[None, :]
        band = np.abs(d2 - np.float64(np.float32(0.05)) ** 2) <= BAND * 0.05 ** 2
        ok = ~(band & keep[None, :]).any(1)
        assert ok.sum() > 250
        want_c = inside.sum(1)
        want_s = (inside * (np.arange(n) % 7 + 1)[None, :]).sum(1)
        assert np.array_equal(np.array(cnt)[ok], want_c[ok])
        assert np.allclose(np.array(acc)[ok], want_s[ok], rtol=1e-6)


def test_knn_every_list_length_matches_brute_force():
    """The list pass runs with a list of 4, 8 or KNN_LIST values by the rank left inside the
    bracket; ranks on each side of each switch (k <= KNN_LIST goes straight to the list pass,
    larger k through a histogram pass first) and tied distances give the brute force's k-th
    distance and count."""
    rng = np.random.default_rng(21)
    P = rng.random((3000, 3)).astype(np.float32)
    Q = queries(rng, P, 0.1, n=80)
    grid = HashGrid(point3f(P), 0.1)
    for k in (2, 3, 4, 5, 7, 8, 9, 15, 16, 17, 24, 33):
        check_knn(grid, P, Q, k, 0.15)
    # Ties: points on an integer lattice (many equal squared distances at every rank).
    L = np.stack(np.meshgrid(*(np.arange(12, dtype=np.float32),) * 3), -1).reshape(-1, 3) * 0.125
    Ql = (L[rng.integers(0, len(L), 40)] + 0.0).astype(np.float32)
    gl = HashGrid(point3f(L), 0.25)
    for k in (3, 4, 7, 8, 16, 30):
        check_knn(gl, L, Ql, k, 0.5)


def test_knn_one_lane_needing_a_count_pass_runs_two():
    """A k-NN lane whose list is full of ties at r_k gets its count from a count pass; when
    it is the only one (a query at the centre of six points at distance 1, k = 3, beside a
    query without ties), its lane goes in twice (util.no_single_lane), so no kernel runs
    at width 1 (a broadcast variant, compiled the first time a seed leaves one such lane),
    and the counts are still the brute force's."""
    rng = np.random.default_rng(5)
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                    dtype=np.float32)
    far = (rng.random((500, 3)) * 2 + 3).astype(np.float32)
    P = np.concatenate([axes, far])
    Q = np.array([[0, 0, 0], [4, 4, 4]], dtype=np.float32)
    grid = HashGrid(point3f(P), 1.0)
    dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        r, c = grid.knn(point3f(Q), 3, 1.5)
        dr.eval(r, c)
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert float(r[0]) == 1.0 and int(c[0]) == 6
    d2 = ((P[None] - Q[1:2, None]) ** 2).sum(-1)
    kth = np.sort(d2[0])[2]
    assert int(c[1]) == (d2[0] <= np.float32(r[1]) ** 2).sum() >= 3
    assert abs(float(r[1]) ** 2 - kth) <= 1e-6 * kth
    assert not [k for k in hist if k["type"] == dr.KernelType.JIT and k["size"] == 1]


def test_layouts_answer_bit_for_bit(monkeypatch):
    """Packets and float arrays (PACKED_POINTS) hold the same grid: points, order, offsets,
    and every query's answer bit for bit (sums, counts, k-NN radii), indexed (with a mask)
    and index-free."""
    rng = np.random.default_rng(31)
    P = clustered(rng, 4000)
    Q = point3f(queries(rng, P, 0.08, n=400))
    keep = mi.Bool(rng.random(len(P)) < 0.7)
    W = mi.Float(rng.random(len(P)).astype(np.float32))

    def answers(packed, index):
        monkeypatch.setattr(grid_module, "PACKED_POINTS", packed)
        g = HashGrid(point3f(P), 0.1, table_size=1024, active=keep if index else None,
                     index=index)
        assert g.packed == (packed and index)
        w = W if index else g.permute(W)
        fn = lambda j, d2, m: dr.gather(mi.Float, w, j, m) * d2
        acc, cnt = g.range_query(Q, 0.05, fn, mi.Float(0.0), scan=2 if index else 0)
        rk, nk = g.knn(Q, 9, 0.1)
        out = [g.order, g.cell_offsets, g.points.x, g.points.y, g.points.z, acc, cnt, rk, nk,
               g.count(Q, 0.03)]
        return [np.array(x) for x in out]

    for index in (True, False):
        a, b = answers(True, index), answers(False, index)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        assert a[6].sum() > 0


def test_pack_puts_the_callers_word_beside_each_point(layout):
    """HashGrid.pack (index-free grids): queries with word=True hand fn each point's word,
    read with the point where the grid packs (PACKED_POINTS), None otherwise; the sums are
    those of the unpacked grid and the points stay readable."""
    rng = np.random.default_rng(32)
    P = uniform(rng, 3000)
    keep = mi.Bool(rng.random(len(P)) < 0.8)
    Q = point3f(queries(rng, P, 0.1, n=300))
    g = HashGrid(point3f(P), 0.1, active=keep, index=False)
    ids = g.permute(dr.arange(mi.UInt32, len(P)) * 3 + 1)   # a word per point, sorted order
    g.release_order()
    before = [np.array(c) for c in (g.points.x, g.points.y, g.points.z)]
    plain = g.range_query(Q, 0.06, lambda j, d2, m: mi.Float(dr.gather(mi.UInt32, ids, j, m)),
                          mi.Float(0.0))
    dr.eval(plain)
    assert g.pack(ids) == layout == g.packed
    after = [np.array(c) for c in (g.points.x, g.points.y, g.points.z)]
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)
    seen = []

    def fn(j, d2, m, x, w):
        seen.append(w is not None)
        stored = dr.gather(mi.UInt32, ids, j, m)
        word = stored if w is None else w
        return mi.Float(word), dr.select(m & (word != stored), 1.0, 0.0)

    (acc, wrong), cnt = g.range_query(Q, 0.06, fn, (mi.Float(0.0), mi.Float(0.0)), word=True,
                                      scan=2)
    assert seen and all(seen) == layout
    assert float(dr.sum(wrong)[0]) == 0.0
    np.testing.assert_array_equal(np.array(acc), np.array(plain[0]))
    np.testing.assert_array_equal(np.array(cnt), np.array(plain[1]))
    assert np.array(cnt).sum() > 0


def test_pack_refuses_indexed_grids_bad_words_and_large_sets(monkeypatch):
    """HashGrid.pack raises for an indexed grid and for a word that is not one 32-bit array
    of the grid's width, and leaves a grid of more than PACKET_POINTS points unpacked (the
    peak of writing the packets decides there)."""
    rng = np.random.default_rng(33)
    P = point3f(uniform(rng, 100))
    with pytest.raises(ValueError, match="index-free"):
        HashGrid(P, 0.2).pack(dr.zeros(mi.UInt32, 100))
    g = HashGrid(P, 0.2, index=False)
    if grid_module.PACKED_POINTS:
        with pytest.raises(ValueError, match="word"):
            g.pack(dr.zeros(mi.UInt32, 99))
        with pytest.raises(ValueError, match="word"):
            g.pack(mi.Point3f(0.0))
        x0 = np.array(g.points.x)
        monkeypatch.setattr(grid_module, "PACKET_POINTS", 99)
        assert not g.pack(dr.zeros(mi.UInt32, 100)) and not g.packed
        monkeypatch.setattr(grid_module, "PACKET_POINTS", 100)
        assert g.pack(dr.zeros(mi.UInt32, 100)) and g.packed
        np.testing.assert_array_equal(np.array(g.points.x), x0)


def test_interleave_two_and_four_words():
    a = dr.arange(mi.UInt32, 50) * 7
    b = mi.Float(np.linspace(0, 1, 50, dtype=np.float32))
    perm = mi.UInt32(np.random.default_rng(34).permutation(50).astype(np.uint32))
    pairs = grid_module.interleave([a, b], width=2)
    assert dr.width(pairs) == 100
    q = dr.gather(mi.Vector2f, pairs, perm)
    np.testing.assert_array_equal(np.array(dr.reinterpret_array(mi.UInt32, q.x)),
                                  np.array(a)[np.array(perm)])
    np.testing.assert_array_equal(np.array(q.y), np.array(b)[np.array(perm)])
    out = grid_module.gather_interleaved(grid_module.interleave([a, b]), perm,
                                         [mi.UInt32, mi.Float])
    np.testing.assert_array_equal(np.array(out[0]), np.array(a)[np.array(perm)])
    with pytest.raises(ValueError):
        grid_module.interleave([a, b, a], width=2)
    with pytest.raises(ValueError):
        grid_module.interleave([a], width=3)
