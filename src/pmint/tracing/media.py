"""Participating media: medium tracking, free-flight sampling and transmittance (issue 13).

Written once for every walk that crosses media (the photon tracer, the camera walks of
``sppm``/``ppm``, their next event estimation), on Mitsuba's own medium interfaces, the
way Mitsuba's ``volpath``/``prbvolpath`` use them:

* **Medium tracking.** A ray carries the medium it travels in (``mi.MediumPtr``, None in
  vacuum). Camera rays start in the sensor's medium, photons in their emitter's
  (``Emitter.get_medium()``; Mitsuba 3's area emitters carry none, so an area light emits
  into its shape's exterior medium). Crossing a surface that is a medium transition
  (``interior``/``exterior`` set) into direction d: ``si.target_medium(d)``; an opaque
  surface that is not a transition keeps the ray in its medium (a wall of a fog-filled room).
* **Free flight** (:func:`free_flight`). ``Medium.sample_interaction`` samples a distance
  against the medium's majorant in one colour channel (chosen per path, uniformly, when a
  medium's extinction varies per channel: :func:`sample_channel`), and
  ``transmittance_eval_pdf`` gives the weight Tr/p of that distance (Novák et al. 2018,
  "Monte Carlo methods for volumetric light transport simulation", eq. 20 with a single
  channel's pdf). In a heterogeneous medium a collision is real with probability
  P = mean(σ_t/σ̄) and null otherwise (delta tracking: weight 1/P at a real collision,
  σ_n/(1 - P) at a null one, after which the flight goes on from the collision: volpath's
  ``handle_null_scattering``). Homogeneous media need no loop (σ̄ = σ_t, every collision real).
  The weight of a real collision leaves out σ_s: the caller multiplies it (a volume photon
  is stored with the scattered flux Φ·σ_s·Tr/p, whose density Σ Φ_p / V estimates σ_s
  times the fluence; then the phase function's sampling weight).
* **Transmittance** (:func:`transmittance`) of a shadow ray through media and null surfaces:
  exact ``exp(-σ_t d)`` in homogeneous media, ratio tracking (σ_n/σ̄ per collision) in
  heterogeneous ones, ``eval_null_transmission`` at null surfaces (volpath's next event
  estimation); any other surface blocks it.

A scene without media never calls into this module (:func:`scene_media` is static), so
its kernels stay as they were.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..scene_info import scene_shapes
from ..util import channel_mean
from .rays import offset_origin, surface_offset
from .transport import NULL_MAX_PASSES, has_null, null_step

#: Surfaces (null passes and medium boundaries) one ray segment of a walk steps over at most.
MEDIUM_MAX_PASSES = NULL_MAX_PASSES


@dataclass(frozen=True)
class SceneMedia:
    """What the scene's media need of the kernels (static flags)."""
    present: bool         # some shape, sensor or emitter references a medium
    heterogeneous: bool   # some medium is not homogeneous (null collisions)
    spectral: bool        # some medium's extinction varies per channel (channel sampling)
    names: tuple = ()     # their plugin names, for messages

    def __bool__(self) -> bool:
        return self.present


def scene_media(scene: mi.Scene) -> SceneMedia:
    """The media a scene's shapes (interior/exterior), sensors and emitters reference."""
    found = {}
    for shape, _, _ in scene_shapes(scene):
        for m in (shape.interior_medium(), shape.exterior_medium()):
            if m is not None:
                found[id(m)] = m
    for ep in list(scene.sensors()) + list(scene.emitters()):
        m = ep.get_medium()
        if m is not None:
            found[id(m)] = m
    media = list(found.values())
    return SceneMedia(bool(media), any(not m.is_homogeneous() for m in media),
                      any(m.has_spectral_extinction() for m in media),
                      tuple(sorted({type(m).__name__ for m in media})))


def medium_table(media: list) -> mi.MediumPtr:
    """A pointer array of ``media`` (None allowed) to gather from per lane."""
    return mi.MediumPtr(list(media))


def emitter_media(scene: mi.Scene) -> list:
    """Per emitter: the medium its light leaves into (``get_medium()``, or for an area light
    its shape's exterior medium)."""
    shape_of = {}
    for shape, _, _ in scene_shapes(scene):
        if shape.emitter() is not None:
            shape_of[id(shape.emitter())] = shape
    out = []
    for em in scene.emitters():
        m = em.get_medium()
        if m is None and id(em) in shape_of:
            m = shape_of[id(em)].exterior_medium()
        out.append(m)
    return out


