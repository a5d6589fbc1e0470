"""vcm / bdpt through participating media (issue 14, its connection part): medium vertices on
both sub-paths, transmittance on every connection, and the pdfs of medium vertices in the
MIS quantities.

Written for the inside of vcm's symbolic sub-path loops (tracing/media.py's walks are
wavefront loops with a kernel per surface pass): the null passes of one segment and the
surfaces a shadow ray steps over are nested symbolic loops, heterogeneous media's delta
and ratio tracking nested once more. A scene without media never calls this module: its
kernels are the ones it had.

**Sub-paths.** A segment from a vertex samples a free flight in the medium it travels in
(tracing/media.py's ``free_flight``: Mitsuba's ``sample_interaction``, one colour channel
per sub-path, delta tracking in heterogeneous media). A real collision is a medium vertex
(σ_s times the free-flight weight Tr/p, then the phase function in place of the BSDF);
otherwise the segment ends at the surface. Surfaces whose BSDF is only a ``null`` lobe
(the boundaries of media) are stepped over without a vertex, updating the medium
(volpath does the same and does not count them as bounces); every other surface is a
vertex as in vacuum (a dielectric boundary is a delta vertex; ``mask`` and
``thindielectric`` null lobes stay delta vertices, as in vcm without media).

**Connections** (next event estimation, light tracing to the camera, eye-to-light-vertex
connections) multiply the transmittance of their segment: exact in homogeneous media,
ratio tracking in heterogeneous ones, through pure ``null`` surfaces; any other surface
blocks them.

**MIS** (Křivánek et al. 2014, "Unifying points, beams, and paths in volumetric light
transport simulation": a vertex's pdf in volume measure). The area pdf of sampling
vertex x_i from x_(i-1) becomes

    p(x_i) = p_σ(x_(i-1) → x_i) · c_i · T̃(x_(i-1), x_i) / d²,
    c_i = |cos θ_i| at a surface, σ_t(x_i) at a medium vertex,

with T̃ the probability of flying the segment without a collision (at a surface reached
through a medium: T̃ alone; at a medium vertex σ_t T̃, the free-flight density). In the
recursion of Georgiev's report (eq. 34-36; vcm.py) T̃ cancels in dVC and dVM, whose
factors are ratios of a segment's reverse and forward pdfs (both hold the same T̃), and
stays in dVCM: at a hit dVCM ← dVCM d² / (c_i T̃), dVC ← dVC / c_i, dVM ← dVM / c_i, and
the cosine of the outgoing direction in the scattering update becomes c_i. The techniques
that reach a vertex without flying the segment (next event estimation's light point, the
camera connection's lens point, a connection) carry no T̃; those that would fly it do: the
weights of next event estimation, light tracing and connections multiply the other
techniques' pdfs by the connection segment's T̃.

Any positive function of the path that both directions compute alike keeps the weights a
partition of unity, so the estimator unbiased. T̃ here is exp(-Σ σ̄ ℓ) over the segment's
pieces in media, σ̄ the channel mean of each medium's majorant (σ_t itself in a
homogeneous medium: the free-flight pdf there; in a heterogeneous one a bound, deterministic
where the true T is only estimated), and c = the channel mean of σ_t; both in scene units
and clamped (TR_MIN, SIGMA_RANGE) so that the power heuristic's squares of dVCM stay
finite in float32 in thick media (σ_t 1e3 across a box: T̃ = e^-2000).
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..tracing.media import (MEDIUM_MAX_PASSES, after_surface, free_flight, phase_context,
                             _segment_transmittance)
from ..tracing.rays import offset_origin
from ..util import channel_mean

#: Lower bound of a segment's T̃ and range of a medium vertex's c = σ_t (scene units) in the
#: MIS quantities (module docstring): (1e-6)^-2 and 1e6^2 keep dVCM's squares below 1e30.
TR_MIN = 1e-6
SIGMA_RANGE = (1e-6, 1e6)
#: Medium vertices merge only within this many scene radii of the scene's centre (vcm's
#: ball grid could not span sub-paths that collide ~1e4 radii away in haze; the MIS weights
#: still count merging there: a bias of the order of the light scattered back from beyond
#: 1e3 radii, which transmittance and 1/d² make negligible).
MERGE_REACH = 1e3
#: In a media scene, bit 30 of a light vertex's ``depth`` field: a medium vertex.
VOL_BIT = 0x40000000
#: BSDF lobes other than null: a surface with none of them only bounds a medium.
_LOBES = int(mi.BSDFFlags.Reflection) | int(mi.BSDFFlags.DiffuseTransmission) | \
    int(mi.BSDFFlags.GlossyTransmission) | int(mi.BSDFFlags.DeltaTransmission)


def pure_null(bsdf) -> mi.Bool:
    """Per lane: the BSDF has a null lobe and no other (a medium's boundary)."""
    flags = mi.UInt32(bsdf.flags())
    return mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null) & ((flags & _LOBES) == 0)


