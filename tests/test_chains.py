"""The camera walk through delta chains shared by sppm and photonmapper (tracing/chains.py)."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import pmint  # noqa: F401
from pmint.integrators.common import RNG, Film, add_at
from pmint.tracing.chains import walk_delta_chain
from render_utils import load_scene


def _walk(scene, compact_lanes: bool, pick: bool, max_depth: int = 8, seed: int = 3):
    """Per camera lane: the emission seen along the chain and Σ β·g(x) over the shaded
    vertices x (g: a smooth function of the position and the depth)."""
    film = Film(scene.sensors()[0])
    _, ray, beta, _ = film.camera_rays(seed, 0, 1)
    n = film.n_pixels
    emitted, shaded, count = (dr.zeros(mi.Spectrum, n), dr.zeros(mi.Spectrum, n),
                              dr.zeros(mi.Float, n))

    def on_hit(depth, si, b, lanes, active):
        add_at(emitted, dr.select(active, b * si.emitter(scene).eval(si, active), 0.0), lanes)

    def value(depth, si, b):
        return b * (1.0 + 0.25 * si.p.x + 0.1 * si.p.y + dr.opaque(mi.Float, depth))

    if compact_lanes:
        def on_smooth(depth, si, b, lanes, medium):
            add_at(shaded, value(depth, si, b), lanes)
            add_at(count, dr.select(dr.max(b, axis=0) > 0, 1.0, 0.0), lanes)
    else:
        def on_smooth(depth, si, b, lanes, medium, mask):
            add_at(shaded, dr.select(mask, value(depth, si, b), 0.0), lanes)
            add_at(count, dr.select(mask, 1.0, 0.0), lanes)

    walk_delta_chain(scene, ray, beta, dr.arange(mi.UInt32, n), RNG(n, seed), max_depth,
                     on_hit=on_hit, on_smooth=on_smooth, pick=pick, compact_lanes=compact_lanes)
    dr.eval(emitted, shaded, count)
    return np.array(emitted), np.array(shaded), np.array(count)


@pytest.mark.parametrize("pick", [False, True])
def test_compacted_and_whole_wavefronts_walk_alike(pick):
    """Each lane draws its random numbers in the same order however the wavefront is kept,
    so the photonmapper's compacted walk and sppm's masked one give the same sums, to the
    bit, on a scene of glass and mirror spheres (chains of up to 8 delta bounces)."""
    scene = load_scene("cornell-box-spheres", res=32)
    a = _walk(scene, True, pick)
    b = _walk(scene, False, pick)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    emitted, shaded, count = a
    assert shaded.sum() > 0 and emitted.sum() > 0
    if pick:   # one visible point per pixel at most
        assert count.max() <= 1.0
    else:      # the split shades every non-delta vertex of the chain
        assert count.max() >= 1.0


def _plastic_wall():
    return mi.load_dict({
        "type": "scene",
        "wall": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(10.0),
                 "bsdf": {"type": "plastic", "diffuse_reflectance": {"type": "rgb",
                                                                     "value": 0.5}}},
        "sensor": {"type": "perspective", "fov": 20,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 64, "height": 64,
                            "rfilter": {"type": "box"}}},
    })


def test_pick_stops_at_both_lobe_vertices_half_the_time_with_weight_two():
    """sppm's pick: at a plastic wall (smooth and delta lobes) a lane becomes the visible
    point with probability 1/2 and weight 2, so the expected weight is the camera's."""
    scene = _plastic_wall()
    film = Film(scene.sensors()[0])
    _, ray, beta, _ = film.camera_rays(5, 0, 1)
    n = film.n_pixels
    got_w = dr.zeros(mi.Spectrum, n)
    got = dr.zeros(mi.Float, n)

    def on_smooth(depth, si, b, lanes, medium, mask):
        add_at(got_w, dr.select(mask, b, 0.0), lanes)
        add_at(got, dr.select(mask, 1.0, 0.0), lanes)

    walk_delta_chain(scene, ray, beta, dr.arange(mi.UInt32, n), RNG(n, 5), 0,
                     on_hit=lambda *a: None, on_smooth=on_smooth, pick=True,
                     compact_lanes=False)
    got, got_w = np.array(got), np.array(got_w)[0]
    beta = np.broadcast_to(np.array(beta)[0], got.shape)   # (the sensor weight may be one value)
    frac = got.mean()
    assert abs(frac - 0.5) < 5 * np.sqrt(0.25 / n), frac
    stopped = got > 0
    np.testing.assert_allclose(got_w[stopped], 2.0 * beta[stopped], rtol=1e-6)
    assert abs(got_w.sum() / beta.sum() - 1.0) < 5 * np.sqrt(1.0 / n)