def sensor_medium(sensor: mi.Sensor, n: int) -> mi.MediumPtr:
    """Camera rays' medium, broadcast to ``n`` lanes."""
    m = sensor.get_medium()
    return dr.gather(mi.MediumPtr, medium_table([m, m]), dr.zeros(mi.UInt32, n))


def sample_channel(u, spectral: bool) -> mi.UInt32:
    """The colour channel whose extinction a path samples distances with (volpath: uniform
    per path in RGB); channel 0 when no medium's extinction varies per channel."""
    if not spectral:
        return dr.zeros(mi.UInt32, dr.width(u))
    c = dr.size_v(mi.Spectrum)
    return mi.UInt32(dr.minimum(mi.Float(u) * c, c - 1))


def channel_of(s, channel) -> mi.Float:
    """Channel ``channel`` (per lane) of the spectrum ``s``."""
    if dr.size_v(mi.Spectrum) == 1:
        return s[0]
    return dr.select(channel == 0, s[0], dr.select(channel == 1, s[1], s[2]))


def after_surface(si: mi.SurfaceInteraction3f, d, medium) -> mi.MediumPtr:
    """The medium a ray leaving ``si`` in world direction ``d`` travels in."""
    return dr.select(si.is_medium_transition(), si.target_medium(d), medium)


def _at_distance(t) -> mi.SurfaceInteraction3f:
    """An interaction that only carries the distance ``t`` (what transmittance_eval_pdf reads
    of its surface argument)."""
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(t))
    si.t = t
    return si


def free_flight(medium, ray: mi.Ray3f, t_surface, pcg: mi.PCG32, channel, active,
                heterogeneous: bool):
    """Sample where the ray, travelling in ``medium`` towards a surface ``t_surface`` away
    (inf: none), first collides for real (module docstring).

    Returns (mei, scattered, weight): ``scattered`` lanes have a real collision at ``mei``
    (weight Tr/p, times 1/P for delta tracking; σ_s not included), the others reach the
    surface with weight Tr/p. Lanes outside ``active`` get weight 1 and no collision.
    """
    active = mi.Bool(active) & (medium != None)   # noqa: E711 (pointer test)
    if not heterogeneous:
        r = mi.Ray3f(ray.o, ray.d, t_surface, ray.time, ray.wavelengths)
        mei = medium.sample_interaction(r, pcg.next_float32(), channel, active)
        tr, pdf = medium.transmittance_eval_pdf(mei, _at_distance(t_surface), active)
        p = channel_of(pdf, channel)
        w = dr.select(active, dr.select(p > 0, mi.Spectrum(tr) / p, 0.0), 1.0)
        return mei, active & mei.is_valid(), w
    return _delta_tracking(medium, ray, t_surface, pcg, channel, active)


def _delta_tracking(medium, ray, t_surface, pcg, channel, active):
    n = dr.width(active)

    def body(o, t_left, w, scattered, out, pcg, loop):
        r = mi.Ray3f(o, ray.d)
        r.maxt = t_left
        mei = medium.sample_interaction(r, pcg.next_float32(), channel, loop)
        hit = loop & mei.is_valid()
        # Medium::transmittance_eval_pdf against the majorant σ̄, written out (its surface
        # argument built in the loop would bake the wavefront size into the kernel):
        # Tr = exp(-σ̄ t), p = Tr at the end of the segment, Tr σ̄ at a collision.
        sig = mi.Spectrum(mei.combined_extinction)
        tr = dr.exp(-sig * (dr.select(hit, mei.t, t_left) - mei.mint))
        pdf = dr.select(hit, tr * sig, tr)
        p = channel_of(pdf, channel)
        w = dr.select(loop, w * dr.select(p > 0, tr / p, 0.0), w)
        P = channel_mean(mi.Spectrum(mei.sigma_t) / dr.maximum(sig, 1e-30))
        real = hit & (pcg.next_float32() < P)
        null = hit & ~real
        w = dr.select(real, w / dr.maximum(P, 1e-30),
                      dr.select(null, w * mi.Spectrum(mei.sigma_n) / dr.maximum(1.0 - P, 1e-30), w))
        out = dr.select(real, mei, out)
        o = dr.select(null, mei.p, o)
        t_left = dr.select(null, t_left - mei.t, t_left)
        return o, t_left, w, scattered | real, out, pcg, null & (dr.max(w, axis=0) > 0)

    state = (mi.Point3f(ray.o), mi.Float(t_surface), dr.full(mi.Spectrum, 1.0, n),
             dr.zeros(mi.Bool, n), dr.zeros(mi.MediumInteraction3f, n), mi.PCG32(pcg),
             mi.Bool(active))
    # Literal loop state would bake the wavefront's size into the kernel (one compilation
    # per bounce, measured: ~0.2 s each); evaluated state keeps one kernel. (Inside a
    # symbolic loop, vcm's sub-paths, the state is symbolic already and cannot be evaluated.)
    if not dr.flag(dr.JitFlag.SymbolicScope):
        dr.make_opaque(*state)
    _, _, w, scattered, out, p2, _ = dr.while_loop(state, lambda *s: s[-1], body,
                                                  label="pmint delta tracking")
    pcg.state = p2.state   # (not its inc: common.keep_increments)
    return out, scattered, w


