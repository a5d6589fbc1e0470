"""Which surface lobes a scene's transport must handle beyond reflection (issue 13).

The density estimators, the photon tracer and the camera walks were written for surfaces
that reflect or scatter through delta lobes. Two kinds of lobes need more:

* glossy or diffuse *transmission* (``roughdielectric``, ``principled`` with ``spec_trans``,
  ``principledthin``, ``difftrans``): a density estimate must count the photons that arrive
  from the other side of the surface than the viewer, with the BSDF evaluated for that pair
  of directions (``estimators.photon_term``), and a final-gather hit cannot use the
  irradiance cache (ρ/π · E holds for diffuse reflection only);
* *null* components (``mask``, ``thindielectric``, ``null``): a pass through them is not a
  scattering vertex.

The checks are static, from the scene's BSDF flags (per component, so wrappers such as
``twosided`` or ``blendbsdf`` holding such a BSDF count): a scene without these lobes
compiles the same kernels as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..scene_info import scene_shapes
from ..util import channel_mean

#: Non-delta transmission lobes.
SMOOTH_TRANSMISSION = int(mi.BSDFFlags.GlossyTransmission) | int(mi.BSDFFlags.DiffuseTransmission)


#: Every lobe bit of BSDFFlags (not the side and property flags).
LOBE_BITS = int(mi.BSDFFlags.All)
#: BSDF plugins whose value is one constant over the viewer's hemisphere (Lambertian), and
#: the wrappers that stay Lambertian when everything they hold is.
LAMBERTIAN = ("SmoothDiffuse",)
LAMBERTIAN_WRAPPERS = ("TwoSidedBRDF", "BlendBSDF")


@dataclass(frozen=True)
class SceneLobes:
    smooth_transmission: bool   # some BSDF has a glossy or diffuse transmission lobe
    null: bool                  # some BSDF has a null (pass-through) component
    #: every BSDF whose only lobe is diffuse reflection is Lambertian (:func:`diffuse_only`
    #: then says per lane that f_r does not depend on the directions: photon sums take it
    #: out of the sum, estimators.photon_term)
    lambertian: bool = False
    #: every BSDF with a non-delta lobe is Lambertian (the others are delta-only: glass,
    #: mirrors): photon sums then need no BSDF evaluation per photon at all
    smooth_lambertian: bool = False


def diffuse_only(flags) -> mi.Bool:
    """Per lane: the BSDF (its ``flags()``) has diffuse reflection as its only lobe."""
    return (mi.UInt32(flags) & LOBE_BITS) == int(mi.BSDFFlags.DiffuseReflection)


def _lambertian(bsdf) -> bool:
    name = bsdf.class_name()
    if name in LAMBERTIAN:
        return True
    if name not in LAMBERTIAN_WRAPPERS:
        return False
    inner = [n for n in mi.traverse(bsdf).hierarchy if isinstance(n, mi.BSDF) and n is not bsdf]
    return bool(inner) and all(n.class_name() in LAMBERTIAN + LAMBERTIAN_WRAPPERS for n in inner)


def scene_lobes(scene: mi.Scene) -> SceneLobes:
    """The lobes of every BSDF the scene renders (instances' shape groups included)."""
    trans = null = False
    lambertian = smooth_lambertian = True
    for shape, _, _ in scene_shapes(scene):
        bsdf = shape.bsdf()
        if bsdf is None:
            continue
        for c in range(bsdf.component_count()):
            f = int(bsdf.flags(c))
            trans |= bool(f & SMOOTH_TRANSMISSION)
            null |= bool(f & int(mi.BSDFFlags.Null))
        lobes = int(bsdf.flags()) & LOBE_BITS
        if lobes == int(mi.BSDFFlags.DiffuseReflection):
            lambertian &= _lambertian(bsdf)
        elif lobes & int(mi.BSDFFlags.Smooth):
            smooth_lambertian = False     # a non-delta lobe that is not Lambertian diffuse
    return SceneLobes(trans, null, lambertian, lambertian and smooth_lambertian)


def has_smooth_transmission(flags) -> mi.Bool:
    """Per lane: the BSDF (its ``flags()``) has a glossy or diffuse transmission lobe."""
    return mi.has_flag(flags, mi.BSDFFlags.GlossyTransmission) | \
        mi.has_flag(flags, mi.BSDFFlags.DiffuseTransmission)


# ---------------------------------------------------------------------- null passes
# A null component lets light through unchanged in direction with the weight
# T = bsdf.eval_null_transmission(si) (``mask``: 1 - opacity; ``thindielectric``: 1 - R;
# ``null``: 1). A pass through it is not a scattering vertex: the walks below step over it
# inside one ray segment, so it counts no bounce (volpath's convention; Mitsuba's ``path``
# counts it, which changes nothing at max_depth -1, the references of tests/test_lobes.py),
# and a photon that crossed one before its first scattering is still direct light.
#
# Camera and gather rays pass with probability P = mean(T) (weight T / P) or stop there
# (weight 1 / (1 - P)), and a stopped vertex is shaded with its other lobes only. Shadow
# rays multiply T deterministically (volpath's next event estimation; Mitsuba's ``path``
# stops them at null surfaces and finds that light by BSDF sampling alone). Photons sample
# the whole BSDF (Mitsuba chooses the null component with probability T): photons are
# stored at the surface either way, and :func:`is_null_pass` tells the tracer not to count
# the pass as a bounce.

#: Null surfaces one ray segment steps over at most (beyond: the ray stops at the next one).
NULL_MAX_PASSES = 16

_NULL = int(mi.BSDFFlags.Null)
_DELTA_SCATTER = int(mi.BSDFFlags.DeltaReflection) | int(mi.BSDFFlags.DeltaTransmission)


def has_null(flags) -> mi.Bool:
    """Per lane: the BSDF (its ``flags()``) has a null component."""
    return mi.has_flag(flags, mi.BSDFFlags.Null)


def has_delta_scatter(flags) -> mi.Bool:
    """Per lane: the BSDF has a delta reflection or refraction lobe (``BSDFFlags.Delta``
    without ``Null``: what a walk follows once null passes are stepped over)."""
    return (mi.UInt32(flags) & _DELTA_SCATTER) != 0


def is_null_pass(bs: mi.BSDFSample3f) -> mi.Bool:
    """The BSDF sample went through a null component (not a scattering event)."""
    return mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)


