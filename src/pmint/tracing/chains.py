"""Camera walks through delta chains: the f_r,S recursion of every camera pass (issue 13).

A camera ray of the photon-density integrators is followed through delta lobes (mirrors,
smooth glass, the delta part of ``plastic``), up to a walk depth, to the vertices where a
density estimate or emitter sampling takes over. Two integrators walk that way and differ
only in what a vertex with a non-delta lobe does:

* ``photonmapper`` (Jensen's split of f_r, seed document, "Phase 2"): shade the vertex with
  its f_r,D part *and* follow its delta lobe (``pick=False``);
* ``sppm``/``ppm`` (one visible point per pixel and pass, Hachisuka et al. 2008): a vertex
  with both lobes becomes the visible point or is passed through its delta lobe, with
  probability 1/2 each and weight 2 (``pick=True``); a purely smooth vertex always stops.

The photonmapper's wavefront (final-gather chains; camera passes in scenes with media or
null components, or with a max_depth) is compacted at every bounce (``dr.compress``), so the
few lanes that go on through glass and mirrors cost only themselves in its heavy shading;
``lanes`` says which caller lane each compacted one is. sppm's stays whole, with a mask
(``compact_lanes`` False): it only stores a few values per vertex. Callers see the walk
through callbacks:

* ``on_hit(depth, si, beta, lanes, active)``: every vertex reached (``si`` valid or not;
  ``active`` False on lanes that no longer walk or whose segment ended in a medium), e.g.
  emission seen through the chain;
* ``on_smooth(depth, si, beta, lanes, medium)``: a compact batch of the vertices that are
  shaded (``pick``: that stopped there, with the pick's weight in ``beta``;
  ``compact_lanes`` False: the whole wavefront and a mask);
* ``segment(depth, ray, medium, beta, lanes, rng, channel[, mask])`` (scenes with media): how
  a ray reaches its next surface, returning ``(si, beta, medium, active)``. The photonmapper
  marches (transmittance, beam estimates on the way); sppm takes a free flight, whose
  collisions become volume visible points and end the walk (``active`` False).

Walk depth d reaches its vertex with d + 1 segments from the camera (or from ``ray``).
Without media and null components the kernels are those of plain ``ray_intersect`` walks.
The random numbers each lane draws (in order: the segment's, the pick's, the lobe sample's)
do not depend on how the wavefront is compacted: ``RNG.take`` moves each lane's stream.

Scenes without media and null components need no host round trip inside a walk, and there
:func:`delta_chain_loop` walks as ONE symbolic loop, like Mitsuba's ``path``, adding the
emission on the way: to the first vertex with a non-delta lobe (the photonmapper's camera
pass then shades those in one batch and walks on from the ones with a delta lobe too:
``PhotonMapper.camera_stages``), or through every delta lobe (its emission-only rays,
:func:`delta_chain_emission`). sppm's camera pass has a loop of its own with its pick
(``sppm._visible_points_loop``). The wavefront walk's first bounce writes every lane's state
for the compaction; the loop keeps it in registers: the emission-only rays ran 2x faster.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..estimators import delta_context
from ..integrators.common import compact, while_active
from .media import after_surface, sample_channel
from .rays import spawn_ray
from .transport import has_delta_scatter, intersect, sample_lobes


def delta_flags(flags, valid, null: bool, media) -> tuple:
    """(smooth, delta) per lane: the BSDF has a non-delta lobe / a delta lobe to follow.
    With null components or media (static) a null component is no delta lobe: the walks
    step over it (tracing/transport.py)."""
    smooth = valid & mi.has_flag(flags, mi.BSDFFlags.Smooth)
    delta = valid & (has_delta_scatter(flags) if null or media else
                     mi.has_flag(flags, mi.BSDFFlags.Delta))
    return smooth, delta


def pick_lobe(smooth, delta, u):
    """SPPM's one visible point per camera path: at a vertex with both lobes (e.g.
    ``plastic``) the path stops there or follows its delta lobe with probability 1/2 each.
    Returns (stop, delta lobe followed, the weight 2 of either choice there, else 1)."""
    stop = smooth & (~delta | (u < 0.5))
    return stop, delta & ~stop, dr.select(smooth & delta, 2.0, 1.0)


def walk_delta_chain(scene: mi.Scene, ray: mi.Ray3f, beta, lanes, rng, max_depth: int, *,
                     on_hit, on_smooth=None, pick: bool = False, null: bool = False,
                     media=None, medium=None, channel=None, segment=None, si=None,
                     compact_lanes: bool = True) -> None:
    """Follow ``ray`` (per lane throughput ``beta``, caller lanes ``lanes``, random
    streams ``rng``: a :class:`pmint.integrators.common.RNG`) through delta lobes for walk
    depths 0 … ``max_depth`` (module docstring for the callbacks and ``pick``).

    ``null``, ``media`` (static: the scene's null components, its SceneMedia or None):
    null components are stepped over; with media the rays travel in ``medium`` (per lane)
    with the colour channel ``channel`` of their free flights (None: drawn here, first),
    and ``segment`` takes each ray to its next surface. ``si``: the first hit, if known.

    ``compact_lanes`` False: the wavefront stays whole, with a mask of the lanes still
    walking (what the photonmapper's heavy shading needs is a compact batch; a caller that
    only stores a few values per vertex pays more for compaction's host round trips than it
    saves: sppm's camera pass at 128² was 1.1-1.2x slower compacted). Then
    ``on_smooth(depth, si, beta, lanes, medium, mask)`` gets the whole wavefront and the
    mask of its shaded lanes, and ``segment`` gets the mask as an eighth argument.
    """
    if max_depth < 0:
        return
    lanes = mi.UInt32(lanes)
    dr.make_opaque(lanes)   # a stored array at every depth (an arange would fold into gathers)
    ctx = delta_context()
    if media and channel is None:
        channel = sample_channel(rng.next_1d(), media.spectral)
    walking = True if compact_lanes else dr.full(mi.Bool, True, dr.width(lanes))
    for depth in range(max_depth + 1):
        active = walking
        if si is None or depth > 0:
            if media:
                seg = (depth, ray, medium, beta, lanes, rng, channel)
                si, beta, medium, active = segment(*seg) if compact_lanes else \
                    segment(*seg, walking)
            else:
                si, beta = intersect(scene, ray, rng, walking, null, beta)
        on_hit(depth, si, beta, lanes, active)
        bsdf = si.bsdf(ray)
        smooth, delta = delta_flags(bsdf.flags(), si.is_valid() & active, null, media)
        w_pick = None
        if pick:   # one of the two with probability 1/2 where the vertex has both lobes
            stop, delta, w_pick = pick_lobe(smooth, delta, rng.next_1d())
        else:
            stop = smooth
        b_stop = beta if w_pick is None else beta * w_pick
        # Opaque (evaluated, no literal fields): what on_smooth reads are the same arrays
        # however the bounce came about (null passes or none, a pick or none), so its
        # kernels are the same, whatever depth and render iteration they run in.
        dr.make_opaque(si, b_stop, stop, delta)
        if on_smooth is not None and not compact_lanes:
            on_smooth(depth, si, b_stop, lanes, medium, stop)
        elif on_smooth is not None:
            idx, keep_w = compact(stop)
            if dr.width(idx):
                g = lambda x: dr.gather(type(x), x, idx)
                shaded = (g(si), g(b_stop) * keep_w, g(lanes), g(medium) if media else None)
                dr.eval(shaded)  # padded or not, the kernels that follow read the same inputs
                on_smooth(depth, *shaded)
        if depth == max_depth:
            break
        bs, w = sample_lobes(bsdf, ctx, si, rng.next_1d(), rng.next_2d(), delta, null)
        beta = beta * w if w_pick is None else beta * w * w_pick
        alive = delta & (bs.pdf > 0) & (dr.max(beta, axis=0) > 0)
        wo = si.to_world(bs.wo)
        ray = spawn_ray(si, wo)
        if media:   # leaving a medium boundary: the medium of the side the ray goes to
            medium = dr.select(alive, after_surface(si, wo, medium), medium)
            dr.eval(medium)
        if not compact_lanes:
            walking = alive
            dr.eval(walking, beta, ray, rng.pcg.state)
            if not dr.any(walking):
                break
            continue
        dr.eval(alive, beta, ray, rng.pcg.state)
        keep, keep_w = compact(alive)
        if dr.width(keep) == 0:
            break
        g = lambda x: dr.gather(type(x), x, keep)
        ray, beta, lanes, rng = g(ray), g(beta) * keep_w, g(lanes), rng.take(keep)
        if media:
            medium, channel = g(medium), g(channel)
        dr.eval(ray, beta, lanes, rng.pcg.state, rng.pcg.inc)


def delta_chain_loop(scene: mi.Scene, ray: mi.Ray3f, beta, pcg, depth, max_depth,
                     hide_emitters: bool, stop_at_smooth: bool):
    """:func:`walk_delta_chain`'s walk as ONE symbolic loop, like Mitsuba's ``path``, in
    scenes without null components or media (there the walk calls no medium code, and its
    intersections need no host round trips). Each lane starts at walk depth ``depth`` (int
    or per lane) and goes on to ``max_depth`` (int or ``mi.UInt32`` per lane), adding the
    emission of every vertex it reaches times β (walk depth 0 left out if
    ``hide_emitters``) and following delta lobes.
    ``stop_at_smooth``: a lane stops at the first vertex with a non-delta lobe (to be
    shaded: ``found``), keeping the ray that reached it and its preliminary intersection
    (``ray_intersect`` is ``ray_intersect_preliminary`` then ``compute_surface_interaction``:
    the vertex again, bit for bit, without tracing the ray again); else it follows the delta
    lobes of such vertices too (what the photonmapper's emission-only rays see).

    Random numbers: ``pcg.next_float32`` three per delta lobe sampled, in the walk's order
    (``pcg`` is advanced in place, as Dr.Jit loops update their state).
    Returns ``(emitted, found, ray, beta, depth, hit)``: ``depth`` the walk depth of the
    found vertex, ``hit`` its ``mi.PreliminaryIntersection3f`` (None without
    ``stop_at_smooth``).
    """
    n = max(dr.width(ray.o), dr.width(ray.d), dr.width(beta))
    ctx = delta_context()
    walk_max = dr.opaque(mi.UInt32, max_depth) if isinstance(max_depth, int) else max_depth
    hide = dr.opaque(mi.Bool, hide_emitters)
    if isinstance(depth, int):
        depth = dr.opaque(mi.UInt32, depth, n)

    def body(depth, active, ray, beta, emitted, found, pcg, *hit):
        pi = scene.ray_intersect_preliminary(ray, False, active)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.All, active)
        seen = active & ((depth > 0) | ~hide)
        emitted[seen] += beta * si.emitter(scene).eval(si, seen)
        bsdf = si.bsdf(ray)
        smooth, delta = delta_flags(bsdf.flags(), active & si.is_valid(), False, None)
        if stop_at_smooth:
            found |= smooth
            delta &= ~smooth
            hit = (dr.select(smooth, pi, hit[0]),)
        delta &= depth < walk_max
        bs, w = bsdf.sample(ctx, si, pcg.next_float32(delta),
                            mi.Point2f(pcg.next_float32(delta), pcg.next_float32(delta)), delta)
        beta = dr.select(delta, beta * w, beta)
        alive = delta & (bs.pdf > 0) & (dr.max(beta, axis=0) > 0)
        ray = dr.select(alive, spawn_ray(si, si.to_world(bs.wo)), ray)
        return dr.select(alive, depth + 1, depth), alive, ray, beta, emitted, found, pcg, *hit

    state = (mi.UInt32(depth), dr.full(mi.Bool, True, n), mi.Ray3f(ray), mi.Spectrum(beta),
             dr.zeros(mi.Spectrum, n), dr.zeros(mi.Bool, n), pcg) + \
        ((dr.zeros(mi.PreliminaryIntersection3f, n),) if stop_at_smooth else ())
    depth, _, ray, beta, emitted, found, _, *hit = while_active(
        state, body, ("depth", "active", "ray", "beta", "emitted", "found", "pcg")
        + (("hit",) if stop_at_smooth else ()), "pmint.delta_chain_loop")
    return emitted, found, ray, beta, depth, (hit[0] if hit else None)


def delta_chain_emission(scene: mi.Scene, ray: mi.Ray3f, beta, rng, max_depth: int,
                         hide_emitters: bool):
    """Per lane: the emission ``ray`` sees directly or through delta lobes (E S* L paths)
    for walk depths 0 … ``max_depth`` (:func:`delta_chain_loop`): what
    :func:`walk_delta_chain` adds with an ``on_hit`` that sums the emission and no
    ``on_smooth``, with the same random numbers in the same order (the same result up to
    the order of float additions)."""
    return delta_chain_loop(scene, ray, beta, rng.pcg, 0, max_depth, hide_emitters, False)[0]


def delta_chain_stages(scene: mi.Scene, ray: mi.Ray3f, beta, lanes, rng, walk: int,
                       hide_emitters: bool, on_emitted, on_smooth, lane_walk=None) -> None:
    """:func:`walk_delta_chain` with an ``on_smooth``, in scenes without null components or
    media and for walk depths 0 … ``walk`` (``lane_walk``: per lane 0 … that ``mi.UInt32``,
    at most ``walk``), as stages of :func:`delta_chain_loop`: a stage walks every lane to its
    first vertex with a non-delta lobe, ``on_smooth(stage, si, beta, lanes, depth)`` shades
    all those vertices (``depth``: each one's walk depth, ``mi.UInt32``) in one batch, and
    where such a vertex has a delta lobe too (Jensen's split: smooth ``plastic``) its lanes
    sample the lobe and walk on in the next stage. ``on_emitted(emitted, lanes)`` (None: not
    wanted) gets each stage's emission seen on the way, β-weighted (walk depth 0 left out if
    ``hide_emitters``). A scene without such vertices takes one stage: one loop kernel and
    one shading batch, instead of a kernel, a compaction and a batch per bounce. ``rng`` (a
    :class:`pmint.integrators.common.RNG`): per lane the wavefront walk's random numbers in
    its order, so the same sums up to float rounding (tests/test_chains.py)."""
    ctx = delta_context()
    depth = 0
    walk_op = dr.opaque(mi.UInt32, walk) if lane_walk is None else mi.UInt32(lane_walk)
    for stage in range(walk + 1):
        emitted, found, ray, beta, depth, hit = delta_chain_loop(
            scene, ray, beta, rng.pcg, depth, walk if lane_walk is None else walk_op,
            hide_emitters, True)
        if on_emitted is not None:
            on_emitted(emitted, lanes)
        # (and on_emitted's scatter; inc too: a gather of the last compaction, stored here in
        # the loop's kernel rather than by a kernel of its own at the next one)
        dr.eval(found, ray, beta, depth, hit, rng.pcg.state, rng.pcg.inc, walk_op)
        idx, keep_w = compact(found)
        if dr.width(idx) == 0:
            return
        g = lambda x: dr.gather(type(x), x, idx)  # noqa: E731
        ray, beta, lanes, depth, rng = g(ray), g(beta) * keep_w, g(lanes), g(depth), rng.take(idx)
        if lane_walk is not None:
            walk_op = g(walk_op)
        # The vertex the loop stopped at, from its preliminary intersection (the same ray).
        si = g(hit).compute_surface_interaction(ray, mi.RayFlags.All)
        dr.eval(si, beta)
        on_smooth(stage, si, beta, lanes, depth)
        # f_r,S part at vertices that have a delta lobe too: the walk goes on through it.
        bsdf = si.bsdf(ray)
        _, delta = delta_flags(bsdf.flags(), si.is_valid(), False, None)
        delta &= depth < walk_op
        bs, w = bsdf.sample(ctx, si, rng.next_1d(), rng.next_2d(), delta)
        beta = beta * w
        alive = delta & (bs.pdf > 0) & (dr.max(beta, axis=0) > 0)
        ray = spawn_ray(si, si.to_world(bs.wo))
        # (and on_smooth's scatter)
        dr.eval(alive, beta, ray, rng.pcg.state, rng.pcg.inc, walk_op)
        idx, keep_w = compact(alive)
        if dr.width(idx) == 0:
            return
        g = lambda x: dr.gather(type(x), x, idx)  # noqa: E731
        ray, beta, lanes, depth, rng = (g(ray), g(beta) * keep_w, g(lanes), g(depth) + 1,
                                        rng.take(idx))
        if lane_walk is not None:
            walk_op = g(walk_op)