def phase_context() -> mi.PhaseFunctionContext:
    return mi.PhaseFunctionContext(None)


def spawn_from_medium(mei: mi.MediumInteraction3f, d) -> mi.Ray3f:
    """A ray from a medium collision (no surface: no offset)."""
    return mi.Ray3f(mei.p, d, dr.largest(mi.Float), mei.time, mei.wavelengths)


# ---------------------------------------------------------------------- walks

@dataclass
class MediumEvent:
    """Where a ray of a walk first scatters: at a medium collision (``scattered``) or at a
    surface that is not stepped over (``si``), with the weight of the way there."""
    si: mi.SurfaceInteraction3f
    mei: mi.MediumInteraction3f
    scattered: mi.Bool
    weight: mi.Spectrum
    medium: object        # mi.MediumPtr: the medium the event lies in (surface: the ray's side)


def walk_to_event(scene: mi.Scene, ray: mi.Ray3f, medium, pcg: mi.PCG32, channel, active,
                  media: SceneMedia, null: bool) -> MediumEvent:
    """Follow ``ray`` (travelling in ``medium``) to its first real medium collision or to the
    first surface it does not step over: null components are passed as in
    :func:`pmint.tracing.transport.intersect_past_null` (probability P = mean(T), weight
    T/P, or stop with weight 1/(1 - P)); a ``null`` BSDF (a medium's boundary) always.
    Each pass updates the medium. ``pcg``: the lanes' random streams (advanced)."""
    active = mi.Bool(active)
    n = dr.width(active) if dr.width(active) > 1 else dr.width(ray.o)
    w = dr.full(mi.Spectrum, 1.0, n)
    ray = mi.Ray3f(ray.o, ray.d, ray.maxt, ray.time, ray.wavelengths)
    medium = mi.MediumPtr(medium)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    mei = dr.zeros(mi.MediumInteraction3f, n)
    scattered = dr.zeros(mi.Bool, n)
    go = mi.Bool(active)
    for i in range(MEDIUM_MAX_PASSES + 1):
        si_i = scene.ray_intersect(ray, go)
        mei_i, sc, fw = free_flight(medium, ray, si_i.t, pcg, channel, go, media.heterogeneous)
        # (si.t is inf where the ray leaves the scene: in a medium that is certain extinction)
        w = dr.select(go, w * fw, w)
        si = dr.select(go, si_i, si)
        mei = dr.select(sc, mei_i, mei)
        scattered |= sc
        # Pass through null components (``null`` boundaries of media: T = 1, always passed).
        go, w, medium, ray = _null_pass(si_i, ray, medium, w, go & ~sc & si_i.is_valid(), pcg,
                                        null and i < MEDIUM_MAX_PASSES)
        dr.eval(si, mei, scattered, w, medium, ray, go, pcg.state)
        if not dr.any(go):
            break
    return MediumEvent(si, mei, scattered, w, medium)