@pytest.mark.parametrize("hide", [False, True])
def test_emission_loop_matches_the_walk(hide):
    """delta_chain_emission (the photonmapper's emission-only rays as one symbolic loop)
    against walk_delta_chain with emission added at every vertex: the same random numbers in
    the same order, so the same emission per lane up to float rounding, through chains of
    glass and mirrors, with and without the directly seen emitter."""
    from pmint.tracing.chains import delta_chain_emission
    scene = load_scene("cornell-box-spheres", res=64)
    film = Film(scene.sensors()[0])
    seed = 5
    spp = 8
    _, ray, beta, _ = film.camera_rays(seed, 0, spp)
    n = film.n_pixels * spp
    walked = dr.zeros(mi.Spectrum, n)

    def on_hit(depth, si, b, lanes, active):
        if depth > 0 or not hide:
            add_at(walked, b * si.emitter(scene).eval(si), lanes)

    walk_delta_chain(scene, ray, beta, dr.arange(mi.UInt32, n), RNG(n, seed), 8, on_hit=on_hit)
    looped = delta_chain_emission(scene, ray, beta, RNG(n, seed), 8, hide)
    a, b = np.array(walked), np.array(looped)
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    # The light is seen (directly: ~0.6 % of the lanes) and through the spheres (its small
    # images: one lane of these 32 K).
    seen = (a.max(0) > 0).sum()
    assert seen >= (1 if hide else 100), seen


def _plastic_box():
    """The Cornell box with a smooth plastic floor (a smooth and a delta lobe), a glass and a
    mirror box."""
    d = mi.cornell_box()
    d["floor"]["bsdf"] = {"type": "plastic", "diffuse_reflectance": {"type": "rgb",
                                                                     "value": 0.4}}
    d["small-box"]["bsdf"] = {"type": "dielectric"}
    d["large-box"]["bsdf"] = {"type": "conductor"}
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = 32
    return mi.load_dict(d)


@pytest.mark.parametrize("name", ["cornell-box-spheres", "plastic-box"])
def test_stages_match_the_walk(name):
    """delta_chain_stages (the photonmapper's camera pass and final-gather chains as stages
    of symbolic loops) against walk_delta_chain with the same callbacks (Jensen's split:
    every non-delta vertex shaded, its delta lobe followed too): per lane the same random
    numbers in the same order, so the same emission and shaded sums up to float rounding
    (the shaded value depends on the vertex's walk depth, which the stages pass per lane).
    On the plastic floor the reflections go on in a second stage."""
    from pmint.tracing.chains import delta_chain_stages
    scene = load_scene(name, res=32) if name != "plastic-box" else _plastic_box()
    film = Film(scene.sensors()[0])
    seed, spp = 4, 4
    _, ray, beta, _ = film.camera_rays(seed, 0, spp)
    n = film.n_pixels * spp
    out = {k: (dr.zeros(mi.Spectrum, n), dr.zeros(mi.Spectrum, n)) for k in ("walk", "stages")}
    stages = []

    def value(si, b, depth):
        return b * (1.0 + 0.25 * si.p.x + 0.1 * si.p.y + 0.5 * mi.Float(depth))

    def on_hit(depth, si, b, lanes, active):
        add_at(out["walk"][0], b * si.emitter(scene).eval(si, active), lanes)

    def on_smooth(depth, si, b, lanes, medium):
        add_at(out["walk"][1], value(si, b, dr.opaque(mi.UInt32, depth)), lanes)

    def on_smooth_stage(stage, si, b, lanes, depth):
        stages.append(stage)
        add_at(out["stages"][1], value(si, b, depth), lanes)

    walk_delta_chain(scene, ray, beta, dr.arange(mi.UInt32, n), RNG(n, seed), 8,
                     on_hit=on_hit, on_smooth=on_smooth)
    delta_chain_stages(scene, ray, beta, dr.arange(mi.UInt32, n), RNG(n, seed), 8, False,
                       lambda e, lanes: add_at(out["stages"][0], e, lanes), on_smooth_stage)
    (e1, s1), (e2, s2) = ([np.array(x) for x in out[k]] for k in ("walk", "stages"))
    np.testing.assert_allclose(e2, e1, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s2, s1, rtol=1e-5, atol=1e-6)
    assert s1.sum() > 0 and e1.sum() > 0
    assert (max(stages) >= 1) == (name == "plastic-box"), stages