def tr_mis(tau) -> mi.Float:
    """T̃ = exp(-τ) of a segment of optical depth τ (majorants), at least TR_MIN."""
    return dr.maximum(dr.exp(-tau), TR_MIN)


def sigma_mis(mei: mi.MediumInteraction3f, unit) -> mi.Float:
    """c of a medium vertex: the channel mean of σ_t, in scene units, clamped."""
    return dr.clip(channel_mean(mi.Spectrum(mei.sigma_t)) * unit, *SIGMA_RANGE)


def _majorant_depth(medium, mei, length, active) -> mi.Float:
    """σ̄ ℓ of a piece of length ``length`` in ``medium`` (0 outside media)."""
    sig = channel_mean(mi.Spectrum(medium.get_majorant(mei, active)))
    return dr.select(active, sig * length, 0.0)


@dataclass
class Segment:
    """Where a sub-path's ray first scatters (:func:`walk`)."""
    si: mi.SurfaceInteraction3f     # the last surface hit (the vertex where ~vol)
    mei: mi.MediumInteraction3f     # the collision (where vol)
    vol: mi.Bool                    # a medium vertex
    weight: mi.Spectrum             # Tr/p of the flight (σ_s not included)
    medium: object                  # the medium the event lies in (surface: the ray's side)
    tau: mi.Float                   # Σ σ̄ ℓ (T̃ = exp(-tau))
    ray: mi.Ray3f                   # the ray of the last piece (what si.bsdf and emitters read)


def scattering(seg: Segment) -> mi.Spectrum:
    """σ_s at the segment's medium vertex (1 where it ends at a surface): with the flight's
    weight Tr/p, a real collision's scattered share."""
    return dr.select(seg.vol, mi.Spectrum(seg.mei.sigma_s), 1.0)


def walk(scene, ray, medium, pcg, channel, active, heterogeneous: bool) -> Segment:
    """Follow ``ray`` (in ``medium``) to its first real collision or to the first surface
    that is not a pure null boundary (stepped over: medium updated, no vertex); a nested
    symbolic loop over the boundaries."""
    active = mi.Bool(active)

    def body(ray, medium, go, w, tau, si, mei, vol, k, pcg):
        si_k = scene.ray_intersect(ray, go)
        in_med = go & (medium != None)   # noqa: E711 (pointer test)
        mei_k, sc, fw = free_flight(medium, ray, si_k.t, pcg, channel, go, heterogeneous)
        end = dr.select(sc, mei_k.p, si_k.p)
        length = dr.select(sc | si_k.is_valid(), dr.norm(end - ray.o), 0.0)
        tau = tau + _majorant_depth(medium, mei_k, length, in_med)
        w = dr.select(go, w * fw, w)
        si = dr.select(go, si_k, si)
        mei = dr.select(sc, mei_k, mei)
        vol = vol | sc
        passing = go & ~sc & si_k.is_valid() & (k < MEDIUM_MAX_PASSES)
        passing &= pure_null(si_k.bsdf(ray)) & (dr.max(w, axis=0) > 0)
        medium = dr.select(passing, after_surface(si_k, ray.d, medium), medium)
        ray = dr.select(passing, mi.Ray3f(offset_origin(si_k.p, si_k.n, ray.d), ray.d,
                                          dr.largest(mi.Float), ray.time, ray.wavelengths), ray)
        return ray, medium, passing, w, tau, si, mei, vol, k + 1, pcg

    n = dr.width(active)
    state = (mi.Ray3f(ray), mi.MediumPtr(medium), mi.Bool(active),
             dr.full(mi.Spectrum, 1.0, n), dr.zeros(mi.Float, n),
             dr.zeros(mi.SurfaceInteraction3f, n), dr.zeros(mi.MediumInteraction3f, n),
             dr.zeros(mi.Bool, n), dr.zeros(mi.UInt32, n), mi.PCG32(pcg))
    ray, medium, _, w, tau, si, mei, vol, _, p2 = dr.while_loop(
        state, lambda *s: s[2], body, label="pmint.vcm.segment")
    pcg.state = p2.state   # (not its inc: common.keep_increments)
    return Segment(si, mei, active & vol, w, medium, tau, ray)


