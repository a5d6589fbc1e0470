"""Analytic single scattering: a point light in an infinite homogeneous medium, no surfaces.

A helper module for media tests (not a test file). The configuration: an infinite
homogeneous medium (scattering coefficient sigma_s, extinction sigma_t, isotropic phase
function 1/(4 pi)) that holds a point light of intensity I at position l and a pinhole
camera; no shapes. At max_depth 2 (Mitsuba's meaning: camera -> one scattering in the
medium -> the light) the radiance along a camera ray o + t d (o on the near plane) is

    L = int_0^{t_max} exp(-sigma_t t) sigma_s / (4 pi) I exp(-sigma_t r(t)) / r(t)^2 dt,
    r(t) = |o + t d - l|.

``single_scatter_image`` returns it averaged over each pixel's square (box filter:
k x k sub-pixel rays at the centres of a k x k grid, the midpoint rule), as an H x W x 3
numpy array in Mitsuba's image layout; ``single_scatter_scene`` builds the same
configuration as a ``mi.load_dict`` scene so that any integrator can render it.

The integral. With p = (l - o).d (the ray parameter of the closest approach) and b the
distance of the light from the ray's line, substitute t = p + b tan(theta) (the
equiangular substitution, dt / r^2 = dtheta / b, which removes the 1/r^2 peak) and then
u = tan(theta) + sec(theta) = (t - p + r) / b (dtheta = 2 du / (1 + u^2), t + r = p + b u):

    L = sigma_s I / (2 pi b) exp(-sigma_t p) int_{u(0)}^{u(t_max)} exp(-a u) / (1 + u^2) du,
    a = sigma_t b.

``method="quad"`` integrates the bounded, smooth theta form numerically
(``scipy.integrate.quad`` per ray, split at the closest approach); ``method="closed"``
(default, vectorised) uses the closed form of the u integral,
1 / (1 + u^2) = Im(1 / (u - i)) and int_{u0}^inf exp(-a u) / (u - c) du =
exp(-a c) E1(a (u0 - c)) (Re(u0 - c) > 0, so the principal branch of the complex
exponential integral ``scipy.special.exp1`` applies). The two agree to ~1e-12
(``tests/test_media_analytic.py`` checks it, and checks both against plain quadrature in t).

Camera conventions (Mitsuba 3 ``perspective``, checked against ``sensor.sample_ray`` in
the test): ``look_at(origin, target, up)`` gives the camera frame z = normalize(target -
origin), x = normalize(cross(up, z)), y = cross(z, x); film position (u, v) in [0, 1]^2
(u to the right, v down; pixel (row j, column i) covers u in [i, i+1] / W, v in
[j, j+1] / H) looks along the local direction ((1 - 2u) tan_x, (1 - 2v) tan_y, 1), so
the image's right is the camera's -x. ``fov`` is the full angle along ``fov_axis`` ("x"
by default; "y", "smaller", "larger"); tan_y = tan_x H / W. A camera ray starts at the
near clip plane, t_near = near_clip / cos(angle to the axis), and ends at the far clip
plane, t_far = far_clip / cos; volpath attenuates it from its start, so the medium
between the pinhole and the near plane is not there (``single_scatter_image`` integrates
from the near plane: exp(sigma_t t_near), +0.33 % at sigma_t 3 and near_clip 1e-3).

volpath's shadow rays: its next-event estimation attenuates over ds.dist (1 -
ShadowEpsilon), ShadowEpsilon = 8.9e-4 for float32, so it renders exp(sigma_t r 8.9e-4)
times the exact value (+0.33 % at sigma_t r ~ 4). ``shadow_epsilon=MITSUBA_SHADOW_EPSILON``
computes that (to second order in it); the default 0 is the exact answer.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["camera_rays", "single_scatter_radiance", "single_scatter_image",
           "single_scatter_scene", "MITSUBA_SHADOW_EPSILON"]


def _frame(origin, target, up):
    o = np.asarray(origin, float)
    z = np.asarray(target, float) - o
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return o, x, y, z


def _tangents(fov, width, height, fov_axis):
    aspect = width / height
    axis = fov_axis
    if axis == "smaller":
        axis = "x" if aspect <= 1 else "y"
    elif axis == "larger":
        axis = "x" if aspect > 1 else "y"
    t = math.tan(math.radians(fov) / 2)
    if axis == "x":
        return t, t / aspect
    if axis == "y":
        return t * aspect, t
    raise ValueError(f"fov_axis must be x, y, smaller or larger, got {fov_axis!r}")


def camera_rays(origin, target, up, fov, res, fov_axis="x", subpixels=8,
                near_clip=1e-3, far_clip=1e4):
    """Sub-pixel camera rays of a Mitsuba ``perspective`` sensor.

    res: an int (square) or (width, height). Returns (o, d, t_near, t_far): o the camera
    origin (3,), d unit directions (H, W, k*k, 3) through the centres of a k x k grid in
    each pixel (k = subpixels), t_near and t_far (H, W, k*k) the ray parameter range
    between the clip planes."""
    w, h = (res, res) if np.isscalar(res) else (int(res[0]), int(res[1]))
    k = int(subpixels)
    tan_x, tan_y = _tangents(fov, w, h, fov_axis)
    o, ex, ey, ez = _frame(origin, target, up)
    s = (np.arange(k) + 0.5) / k
    u = (np.arange(w)[:, None] + s[None, :]).reshape(-1) / w          # (w k,)
    v = (np.arange(h)[:, None] + s[None, :]).reshape(-1) / h          # (h k,)
    lx = (1 - 2 * u) * tan_x
    ly = (1 - 2 * v) * tan_y
    LX, LY = np.meshgrid(lx, ly)                                      # (h k, w k)
    norm = np.sqrt(LX * LX + LY * LY + 1)
    cos = 1 / norm
    d = (LX[..., None] * ex + LY[..., None] * ey + ez) / norm[..., None]
    # (h k, w k, 3) -> (h, w, k*k, 3)
    d = d.reshape(h, k, w, k, 3).transpose(0, 2, 1, 3, 4).reshape(h, w, k * k, 3)
    cos = cos.reshape(h, k, w, k).transpose(0, 2, 1, 3).reshape(h, w, k * k)
    return o, d, near_clip / cos, far_clip / cos


def _u_of_t(t, p, b):
    """u = (t - p + r) / b without cancellation (t < p: u = b / (r - (t - p)))."""
    s = t - p
    r = np.sqrt(s * s + b * b)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s >= 0, (s + r) / b, b / (r - s))


def _closed(p, b, t1, sigma_t, eps):
    """int_0^{t1} exp(-sigma_t (t + (1 - eps) r)) / r^2 dt in closed form (vectorised),
    to second order in eps: exp(sigma_t eps r) = 1 + x + x^2 / 2 + O(x^3), x = sigma_t eps r
    (the remainder is below 1e-7 relative for x < 5e-3). Needs b > 0 (a ray through the
    light has an infinite integral, or a 0 / 0 one when the light is behind its origin)."""
    from scipy.special import exp1, expn
    u0, u1 = _u_of_t(0.0, p, b), _u_of_t(t1, p, b)
    if sigma_t == 0:
        return 2 * (np.arctan(u1) - np.arctan(u0)) / b     # int 2 du / (1 + u^2) / b
    a = sigma_t * b
    fin = np.isfinite(u1)
    u1f = np.where(fin, u1, 1.0)

    def between(g):
        return g(u0) - np.where(fin, g(u1f), 0.0)

    # exp(-sigma_t p) int_u^inf exp(-a w) 2 / (1 + w^2) dw / b  =  int exp(-sigma_t (t + r)) / r^2
    def j0(u):
        return 2 * (np.exp(-sigma_t * p - 1j * a) * exp1(a * (u - 1j))).imag / b

    # exp(-sigma_t p) int_u^inf exp(-a w) dw / w  =  int exp(-sigma_t (t + r)) / r dt
    def j1(u):
        return np.exp(-sigma_t * p) * exp1(a * u)

    # exp(-sigma_t p) (b / 2) int_u^inf exp(-a w) (1 + w^-2) dw  =  int exp(-sigma_t (t + r)) dt
    def j2(u):
        return np.exp(-sigma_t * p) * b / 2 * (np.exp(-a * u) / a + expn(2, a * u) / u)
    j = between(j0)
    if eps:
        x = sigma_t * eps
        j = j + x * between(j1) + x * x / 2 * between(j2)
    return j


def _quad(p, b, t1, sigma_t, eps, epsrel=1e-10):
    """The same integral (exact in eps) by scipy.integrate.quad on the theta form, per ray."""
    from scipy.integrate import quad
    out = np.empty(np.shape(p))
    flat = [np.ravel(x) for x in np.broadcast_arrays(p, b, t1)]
    res = out.reshape(-1)
    for i, (pi, bi, a1) in enumerate(zip(*flat)):
        th0 = math.atan2(-pi, bi)
        th1 = math.atan2(a1 - pi, bi) if math.isfinite(a1) else math.pi / 2

        def f(th, pi=pi, bi=bi):
            # t + (1 - eps) r = p + b (tan + (1 - eps) sec) at theta
            return math.exp(-sigma_t * (pi + bi * (math.tan(th) + (1 - eps) / math.cos(th))))
        pts = [0.0] if th0 < 0 < th1 else None      # the closest approach
        val, _ = quad(f, th0, th1, points=pts, epsabs=0, epsrel=epsrel, limit=200)
        res[i] = val / bi
    return out


#: Mitsuba's math::ShadowEpsilon<float> (RayEpsilon * 10 = 2^-24 * 1500 * 10): volpath's
#: next-event estimation estimates the transmittance over ds.dist * (1 - ShadowEpsilon)
#: only, so its in-scattered radiance is exp(sigma_t r ShadowEpsilon) (~0.3 % at
#: sigma_t r = 3) above the exact value.
MITSUBA_SHADOW_EPSILON = 2.0 ** -24 * 1500 * 10


def single_scatter_radiance(o, d, light, sigma_s, sigma_t, intensity, t_max=np.inf,
                            shadow_epsilon=0.0, method="closed"):
    """In-scattered radiance along rays o + t d, t in [0, t_max] (o (3,) or (..., 3), d unit
    (..., 3)), attenuated from o: sigma_s / (4 pi) I int exp(-sigma_t (t + (1 - eps) r)) / r^2
    dt, eps = shadow_epsilon (0: exact; MITSUBA_SHADOW_EPSILON: as Mitsuba's volpath
    computes it). Scalars sigma_s, sigma_t and intensity (one channel)."""
    d = np.asarray(d, float)
    lo = np.asarray(light, float) - np.asarray(o, float)
    p = np.sum(d * lo, axis=-1)
    b = np.sqrt(np.maximum(np.sum(lo * lo, axis=-1) - p * p, 0.0))
    p, b = np.broadcast_arrays(p, b)
    t1 = np.broadcast_to(np.asarray(t_max, float), p.shape)
    if method == "closed":
        j = _closed(p, b, t1, float(sigma_t), float(shadow_epsilon))
    elif method == "quad":
        j = _quad(p, b, t1, float(sigma_t), float(shadow_epsilon))
    else:
        raise ValueError(f"method must be 'closed' or 'quad', got {method!r}")
    return sigma_s * intensity / (4 * math.pi) * j


def single_scatter_image(sigma_s, sigma_t, intensity, light, origin, target, up=(0, 1, 0),
                         fov=60.0, res=16, fov_axis="x", subpixels=8, near_clip=1e-3,
                         far_clip=1e4, shadow_epsilon=0.0, enclosure_radius=None,
                         method="closed"):
    """H x W x 3 pixel averages (box filter) of the single-scattered radiance of a point
    light in an infinite homogeneous medium, as Mitsuba renders the scene of
    ``single_scatter_scene`` (same arguments) at max_depth 2.

    sigma_s, sigma_t, intensity: scalars or RGB triples (per channel). light: the point
    light's position. shadow_epsilon: 0 for the exact answer, MITSUBA_SHADOW_EPSILON for
    what Mitsuba's volpath computes (its shadow rays stop short by that fraction).

    Keep the light outside the camera's view frustum: inside it, the pixel holding it has a
    1/b peak that the midpoint rule does not resolve, and a renderer's estimate there has
    infinite variance (next-event estimation from medium points near a point light,
    1/r^2). Outside, the smallest b bounds both.

    enclosure_radius: as in ``single_scatter_scene``, a black sphere of that radius about
    the camera ends every ray there (None: the medium is unbounded)."""
    o, d, t0, t1 = camera_rays(origin, target, up, fov, res, fov_axis, subpixels,
                               near_clip, far_clip)
    o = o + d * t0[..., None]      # Mitsuba's camera rays (and their media) start there
    t_max = t1 - t0
    if enclosure_radius is not None:
        t_max = np.minimum(t_max, float(enclosure_radius) - t0)
    ss, st, ii = (np.broadcast_to(np.asarray(x, float), (3,))
                  for x in (sigma_s, sigma_t, intensity))
    chans = []
    cache = {}
    for c in range(3):
        key = (ss[c], st[c], ii[c])
        if key not in cache:
            cache[key] = single_scatter_radiance(o, d, light, ss[c], st[c], ii[c], t_max,
                                                 shadow_epsilon, method).mean(axis=-1)
        chans.append(cache[key])
    return np.stack(chans, axis=-1)


def single_scatter_scene(sigma_s, sigma_t, intensity, light, origin, target, up=(0, 1, 0),
                         fov=60.0, res=16, fov_axis="x", spp=64, near_clip=1e-3,
                         far_clip=1e4, integrator=None, max_depth=2, enclosure_radius=None):
    """The configuration of ``single_scatter_image`` as a ``mi.load_dict`` scene dict:
    a ``homogeneous`` medium (id "fog", isotropic phase) referenced by the sensor and by the
    point light, an ``hdrfilm`` with a ``box`` filter, an ``independent`` sampler, no shapes.

    enclosure_radius: None (no shapes), or the radius of a black (reflectance 0) diffuse
    sphere about the camera that bounds the scene, for integrators that need a finite
    scene bounding box (pmint's sppm sizes its photon radius by it: with no shapes it
    fails, HashGrid cell_size nan). It absorbs what reaches it; pass the same radius to
    ``single_scatter_image``. Keep the light and the camera well inside it.

    integrator: None (no integrator entry: pass one to mi.render), a plugin name
    (``{"type": name, "max_depth": max_depth}``) or a dict."""
    import mitsuba as mi
    w, h = (res, res) if np.isscalar(res) else (int(res[0]), int(res[1]))
    ss, st = (np.broadcast_to(np.asarray(x, float), (3,)) for x in (sigma_s, sigma_t))
    if np.any(st <= 0):
        raise ValueError("sigma_t must be positive (albedo = sigma_s / sigma_t)")
    albedo = ss / st
    # Mitsuba's homogeneous medium: sigma_t = scale * sigma_t, sigma_s = albedo * sigma_t
    if np.all(st == st[0]):
        sig = float(st[0])
        alb = {"type": "rgb", "value": albedo.tolist()}
        scale = 1.0
    else:
        scale = float(st.max())
        sig = {"type": "rgb", "value": (st / scale).tolist()}
        alb = {"type": "rgb", "value": albedo.tolist()}
    scene = {
        "type": "scene",
        "fog": {"type": "homogeneous", "sigma_t": sig, "albedo": alb, "scale": scale,
                "phase": {"type": "isotropic"}},
        "sensor": {
            "type": "perspective", "fov": float(fov), "fov_axis": fov_axis,
            "near_clip": float(near_clip), "far_clip": float(far_clip),
            "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, origin)),
                                                      target=list(map(float, target)),
                                                      up=list(map(float, up))),
            "medium": {"type": "ref", "id": "fog"},
            "sampler": {"type": "independent", "sample_count": int(spp)},
            "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb",
                     "component_format": "float32", "rfilter": {"type": "box"}},
        },
        "light": {"type": "point", "position": list(map(float, light)),
                  "intensity": {"type": "rgb",
                                "value": np.broadcast_to(np.asarray(intensity, float),
                                                         (3,)).tolist()},
                  "medium": {"type": "ref", "id": "fog"}},
    }
    if enclosure_radius is not None:
        scene["enclosure"] = {"type": "sphere", "center": list(map(float, origin)),
                              "radius": float(enclosure_radius),
                              "bsdf": {"type": "diffuse",
                                       "reflectance": {"type": "rgb", "value": [0.0] * 3}}}
    if isinstance(integrator, str):
        scene["integrator"] = {"type": integrator, "max_depth": int(max_depth)}
    elif isinstance(integrator, dict):
        scene["integrator"] = integrator
    return scene
