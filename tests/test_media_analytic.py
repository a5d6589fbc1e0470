"""The analytic single-scattering image of tests/media_analytic.py against Mitsuba's volpath.

A point light in an infinite homogeneous medium, no surfaces, camera in the medium: at
max_depth 2 volpath renders exactly camera -> one medium scattering -> light, whose
pixel averages media_analytic.single_scatter_image computes. The renders are K
independent passes (seeds 0..K-1); their spread gives the variance of the mean image,
and the comparison is a t-test (K - 1 degrees of freedom) on the image mean and on 16
region means per channel (Bonferroni over those 51 tests), plus pmint.metrics.z_test per
pixel (Welch t, Holm-corrected). The analytic image's own error (midpoint rule over
16 x 16 sub-pixel rays; the line integral is closed-form, checked against quadrature)
is estimated and required to be far below the noise, so there is no tolerance to tune.

Two Mitsuba conventions the analytic image follows (each worth +0.33 % at sigma_t = 3
here, +0.06 % at 0.5; found as a volpath "bias" against the plain formula at 64 x 16384
spp, t = 14 at sigma_t 0.5): a camera ray and its medium start at the near clip plane (no
attenuation between the pinhole and it), and volpath's next-event estimation attenuates
over ds.dist * (1 - ShadowEpsilon) only (media_analytic.MITSUBA_SHADOW_EPSILON,
exp(sigma_t r 8.9e-4)). With both, 128 x 16384 spp on independent seeds agree to
-0.004 % +- 0.007 % (sigma_t 0.5) and +0.03 % +- 0.05 % (sigma_t 3).
Negative controls show the tests have the power to see a mirrored camera, a 3 % scale
error and the double scattering that max_depth 3 adds.
"""
from __future__ import annotations

import numpy as np
import pytest

import mitsuba as mi

from pmint import metrics as M
import media_analytic as A

ALPHA = 1e-3          # per family of tests (one case)
K = 16                # independent passes
SPP = 2048            # per pass
RES = 16
# the light is outside the view frustum (fov 60 about +z: tan 30 = 0.58 < 1.2 / 1.2, 15
# degrees outside, 0.45 from the nearest ray, so 1 / r^2 and the variance stay moderate),
# to the camera's +x (the image's left) and above: the glow is asymmetric in x and y
CFG = dict(light=(1.2, 0.4, 1.2), origin=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0),
           up=(0.0, 1.0, 0.0), fov=60.0, res=RES)
CASES = {          # sigma_t per channel, albedo, spp per pass
    "grey": (0.5, 0.8, SPP),
    "thin": (0.02, 0.9, SPP),      # stiff: mean free path 50, 30 times the light's distance
    "dense": (3.0, 0.8, 4 * SPP),  # stiff: mean free path 0.33, a fifth of the light's distance
}
# Not a case: a chromatic medium (sigma_t 0.02 / 0.5 / 3 in R / G / B). volpath samples
# distances by one channel's sigma_t and weights the others by tr_c / pdf, unbounded
# (exp((3 - 0.02) t)) for red when blue was sampled: heavy-tailed, so with 16 passes the
# red region means came out at t = -10 (rare large samples missing, their variance
# under-estimated) while the image mean agreed (t = -0.1). That tests Mitsuba's
# estimator, not the formula, which is per channel anyway.


def _t_crit(alpha: float, dof: int) -> float:
    from scipy.stats import t
    return float(t.ppf(1 - alpha / 2, dof))


def render_passes(scene_dict, k=K, spp=SPP):
    scene = mi.load_dict(scene_dict)
    return np.array([np.array(mi.render(scene, spp=spp, seed=s), dtype=np.float64)[..., :3]
                     for s in range(k)])