def shadow(scene, o, d, dist, medium, pcg, channel, active, heterogeneous: bool):
    """(Tr, τ) of the segment ``o`` + t ``d``, t < ``dist`` (inf: to infinity), starting in
    ``medium``: Tr the transmittance (exact in homogeneous media, ratio tracking in
    heterogeneous ones; 0 where a surface other than a pure null boundary blocks it), τ its
    optical depth by the majorants (MIS). A nested symbolic loop over the boundaries."""
    active = mi.Bool(active)

    def body(o, left, tr, tau, medium, go, k, pcg):
        ray = mi.Ray3f(o, d)
        ray.maxt = left
        si = scene.ray_intersect(ray, go)
        hit = go & si.is_valid()
        seg = dr.select(hit, si.t, left)
        in_med = go & (medium != None)   # noqa: E711
        tr = dr.select(go, tr * _segment_transmittance(medium, ray, seg, pcg, channel, go,
                                                       heterogeneous), tr)
        mei = dr.zeros(mi.MediumInteraction3f)
        tau = tau + _majorant_depth(medium, mei, seg, in_med & dr.isfinite(seg))
        passable = hit & pure_null(si.bsdf(ray)) & (k < MEDIUM_MAX_PASSES)
        tr = dr.select(hit & ~passable, 0.0, tr)
        medium = dr.select(passable, after_surface(si, d, medium), medium)
        o2 = offset_origin(si.p, si.n, d)
        left = dr.select(passable, left - dr.norm(o2 - o), left)
        o = dr.select(passable, o2, o)
        go = passable & (left > 0) & (dr.max(tr, axis=0) > 0)
        return o, left, tr, tau, medium, go, k + 1, pcg

    n = dr.width(active)
    state = (mi.Point3f(o), mi.Float(dist), dr.full(mi.Spectrum, 1.0, n), dr.zeros(mi.Float, n),
             mi.MediumPtr(medium), mi.Bool(active), dr.zeros(mi.UInt32, n), mi.PCG32(pcg))
    _, _, tr, tau, _, _, _, p2 = dr.while_loop(state, lambda *s: s[5], body,
                                               label="pmint.vcm.shadow")
    pcg.state = p2.state   # (not its inc: common.keep_increments)
    return dr.select(active, tr, 0.0), tau