def _null_probability(bsdf, si, active):
    T = bsdf.eval_null_transmission(si, active)
    P = dr.clip(channel_mean(T), 0.0, 1.0)
    return T, dr.select(active, P, 0.0)


def null_step(bsdf, si, at_null, u, w):
    """At surfaces ``at_null`` (with a null component): pass it with probability
    P = mean(T), weight T/P, or stop there with weight 1/(1 - P). Returns (passing, w).
    ``u``: one uniform number per lane. Shared by every walk that steps over null
    components (:func:`intersect_past_null`, tracing/media.py)."""
    T, P = _null_probability(bsdf, si, at_null)
    passing = at_null & (u < P)
    w = dr.select(passing, w * T / dr.maximum(P, 1e-30),
                  dr.select(at_null, w / dr.maximum(1.0 - P, 1e-30), w))
    return passing, w


def intersect_past_null(scene: mi.Scene, ray: mi.Ray3f, rng, active=True):
    """(si, weight): the first surface along ``ray`` at which the ray does not pass through a
    null component (see above), and the weight of the passes (T/P each, 1/(1-P) where the
    ray stopped at a null-component surface). ``rng``: next_1d per lane (common.RNG)."""
    from .rays import spawn_ray   # rays.py imports this module
    ray = mi.Ray3f(ray.o, ray.d, ray.maxt, ray.time, ray.wavelengths)   # (camera rays: differentials)
    si = scene.ray_intersect(ray, active)
    n = dr.width(si.p)
    w = dr.full(mi.Spectrum, 1.0, n)
    check = mi.Bool(active) & si.is_valid()
    dr.eval(si, w, check)
    for _ in range(NULL_MAX_PASSES):
        bsdf = si.bsdf(ray)
        go, w = null_step(bsdf, si, check & has_null(bsdf.flags()), rng.next_1d(), w)
        ray = dr.select(go, spawn_ray(si, ray.d), ray)
        si = dr.select(go, scene.ray_intersect(ray, go), si)
        check = go & si.is_valid()
        dr.eval(si, w, check, ray, rng.pcg.state)
        if not dr.any(go):
            break
    return si, w