def region_stats(passes, exact, blocks=4):
    """t statistics (image mean per channel, then blocks x blocks region means per channel)
    of the pass means against `exact`."""
    k, h, w, c = passes.shape
    def means(x):
        x = x.reshape(*x.shape[:-3], blocks, h // blocks, blocks, w // blocks, c)
        reg = x.mean(axis=(-4, -2)).reshape(*x.shape[:-5], blocks * blocks * c)
        return np.concatenate([x.mean(axis=(-5, -4, -3, -2)), reg], axis=-1)
    pm = means(passes)                     # (k, 3 + 16 * 3)
    ex = means(exact)
    se = pm.std(axis=0, ddof=1) / np.sqrt(k)
    return (pm.mean(axis=0) - ex) / se, pm.mean(axis=0), ex, se


def analytic(sigma_s, sigma_t, **kw):
    """The analytic image as volpath computes it (16 x 16 sub-pixel rays; the shadow rays'
    transmittance over (1 - ShadowEpsilon) of the distance) and an estimate of its error:
    the midpoint rule's error falls as 1/k^2, so |I_8 - I_16| / 3 (Richardson)."""
    kw = {"shadow_epsilon": A.MITSUBA_SHADOW_EPSILON, **CFG, **kw}
    fine = A.single_scatter_image(sigma_s, sigma_t, 10.0, subpixels=16, **kw)
    coarse = A.single_scatter_image(sigma_s, sigma_t, 10.0, subpixels=8, **kw)
    return fine, np.abs(coarse - fine) / 3


def test_camera_rays_match_mitsuba_perspective():
    """Directions, near-clip origins and far-clip extents of media_analytic.camera_rays
    equal sensor.sample_ray's, for a non-square film and every fov_axis."""
    k, w, h = 2, 12, 8
    for axis in ("x", "y", "smaller", "larger"):
        cfg = dict(CFG, res=(w, h), fov=50.0, origin=(0.3, -0.2, 0.5), target=(1.0, 0.5, 2.0),
                   up=(0.1, 1.0, 0.0), fov_axis=axis)
        o, d, t0, t1 = A.camera_rays(cfg["origin"], cfg["target"], cfg["up"], cfg["fov"],
                                     cfg["res"], axis, subpixels=k)
        scene = mi.load_dict(A.single_scatter_scene(0.4, 0.5, 10.0, **cfg))
        ii, jj, ss = np.meshgrid(np.arange(w), np.arange(h), np.arange(k * k))
        u = (ii + (ss % k + 0.5) / k) / w
        v = (jj + (ss // k + 0.5) / k) / h
        ray, _ = scene.sensors()[0].sample_ray(
            0.0, 0.5, mi.Point2f(mi.Float(u.ravel()), mi.Float(v.ravel())), mi.Point2f(0.5, 0.5))
        dm = np.array(ray.d).T.reshape(h, w, k * k, 3)
        om = np.array(ray.o).T.reshape(h, w, k * k, 3)
        assert np.abs(dm - d).max() < 1e-6, axis
        assert np.abs(om - (o + d * t0[..., None])).max() < 1e-6, axis
        maxt = np.array(ray.maxt).reshape(h, w, k * k)
        assert np.abs(maxt / (t1 - t0) - 1).max() < 1e-5, axis


@pytest.mark.parametrize("sigma_t", [0.02, 0.5, 3.0])
@pytest.mark.parametrize("eps", [0.0, A.MITSUBA_SHADOW_EPSILON])
def test_closed_form_matches_quadrature(sigma_t, eps):
    o, d, t0, t1 = A.camera_rays(CFG["origin"], CFG["target"], CFG["up"], CFG["fov"], 6,
                                 subpixels=2)
    # the camera rays plus rays passing close to the light, ahead of and behind the origin
    lo = np.array(CFG["light"])
    extra = np.array([lo + [0, 1e-3, 0], lo + [0.05, 0, 0], -lo + [0.3, 0, 0], lo * [1, -1, 3]])
    dd = np.concatenate([d.reshape(-1, 3), extra / np.linalg.norm(extra, axis=1)[:, None]])
    oo = o + dd * np.concatenate([t0.ravel(), [0, 1e-3, 0, 0.5]])[:, None]
    tm = np.concatenate([(t1 - t0).ravel(), [np.inf, 50.0, np.inf, 10.0]])
    c = A.single_scatter_radiance(oo, dd, lo, 0.8 * sigma_t, sigma_t, 10.0, tm, eps, "closed")
    q = A.single_scatter_radiance(oo, dd, lo, 0.8 * sigma_t, sigma_t, 10.0, tm, eps, "quad")
    assert np.all(c > 0)
    # the closed form is second order in eps: (sigma_t r eps)^3 / 6 < 1e-7 here
    assert np.abs(c / q - 1).max() < (1e-8 if eps == 0 else 1e-7)


def test_plain_quadrature_of_the_stated_integral():
    """The substitutions are right: plain quad over t of exp(-sigma_t (t + r)) / r^2."""
    from scipy.integrate import quad
    lo = np.array(CFG["light"])
    rng = np.random.default_rng(1)
    for sigma_t in (0.02, 0.5, 3.0):
        for _ in range(3):
            d = rng.normal(size=3)
            d[2] = abs(d[2]) + 1
            d /= np.linalg.norm(d)
            def f(t):
                v = t * d - lo
                return np.exp(-sigma_t * (t + np.sqrt(v @ v))) / (v @ v)
            p = d @ lo
            want = (quad(f, 0, p, epsabs=0, epsrel=1e-12, limit=500)[0]
                    + quad(f, p, np.inf, epsabs=0, epsrel=1e-12, limit=500)[0])
            got = A.single_scatter_radiance(np.zeros(3), d[None], lo, 4 * np.pi, sigma_t, 1.0)[0]
            assert got == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize("case", list(CASES))
def test_volpath_single_scattering_matches_analytic(case):
    sigma_t, albedo, spp = CASES[case]
    sigma_s = albedo * np.asarray(sigma_t)
    exact, exact_err = analytic(sigma_s, sigma_t)
    passes = render_passes(A.single_scatter_scene(sigma_s, sigma_t, 10.0, integrator="volpath",
                                                  max_depth=2, **CFG), spp=spp)
    assert np.isfinite(passes).all()
    mean = passes.mean(axis=0)
    var = passes.var(axis=0, ddof=1) / K
    # the analytic image is exact to far below the noise
    assert (exact_err < 0.01 * np.sqrt(var)).all(), float((exact_err / np.sqrt(var)).max())
    t, got, want, se = region_stats(passes, exact)
    crit = _t_crit(ALPHA / t.size, K - 1)
    rel = se[:3] / want[:3]
    print(f"{case}: image mean {got[:3]} analytic {want[:3]} rel. std. error {rel}; "
          f"t image {t[:3]}, max |t| over regions {np.abs(t[3:]).max():.2f} "
          f"(critical {crit:.2f}); analytic error / std. error <= "
          f"{float((exact_err / np.sqrt(var)).max()):.1e}")
    assert (np.abs(t) < crit).all(), f"{case}: t = {t} (critical {crit:.2f})"
    # per pixel: Welch t (K - 1 dof), Holm over all values
    r = M.z_test(mean, var, exact, np.zeros_like(exact), alpha=ALPHA, img_dof=K - 1)
    assert r, f"{case}: {r}"
    print(f"{case}: per-pixel {r}")
    # the test sees errors of a few per cent: it is not passing on noise alone
    assert rel.max() < 0.01, rel


def test_the_comparison_has_power():
    """A mirrored camera, a 3 % scale error and max_depth 3 (double scattering) all fail."""
    sigma_t, albedo, _ = CASES["grey"]
    sigma_s = albedo * sigma_t
    exact, _ = analytic(sigma_s, sigma_t)
    passes = render_passes(A.single_scatter_scene(sigma_s, sigma_t, 10.0, integrator="volpath",
                                                  max_depth=2, **CFG))
    crit = _t_crit(ALPHA / 51, K - 1)
    assert (np.abs(region_stats(passes, exact)[0]) < crit).all()
    assert np.abs(region_stats(passes, exact[:, ::-1])[0]).max() > crit        # left-right
    assert np.abs(region_stats(passes, exact[::-1])[0]).max() > crit           # up-down
    assert np.abs(region_stats(passes, 1.03 * exact)[0][:3]).min() > crit
    deeper = render_passes(A.single_scatter_scene(sigma_s, sigma_t, 10.0, integrator="volpath",
                                                  max_depth=3, **CFG))
    t = region_stats(deeper, exact)[0]
    assert t[:3].min() > crit, t[:3]         # brighter: a second scattering adds light