@pytest.mark.parametrize("name", ["cornell-box-spheres", "plastic-box"])
def test_stages_walk_depth_per_lane(name):
    """delta_chain_stages with a walk depth per lane (``lane_walk``: the photonmapper's
    final-gather chains under max_depth) gives each lane what the stages with that walk
    depth for every lane give it: the same random numbers, so the same emission and shaded
    sums up to float rounding; and the walk depth matters (lanes of walk 3 sum otherwise at
    walk 0)."""
    from pmint.tracing.chains import delta_chain_stages
    scene = load_scene(name, res=32) if name != "plastic-box" else _plastic_box()
    film = Film(scene.sensors()[0])
    seed, spp = 5, 2
    _, ray, beta, _ = film.camera_rays(seed, 0, spp)
    n = film.n_pixels * spp
    walks = np.random.default_rng(0).integers(0, 4, n).astype(np.uint32)

    def run(walk, lane_walk=None):
        e, s = dr.zeros(mi.Spectrum, n), dr.zeros(mi.Spectrum, n)

        def on_smooth(stage, si, b, lanes, depth):
            add_at(s, b * (1.0 + 0.25 * si.p.x + 0.5 * mi.Float(depth)), lanes)
        delta_chain_stages(scene, ray, beta, dr.arange(mi.UInt32, n), RNG(n, seed), walk, False,
                           lambda x, lanes: add_at(e, x, lanes), on_smooth, lane_walk)
        return np.array(e), np.array(s)

    e, s = run(3, mi.UInt32(walks))
    for w in range(4):
        e_w, s_w = run(w)
        sel = walks == w
        np.testing.assert_allclose(e[:, sel], e_w[:, sel], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s[:, sel], s_w[:, sel], rtol=1e-5, atol=1e-6)
    # and the walk depth matters here: lanes of walk 0 and walk 3 differ
    e0, s0 = run(0)
    assert np.abs(s0[:, walks == 3] - s[:, walks == 3]).max() > 1e-3


def test_a_loops_random_stream_read_later_runs_no_kernel():
    """A loop never changes a PCG32's increment; read after the loop's outputs were
    evaluated (RNG.take gathers it), it must not run the loop again (it did: the
    photonmapper's camera stages each traced their delta-chain loop twice)."""
    from pmint.tracing.chains import delta_chain_loop
    scene = load_scene("cornell-box-spheres", res=16)
    film = Film(scene.sensors()[0])
    _, ray, beta, _ = film.camera_rays(2, 0, 1)
    rng = RNG(film.n_pixels, 2)
    dr.eval(rng.pcg.state, rng.pcg.inc)
    out = delta_chain_loop(scene, ray, beta, rng.pcg, 0, 8, False, True)
    dr.eval(*out, rng.pcg.state)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        dr.eval(rng.pcg.inc)
        assert not dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
