"""Rays leaving surfaces, with offsets that stay small far from the origin.

Mitsuba's ``spawn_ray`` (and the rays of ``Emitter.sample_ray`` and of
``sample_emitter_direction``'s visibility test) moves the origin 1500 ε (1 + max|p|) off
the surface along the normal: 0.9 scene units at 1e4 from the origin. In a unit-sized room
that skips whatever lies within 0.9 of a vertex (a sphere resting on the floor no longer
shadows it, a refracted ray starts outside the glass sphere it entered, light photons start
mid-room) and changed what photon maps and camera paths see by 5-10 % (issue 16).

Here origins lie SPAWN_OFFSET (1 + max|p|) = 2^-18 (1 + max|p|) off the surface (vcm.py's
``_spawn`` uses the same distance): about 32 float32 spacings of the coordinates, so
intersections, whose positions err by a few spacings, do not find their own surface again;
0.04 units at 1e4. The origin moves along the ray itself for up to ALONG_RAY_MAX offsets (t0 = offset /
|cos θ| where cos θ >= 1/ALONG_RAY_MAX), the rest of the distance along the normal: a ray
shifted along the normal by 0.04 hits every surface 0.04 away from where it should, which
moved 3 % of the direct photons from the walls' lowest band to the floor of the far Cornell
box; a ray started on its own line hits the same points. Farther along the ray is unsafe on
concave surfaces: inside a sphere of radius 1 at 1e4, origins up to 8 offsets along grazing
rays lay beyond the chord's end, outside the sphere, and 2.5 % of the photons escaped.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

#: Ray origins lie SPAWN_OFFSET (1 + max|p|) off their surface ...
SPAWN_OFFSET = 2.0 ** -18
#: ... reached along the ray for up to this many offsets of travel.
ALONG_RAY_MAX = 2.0


def surface_offset(p):
    """The distance of a ray origin from its surface point ``p``."""
    return (1.0 + dr.max(dr.abs(p))) * SPAWN_OFFSET


def offset_origin(p, n, d):
    """An origin for a ray leaving the surface point ``p`` (normal ``n``) in the unit
    direction ``d``: SPAWN_OFFSET (1 + max|p|) off the surface on d's side, on the ray's own
    line where d is not grazing (module docstring)."""
    n = mi.Vector3f(n)
    off = surface_offset(p)
    cos = dr.dot(n, d)
    a = dr.abs(cos)
    t0 = dr.minimum(off / dr.maximum(a, 1e-30), ALONG_RAY_MAX * off)
    rest = dr.maximum(off - t0 * a, 0.0)
    return p + d * t0 + n * dr.select(cos >= 0, rest, -rest)


def spawn_ray(si: mi.SurfaceInteraction3f, d) -> mi.Ray3f:
    """A ray from ``si`` in the unit direction ``d``, its origin moved off the surface."""
    return mi.Ray3f(offset_origin(si.p, si.n, d), d, dr.largest(mi.Float), si.time,
                    si.wavelengths)


def shadow_ray(si: mi.SurfaceInteraction3f, ds: mi.DirectionSample3f) -> mi.Ray3f:
    """The visibility ray from ``si`` to the emitter sample ``ds``, ending its offset short of
    the sample (a light 0.01 below a ceiling must not be occluded by it); infinitely far
    samples (environment, directional light) keep their direction and an unbounded ray."""
    far = ~dr.isfinite(ds.dist) | (ds.dist >= 0.1 * dr.largest(mi.Float))
    ray = spawn_ray(si, ds.d)
    to = ds.p - ray.o   # from the moved origin: the ray ends at the sample, not beside it
    dist = dr.norm(to)
    ray.d = dr.select(far, ds.d, to / dr.maximum(dist, 1e-30))
    ray.maxt = dr.select(far, dr.largest(mi.Float),
                         dr.maximum(dist * (1.0 - 1e-5) - surface_offset(ds.p), 0.0))
    return ray


def sample_emitter_visible(scene: mi.Scene, si: mi.SurfaceInteraction3f, sample, active=True,
                           null: bool = False):
    """``scene.sample_emitter_direction`` with the visibility test of :func:`shadow_ray`
    instead of Mitsuba's (whose offsets skip occluders near either end far from the origin):
    (ds, emitter weight, zero where occluded). ``null`` (static: the scene has null BSDF
    components): the shadow ray sees through them, times their transmission
    (tracing/transport.py)."""
    ds, w = scene.sample_emitter_direction(si, sample, False, active)
    ok = mi.Bool(active) & (ds.pdf > 0)
    if null:
        from .transport import null_transmittance
        return ds, dr.select(ok, w * null_transmittance(scene, shadow_ray(si, ds), ok), 0.0)
    occluded = scene.ray_test(shadow_ray(si, ds), ok)
    return ds, dr.select(ok & ~occluded, w, 0.0)