def _null_pass(si, ray, medium, w, surf, pcg: mi.PCG32, null: bool):
    """At surfaces ``surf`` (hit by ``ray``), pass a null component with probability
    P = mean(T), weight T/P, or stop there with weight 1/(1 - P) (as
    tracing/transport.intersect_past_null; a ``null`` BSDF: P = 1). Returns (passing, w,
    medium, ray): the lanes that go on (weight > 0), in the medium behind the surface."""
    if not null:
        return dr.zeros(mi.Bool, dr.width(surf)), w, medium, ray
    bsdf = si.bsdf(ray)
    passing, w = null_step(bsdf, si, surf & has_null(bsdf.flags()), pcg.next_float32(), w)
    medium = dr.select(passing, after_surface(si, ray.d, medium), medium)
    ray = dr.select(passing, mi.Ray3f(offset_origin(si.p, si.n, ray.d), ray.d,
                                      dr.largest(mi.Float), ray.time, ray.wavelengths), ray)
    return passing & (dr.max(w, axis=0) > 0), w, medium, ray


def transmittance(scene: mi.Scene, origin, d, dist, medium, pcg: mi.PCG32, channel, active,
                  media: SceneMedia, null: bool):
    """Transmittance of the segment ``origin`` + t ``d``, t < ``dist`` (inf: to infinity),
    starting in ``medium``: media attenuate it (exact in homogeneous media, ratio tracking
    in heterogeneous ones), null components multiply their transmission and change the
    medium at boundaries, any other surface blocks it (volpath's next event estimation)."""
    active = mi.Bool(active)
    n = dr.width(active) if dr.width(active) > 1 else dr.width(origin)
    tr = dr.full(mi.Spectrum, 1.0, n)
    o = mi.Point3f(origin)
    left = mi.Float(dist)
    medium = mi.MediumPtr(medium)
    go = mi.Bool(active)
    for i in range(MEDIUM_MAX_PASSES + 1):
        ray = mi.Ray3f(o, d)
        ray.maxt = left
        si = scene.ray_intersect(ray, go)
        hit = go & si.is_valid()
        seg = dr.select(hit, si.t, left)
        tr = dr.select(go, tr * _segment_transmittance(medium, ray, seg, pcg, channel, go,
                                                       media.heterogeneous), tr)
        bsdf = si.bsdf(ray)
        passable = (hit & has_null(bsdf.flags()) & (i < MEDIUM_MAX_PASSES)) if null else \
            mi.Bool(False)
        T = bsdf.eval_null_transmission(si, passable)
        tr = dr.select(passable, tr * T, dr.select(hit, 0.0, tr))
        medium = dr.select(passable, after_surface(si, d, medium), medium)
        o2 = offset_origin(si.p, si.n, d)
        left = dr.select(passable, left - dr.norm(o2 - o), left)
        o = dr.select(passable, o2, o)
        go = passable & (left > 0) & (dr.max(tr, axis=0) > 0)
        dr.eval(tr, o, left, medium, go, pcg.state)
        if not dr.any(go):
            break
    return tr


def _segment_transmittance(medium, ray, t, pcg, channel, active, heterogeneous):
    active = mi.Bool(active) & (medium != None)   # noqa: E711
    r = mi.Ray3f(ray.o, ray.d)
    r.maxt = t
    exact = active & medium.is_homogeneous() if heterogeneous else active
    mei = medium.sample_interaction(r, pcg.next_float32(), channel, exact)
    mei.t = dr.full(mi.Float, dr.inf, dr.width(mei.t))
    tr, _ = medium.transmittance_eval_pdf(mei, _at_distance(t), exact)
    tr = dr.select(exact, mi.Spectrum(tr), 1.0)
    if heterogeneous:
        tr *= _ratio_tracking(medium, r, t, pcg, channel, active & ~exact)
    return tr


