"""pmint.search.beams.BeamGrid against numpy brute force: segment queries (the beam radiance
estimate's search) and point queries, with heavy-tailed radii, axis-aligned and random
directions, infinite and short segments, origins outside the grid, and empty input."""
from __future__ import annotations

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from pmint.search.beams import MAX_ENTRIES_PER_POINT, BeamGrid


def _spheres(n=6000, seed=1):
    rng = np.random.default_rng(seed)
    P = rng.random((3, n)).astype(np.float32)
    P[:, : n // 3] *= 0.2                     # a dense corner
    R = (0.005 + 0.08 * rng.random(n) ** 4).astype(np.float32)   # heavy-tailed radii
    return P, R


def _brute_segments(P, R, O, D, T):
    v = P[:, None, :] - O[:, :, None]                     # 3 x m x n
    tc = (v * D[:, :, None]).sum(0)
    d2 = ((v - tc[None] * D[:, :, None]) ** 2).sum(0)
    return (d2 < (R * R)[None]) & (tc >= 0) & (tc <= T[:, None])


def _query(g, O, D, T):
    def fn(j, t_c, d2, r2, mask):
        return (mi.Float(j) + 1.0, t_c)
    (ids, tsum), cnt = g.query(mi.Point3f(O), mi.Vector3f(D), mi.Float(T), fn,
                               (mi.Float(0.0), mi.Float(0.0)))
    return np.array(ids, dtype=np.float64), np.array(tsum), np.array(cnt)


def test_segment_queries_match_brute_force():
    P, R = _spheres()
    g = BeamGrid(mi.Point3f(P), mi.Float(R))
    assert g.n_entries <= MAX_ENTRIES_PER_POINT * g.n_points
    rng = np.random.default_rng(2)
    m = 400
    O = (rng.random((3, m)) * 1.6 - 0.3).astype(np.float32)   # some outside the grid
    D = rng.normal(size=(3, m))
    D[:, :6] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, 1], [-1, 0, 0], [0, 1, 0], [0, 0, -1]]).T
    D = (D / np.linalg.norm(D, axis=0)).astype(np.float32)
    T = (rng.random(m) * 1.5).astype(np.float32)
    T[::7] = np.inf
    ids, tsum, cnt = _query(g, O, D, T)
    hit = _brute_segments(P.astype(np.float64), R.astype(np.float64), O.astype(np.float64),
                          D.astype(np.float64), T.astype(np.float64))
    want_cnt = hit.sum(1)
    want_ids = (hit * (np.arange(P.shape[1]) + 1.0)).sum(1)
    # float32 against float64 decides spheres grazed within rounding: allow one per query
    # in a few queries, nothing else
    diff = np.abs(cnt - want_cnt)
    assert diff.max() <= 1 and (diff > 0).sum() <= 2, np.flatnonzero(diff)
    exact = diff == 0
    assert np.allclose(ids[exact], want_ids[exact]), "a sphere counted twice or the wrong one"
    assert want_cnt.mean() > 3   # the test sees many spheres per segment


def test_point_queries_match_brute_force():
    P, R = _spheres(seed=3)
    g = BeamGrid(mi.Point3f(P), mi.Float(R))
    rng = np.random.default_rng(4)
    X = (rng.random((3, 500)) * 1.2 - 0.1).astype(np.float32)
    X[:, :100] *= 0.2                          # in the dense corner

    def fn(j, d2, r2, mask):
        return mi.Float(j) + 1.0
    ids, cnt = g.point_query(mi.Point3f(X), fn, mi.Float(0.0))
    ids, cnt = np.array(ids, dtype=np.float64), np.array(cnt)
    inside = ((P[:, None, :] - X[:, :, None]) ** 2).sum(0) < (R * R)[None]
    assert np.array_equal(cnt, inside.sum(1))
    assert np.allclose(ids, (inside * (np.arange(P.shape[1]) + 1.0)).sum(1))
    assert inside.sum(1).mean() > 1


def test_empty_and_bad_input():
    g = BeamGrid(mi.Point3f(), mi.Float())
    (acc, cnt) = g.query(mi.Point3f(0, 0, 0), mi.Vector3f(1, 0, 0), mi.Float(1.0),
                         lambda j, t, d2, r2, m: mi.Float(1.0), mi.Float(0.0))
    assert dr.width(cnt) == 1 and int(cnt[0]) == 0
    with pytest.raises(ValueError, match="radius"):
        BeamGrid(mi.Point3f([0.0], [0.0], [0.0]), mi.Float([0.0]))
    with pytest.raises(ValueError, match="radii"):
        BeamGrid(mi.Point3f([0.0, 1.0], [0.0, 1.0], [0.0, 1.0]), mi.Float([0.1]))