def bsdf_queries(bsdf, ctx, si, dirs, sample=None):
    """Several BSDF queries at one surface vertex in ONE call of its BSDF.

    ``dirs``: (world direction d, active, reverse active) triples; for each, (f |cos θ|,
    pdf, reverse pdf) of scattering into d, the reverse pdf (of sampling the direction
    back to the previous vertex when arriving from d) zero where its mask is off.
    ``sample``: (u1, u2, active): BSDF sampling with its reverse pdf, (BSDFSample3f,
    weight, reverse pdf); for a delta lobe the reverse pdf is the forward one.

    Each BSDF method called on a pointer array compiles to an indirect call of its own;
    one ``dr.dispatch`` whose body makes all of a vertex's calls on the one instance is
    one such call. Measured (llvm_ad_rgb, 2 cores): six BSDF queries on 262 K
    lanes of the glass/chrome box took 1.9 ms as six calls, 0.65 ms as one dispatch; a
    bdpt iteration 3-6 % less (bench/bench_speed.py --baseline)."""
    wos = tuple(si.to_local(d) for d, _, _ in dirs)
    masks = tuple(m for _, m, _ in dirs)
    revs = tuple(r for _, _, r in dirs)

    def body(self, si, wos, masks, revs, s_args):
        out = []
        for wo, m, rv in zip(wos, masks, revs):
            f, pdf = self.eval_pdf(ctx, si, wo, m)
            si_r = mi.SurfaceInteraction3f(si)
            si_r.wi = wo
            out.append((f, pdf, self.pdf(ctx, si_r, si.wi, rv)))
        if not s_args:
            return tuple(out), ()
        u1, u2, m = s_args
        bs, w = self.sample(ctx, si, u1, u2, m)
        delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        si_r = mi.SurfaceInteraction3f(si)
        si_r.wi = bs.wo
        rev = dr.select(delta, bs.pdf, self.pdf(ctx, si_r, si.wi, m & ~delta))
        return tuple(out), (bs, w, rev)

    return dr.dispatch(bsdf, body, si, wos, masks, revs, tuple(sample or ()))