def intersect(scene: mi.Scene, ray: mi.Ray3f, rng, active, null: bool, beta):
    """(si, beta): ``scene.ray_intersect`` where the scene has no null components (``null``
    static, from :func:`scene_lobes`: the kernels stay as they were), else
    :func:`intersect_past_null` with its weight multiplied into the throughput ``beta``."""
    if not null:
        return scene.ray_intersect(ray, active), beta
    si, w = intersect_past_null(scene, ray, rng, active)
    return si, beta * w


def sample_lobes(bsdf, ctx: mi.BSDFContext, si, sample1, sample2, active, null: bool):
    """``bsdf.sample`` restricted to ``ctx.type_mask`` without the null component: at a
    surface where a ray stopped (:func:`intersect_past_null`), only its other lobes remain.

    ``null`` (static: the scene has null components): at BSDFs with one, the whole BSDF is
    sampled conditioned on not choosing the null component. Mitsuba's null-component BSDFs
    (``mask``, ``thindielectric``) choose it with probability P = mean(T) when
    ``sample1 >= 1 - P``, so ``sample1 · (1 - P)`` gives the conditional choice: weight
    times 1 - P, pdf over 1 - P (then it matches ``bsdf.pdf`` of the other lobes, as the
    MIS weights of emitter sampling need). A restricted context cannot do it: Mitsuba 3's
    ``mask`` samples its null component with weight 1 from a context that excludes it.
    Outcomes outside the mask (or still null) are zero.
    """
    if not null:
        return bsdf.sample(ctx, si, sample1, sample2, active)
    with_null = mi.Bool(active) & has_null(bsdf.flags())
    bs, w = bsdf.sample(ctx, si, sample1, sample2, mi.Bool(active) & ~with_null)
    _, P = _null_probability(bsdf, si, with_null)
    q = 1.0 - P
    bs_f, w_f = bsdf.sample(mi.BSDFContext(ctx.mode), si, sample1 * q, sample2, with_null)
    keep = with_null & (q > 0) & \
        ((mi.UInt32(bs_f.sampled_type) & (int(ctx.type_mask) & ~_NULL)) != 0)
    bs_f.pdf = dr.select(keep, bs_f.pdf / dr.maximum(q, 1e-30), 0.0)
    return dr.select(with_null, bs_f, bs), dr.select(keep, w_f * q,
                                                     dr.select(with_null, 0.0, w))


def null_transmittance(scene: mi.Scene, ray: mi.Ray3f, active=True):
    """Visibility along a shadow ray that sees through null components: the product of
    their T up to ``ray.maxt``, zero where an other surface blocks it (volpath's
    next event estimation)."""
    from .rays import offset_origin
    active = mi.Bool(active)
    n = dr.width(ray.o) if dr.width(ray.o) > 1 else dr.width(active)
    tr = dr.full(mi.Spectrum, 1.0, n)
    ray = mi.Ray3f(ray.o, ray.d, ray.maxt, ray.time, ray.wavelengths)
    for i in range(NULL_MAX_PASSES + 1):
        si = scene.ray_intersect(ray, active)
        hit = active & si.is_valid()
        bsdf = si.bsdf(ray)
        null = hit & has_null(bsdf.flags()) if i < NULL_MAX_PASSES else mi.Bool(False)
        T = bsdf.eval_null_transmission(si, null)
        tr = dr.select(null, tr * T, dr.select(hit, 0.0, tr))
        o = offset_origin(si.p, si.n, ray.d)
        ray.maxt = dr.select(null, ray.maxt - dr.norm(o - ray.o), ray.maxt)
        ray.o = dr.select(null, o, ray.o)
        active = null & (ray.maxt > 0) & (dr.max(tr, axis=0) > 0)
        dr.eval(tr, ray, active)
        if not dr.any(active):
            break
    return tr