def _ratio_tracking(medium, ray, t, pcg, channel, active):
    """Ratio tracking (Novák et al. 2014): Tr = Π σ_n/σ̄ over collisions sampled with σ̄."""
    n = dr.width(active)

    def body(o, t_left, tr, pcg, loop):
        r = mi.Ray3f(o, ray.d)
        r.maxt = t_left
        mei = medium.sample_interaction(r, pcg.next_float32(), channel, loop)
        hit = loop & mei.is_valid()
        tr = dr.select(hit, tr * mi.Spectrum(mei.sigma_n) /
                       dr.maximum(mi.Spectrum(mei.combined_extinction), 1e-30), tr)
        o = dr.select(hit, mei.p, o)
        t_left = dr.select(hit, t_left - mei.t, t_left)
        return o, t_left, tr, pcg, hit & (dr.max(tr, axis=0) > 0)

    state = (mi.Point3f(ray.o), mi.Float(t), dr.full(mi.Spectrum, 1.0, n), mi.PCG32(pcg),
             mi.Bool(active))
    if not dr.flag(dr.JitFlag.SymbolicScope):
        dr.make_opaque(*state)   # (as in _delta_tracking)
    _, _, tr, p2, _ = dr.while_loop(state, lambda *s: s[-1], body, label="pmint ratio tracking")
    pcg.state = p2.state   # (not its inc: common.keep_increments)
    return dr.select(active, tr, 1.0)


def sample_emitter_medium(scene: mi.Scene, it: mi.Interaction3f, si: mi.SurfaceInteraction3f,
                          on_surface, medium, sample, pcg: mi.PCG32, channel, active,
                          media: SceneMedia, null: bool):
    """Emitter sampling from the interactions ``it`` in a media scene: (ds, weight ·
    transmittance). Lanes ``on_surface`` are at the surface ``si`` (the shadow ray starts off
    it, in the medium of the side it leaves into), the others at a medium point (the ray
    starts there, in ``medium``)."""
    ds, w = scene.sample_emitter_direction(it, sample, False, active)
    ok = mi.Bool(active) & (ds.pdf > 0)
    far = ~dr.isfinite(ds.dist) | (ds.dist >= 0.1 * dr.largest(mi.Float))
    on_surface = mi.Bool(on_surface)
    o = dr.select(on_surface, offset_origin(it.p, it.n, ds.d), it.p)
    med = dr.select(on_surface, after_surface(si, ds.d, medium), medium)
    to = ds.p - o
    dist = dr.norm(to)
    d = dr.select(far, ds.d, to / dr.maximum(dist, 1e-30))
    left = dr.select(far, dr.inf, dr.maximum(dist * (1.0 - 1e-5) - surface_offset(ds.p), 0.0))
    tr = transmittance(scene, o, d, left, med, pcg, channel, ok, media, null)
    return ds, dr.select(ok, w * tr, 0.0)


def march(scene: mi.Scene, ray: mi.Ray3f, medium, pcg: mi.PCG32, channel, active,
          media: SceneMedia, null: bool, on_segment=None):
    """Follow ``ray`` (travelling in ``medium``) to the first surface it does not step over,
    *without* sampling collisions: the estimate is taken along the ray instead (the beam
    radiance estimate of ``photonmapper``, integrators/photonmapper_media.py).

    Every medium segment calls ``on_segment(o, d, t, medium, weight, lanes)`` (``t`` its
    length, inf where the ray leaves the scene; ``weight`` the transmittance so far) before
    the segment's transmittance multiplies the weight (exact in homogeneous media, ratio
    tracking in heterogeneous ones). Null components are passed as in :func:`walk_to_event`.
    Returns (si, weight, medium): the surface reached (invalid: none), the weight of the
    way there, and the medium on the ray's side of it."""
    active = mi.Bool(active)
    n = dr.width(active) if dr.width(active) > 1 else dr.width(ray.o)
    w = dr.full(mi.Spectrum, 1.0, n)
    ray = mi.Ray3f(ray.o, ray.d, ray.maxt, ray.time, ray.wavelengths)
    medium = mi.MediumPtr(medium)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    go = mi.Bool(active)
    for i in range(MEDIUM_MAX_PASSES + 1):
        si_i = scene.ray_intersect(ray, go)
        in_medium = go & (medium != None)   # noqa: E711
        t = dr.select(si_i.is_valid(), si_i.t, dr.inf)
        if on_segment is not None:
            on_segment(ray.o, ray.d, t, medium, w, in_medium)
        tr = _segment_transmittance(medium, ray, t, pcg, channel, in_medium, media.heterogeneous)
        w = dr.select(in_medium, w * tr, w)
        si = dr.select(go, si_i, si)
        go, w, medium, ray = _null_pass(si_i, ray, medium, w, go & si_i.is_valid(), pcg,
                                        null and i < MEDIUM_MAX_PASSES)
        dr.eval(si, w, medium, ray, go, pcg.state)
        if not dr.any(go):
            break
    return si, w, medium