class Vertex:
    """A sub-path vertex: on a surface (``si``, ``bsdf``) or, in media scenes, at a medium
    collision (lanes ``vol``: ``mei``, its phase function). What the techniques ask of a
    vertex, written once for both kinds; without media (``vol`` None) exactly the surface
    operations of vcm in vacuum."""

    def __init__(self, si, bsdf, vol=None, mei=None, medium=None, sig=None):
        self.si, self.bsdf, self.vol, self.mei, self.medium, self.sig = \
            si, bsdf, vol, mei, medium, sig
        self.media = vol is not None
        self.p = dr.select(vol, mei.p, si.p) if self.media else si.p
        self.phase = mei.medium.phase_function() if self.media else None

    def _surf(self, active):
        return active & ~self.vol if self.media else active

    def c(self, d):
        """|cos θ| of the direction ``d`` at a surface, σ_t (scene units) in a medium."""
        cos = dr.abs(dr.dot(self.si.n, d))
        return dr.select(self.vol, self.sig, cos) if self.media else cos

    def eval(self, ctx, d, active):
        """f of scattering into the world direction ``d`` (BSDF times |cos θ|, or phase).
        vcm.py now asks :meth:`queries`; this stays for the vcm.py of earlier commits,
        which ``bench/bench_speed.py --baseline`` loads beside this module."""
        f = self.bsdf.eval(ctx, self.si, self.si.to_local(d), self._surf(active))
        if self.media:
            fv, _ = self.phase.eval_pdf(phase_context(), self.mei, d, active & self.vol)
            f = dr.select(self.vol, fv, f)
        return f

    def eval_pdf(self, ctx, d, active):
        """(f, pdf) of scattering into the world direction ``d``: BSDF (times |cos θ|) or
        phase function (solid angle)."""
        f, pdf = self.bsdf.eval_pdf(ctx, self.si, self.si.to_local(d), self._surf(active))
        if self.media:
            fv, pv = self.phase.eval_pdf(phase_context(), self.mei, d, active & self.vol)
            f, pdf = dr.select(self.vol, fv, f), dr.select(self.vol, pv, pdf)
        return f, pdf

    def pdf_rev(self, ctx, d, active):
        """The pdf of sampling the direction back to the previous vertex when arriving from
        the world direction ``d`` (the reverse pdf of the MIS quantities)."""
        si_r = mi.SurfaceInteraction3f(self.si)
        si_r.wi = self.si.to_local(d)
        pdf = self.bsdf.pdf(ctx, si_r, self.si.wi, self._surf(active))
        if self.media:
            pdf = dr.select(self.vol, self.phase_rev(d, active & self.vol), pdf)
        return pdf

    def queries(self, ctx, dirs, sample=None):
        """``dirs``' (f, pdf, reverse pdf) (:func:`bsdf_queries`'s triples) and, with
        ``sample`` = (u1, u2, active), a scattering sample as :meth:`sample` returns it;
        without media in one BSDF call, with media one call per query (a medium
        vertex's phase function too)."""
        if self.media:
            res = []
            for d, m, rv in dirs:
                f, pdf = self.eval_pdf(ctx, d, m)
                res.append((f, pdf, self.pdf_rev(ctx, d, rv)))
            return res, (self.sample(ctx, *sample) if sample else None)
        res, s = bsdf_queries(self.bsdf, ctx, self.si, dirs, sample)
        if not sample:
            return list(res), None
        bs, w, rev = s
        return list(res), (self.si.to_world(bs.wo), w, bs.pdf, rev,
                           mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta))

    def phase_rev(self, d, active):
        mei_r = mi.MediumInteraction3f(self.mei)
        mei_r.wi = d
        _, pv = self.phase.eval_pdf(phase_context(), mei_r, self.mei.wi, active)
        return pv

    def sample(self, ctx, u1, u2, active):
        """(world direction, weight, pdf, reverse pdf, delta) of BSDF or phase sampling."""
        si = self.si
        bs, w = self.bsdf.sample(ctx, si, u1, u2, self._surf(active))
        is_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        wo = si.to_world(bs.wo)
        si_rev = mi.SurfaceInteraction3f(si)
        si_rev.wi = bs.wo
        pdf_rev = dr.select(is_delta, bs.pdf,
                            self.bsdf.pdf(ctx, si_rev, si.wi, self._surf(active) & ~is_delta))
        pdf = bs.pdf
        if self.media:
            vol = active & self.vol
            wo_v, w_v, pdf_v = self.phase.sample(phase_context(), self.mei, u1, u2, vol)
            pdf_rev = dr.select(self.vol, self.phase_rev(wo_v, vol), pdf_rev)
            wo, w = dr.select(self.vol, wo_v, wo), dr.select(self.vol, w_v, w)
            pdf = dr.select(self.vol, pdf_v, pdf)
            is_delta &= ~self.vol
        return wo, w, pdf, pdf_rev, is_delta

    def origin(self, d):
        """Where a ray leaving the vertex in direction ``d`` starts: off the surface on d's
        side (vcm.py's spawn offset), at a medium vertex itself."""
        return self.spawn(d).o

    def spawn(self, d) -> mi.Ray3f:
        from .vcm import _spawn
        ray = _spawn(self.si, d)
        if self.media:
            ray.o = dr.select(self.vol, self.mei.p, ray.o)
        return ray

    def medium_towards(self, d):
        """The medium a ray leaving the vertex in direction ``d`` travels in."""
        return dr.select(self.vol, self.medium, after_surface(self.si, d, self.medium))

    def interaction(self) -> mi.Interaction3f:
        """The vertex as the reference point of emitter and sensor sampling."""
        it = dr.zeros(mi.Interaction3f)
        it.p, it.time, it.wavelengths = self.p, self.si.time, self.si.wavelengths
        it.t = dr.select(self.vol, self.mei.t, self.si.t)
        it.n = dr.select(self.vol, mi.Normal3f(0.0), self.si.n)
        return it


def light_vertex(si, rec, depth) -> Vertex:
    """A stored light vertex (vcm.LightVertices) as a Vertex: its record's ``medium`` and
    ``sig`` fields and the VOL_BIT of ``depth`` say where it is a medium vertex."""
    vol = (depth & VOL_BIT) != 0
    mei = dr.zeros(mi.MediumInteraction3f)
    mei.p = si.p
    mei.wi = si.to_world(si.wi)
    mei.sh_frame = mi.Frame3f(mei.wi)
    mei.medium = rec["medium"]
    mei.time, mei.wavelengths = si.time, si.wavelengths
    return Vertex(si, rec["bsdf"], vol, mei, rec["medium"], rec["sig"])
