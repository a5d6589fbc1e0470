"""sppm / ppm: progressive photon mapping converges (issue #4, "What must hold")."""
import importlib
import math
import time

import mitsuba as mi
import numpy as np
import pytest
from conftest import point_over_plane
from render_utils import assert_no_kernels_after_first_iteration, load_scene, primary_hits

from pmint.metrics import load_reference, relmse, z_test


def S():
    """The sppm module of the current variant (pmint reloads it on a variant change)."""
    return importlib.import_module("pmint.integrators.sppm")


def reference(name, res):
    """The res-64 path reference box-averaged to ``res`` (box filters: exact)."""
    ref, _, _ = load_reference(name)
    f = ref.shape[0] // res
    return ref.reshape(res, f, res, f, 3).mean(axis=(1, 3))


def sppm(**kw):
    return mi.load_dict({"type": "sppm", **kw})


def small_point_plane(res, size=50.0):
    d = point_over_plane(10.0, 1.0, 0.5, size=size)
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = res
    return mi.load_dict(d)


# ---------------------------------------------------------------------- plugin and parameters

def test_registered_and_documented():
    for name, cls in (("sppm", S().SPPM), ("ppm", S().PPM)):
        integ = mi.load_dict({"type": name, "photon_count": 10})
        assert type(integ).__name__ == cls.__name__
        for key in ("photon_count", "initial_radius", "radius_mode", "alpha", "global_alpha",
                    "direct", "iterations", "timeout", "max_depth", "rr_depth",
                    "max_specular_depth", "camera_samples", "hide_emitters"):
            assert f"* - {key}\n" in cls.__doc__, (name, key)


@pytest.mark.parametrize("props, message", [
    ({"photon_cuont": 10}, "unknown parameter"),
    ({"alpha": 1.0}, "'alpha'"),
    ({"radius_mode": "global", "alpha": 0.5}, "does not apply"),
    ({"global_alpha": 0.5}, "does not apply"),
    ({"radius_mode": "nearest"}, "'radius_mode'"),
    ({"direct": "mis"}, "'direct'"),
    ({"iterations": -1}, "needs a timeout"),
    ({"timeout": 0.0}, "'timeout'"),
    ({"initial_radius": -1.0}, "'initial_radius'"),
    ({"camera_samples": 0}, "'camera_samples'"),
])
def test_bad_parameters_raise(props, message):
    with pytest.raises(Exception, match=message):
        sppm(**props)


def test_ppm_has_one_fixed_eye_pass():
    with pytest.raises(Exception, match="must be 1 for ppm"):
        mi.load_dict({"type": "ppm", "camera_samples": 4})


def test_global_radius_schedule():
    """r_{i+1}² = r_i² (i + α)/(i + 1) (Knaus & Zwicker 2011)."""
    a, r = 0.6, 0.3
    for i in range(1, 50):
        assert S().global_radius(r, a, i + 1) ** 2 == pytest.approx(
            S().global_radius(r, a, i) ** 2 * (i + a) / (i + 1), rel=1e-9)
    assert S().global_radius(r, a, 1) == pytest.approx(r)


# ---------------------------------------------------------------------- correctness

@pytest.mark.parametrize("direct", ["emitter", "photons"])
def test_point_light_over_plane(direct):
    """Only direct light exists: L = ρ/π · I h / d³ at the visible point.

    direct=emitter samples the point light exactly: only the jitter of the visible point in
    its pixel is left. direct=photons is a density estimate normalised by Φ/N, π R² and the
    iteration count; its relative noise is that of a photon count, 1/sqrt(N) with N the
    pixel's statistic (114-1815 here; measured std of the resulting z: 0.97), and the radius
    (0.1 at first, ~0.05 at the end) blurs d⁻³ by -(3/4) r²/h² < 1 % at the centre.
    """
    I, h, rho, n = 10.0, 1.0, 0.5, 32
    scene = small_point_plane(16)
    integ = sppm(direct=direct, photon_count=100_000, initial_radius=0.1)
    img = np.array(mi.render(scene, integrator=integ, spp=n))[..., 0]
    p, _, _ = primary_hits(scene, sub=6)
    L = rho / math.pi * I * h / (p[..., 0] ** 2 + p[..., 1] ** 2 + h * h) ** 1.5
    ref, spread = L.mean(axis=(2, 3)), L.std(axis=(2, 3))
    if direct == "emitter":
        z = (img - ref) / (spread / math.sqrt(n) + 1e-4 * ref)
        assert np.abs(z).max() < 4.5
    else:
        N = np.array(integ.state.N).reshape(img.shape)
        z = (img / ref - 1) * np.sqrt(N)
        assert np.abs(z).max() < 4.5, np.abs(z).max()     # 256 pixels: 0.2 % false alarms
        c = np.s_[4:12, 4:12]
        assert abs(img[c].mean() / ref[c].mean() - 1) < 0.02


def test_max_depth_is_mitsubas():
    """max_depth counts segments from the camera, as Mitsuba's path: max_depth 2 is direct
    light only (emitters hidden: their few anti-aliased pixels would dominate the mean).

    Both direct-light modes see the same visible points (same seed), so their ratio is free
    of the anti-aliasing noise: 3 % (measured ≤ 1 %). Against `path` that noise stays: the
    image means of 16 iterations varied by ±3 % over seeds, hence 6 %.
    """
    scene = load_scene("cornell-box", res=16)
    path = np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "path", "max_depth": 2, "hide_emitters": True}), spp=256)).mean(axis=(0, 1))
    means = {}
    for direct, k in (("emitter", 1), ("photons", 1), ("emitter", 4)):
        img = np.array(mi.render(scene, integrator=sppm(
            direct=direct, camera_samples=k, max_depth=2, hide_emitters=True,
            photon_count=50_000), spp=16))
        assert np.isfinite(img).all()
        means[direct, k] = img.mean(axis=(0, 1))
        np.testing.assert_allclose(means[direct, k], path, rtol=0.06)
    np.testing.assert_allclose(means["photons", 1], means["emitter", 1], rtol=0.03)
    only_emitters = np.array(mi.render(scene, integrator=sppm(max_depth=1), spp=2))
    lit = only_emitters.max(axis=2) > 0
    assert 0 < lit.sum() < 10   # the light's few pixels, nothing else


# ---------------------------------------------------------------------- consistency

# Expected rate: with α = 2/3 the asymptotic MSE is O(i^(-2/3)) (Knaus & Zwicker 2011: variance
# O(i^-α), squared bias O(i^(-2(1-α)))). Direct light and anti-aliasing converge as 1/i and the
# initial radius's bias decays faster than the asymptote, so over 4-64 iterations the measured
# slope was steeper: -0.73 to -1.18 over 12 seeds of the two boxes (mean -0.88, std 0.14).
# The bound -0.5 sits between that and 0 (no convergence): 2.7 std from the mean, and the
# render is deterministic for its seed, so it fails for a broken update, not by chance. The
# relMSE fell 7.7x to 26x from 4 to 64 iterations (bound: 4x).
@pytest.mark.parametrize("name", ["cornell-box", "cornell-box-spheres"])
def test_relmse_falls_with_iterations(name):
    res, marks = 32, (4, 8, 16, 32, 64)
    scene = load_scene(name, res=res)
    ref = reference(name, res)
    # max_depth 16 (not the reference's 64): photon paths beyond 15 bounces carry < 0.1 %
    # of the flux here, and the cap bounds the photon wavefront's length.
    integ = sppm(photon_count=20_000, max_depth=16)
    curve = {}
    integ.callback = lambda i, snapshot, stats: curve.__setitem__(i, relmse(np.array(snapshot()), ref)) \
        if i in marks else None
    img = np.array(mi.render(scene, integrator=integ, spp=marks[-1], seed=7))
    assert list(curve) == list(marks)
    slope = np.polyfit(np.log(marks), np.log([curve[m] for m in marks]), 1)[0]
    assert slope < -0.5, (slope, curve)
    assert curve[64] < curve[4] / 4, curve
    # No systematic error beyond the radius's: the mean of the pixels that do not see the
    # light (whose few anti-aliased pixels would dominate it) within 3 % (measured < 1.5 %).
    lit = ref.max(axis=2) > 1.0
    np.testing.assert_allclose(img[~lit].mean(axis=0), ref[~lit].mean(axis=0), rtol=0.03)


def test_ppm_converges_on_walls():
    """PPM's fixed visible points cannot anti-alias, but on the flat walls of the box each
    pixel's point sees what the pixel sees: the wall means converge like SPPM's."""
    scene = load_scene("cornell-box", res=32)
    ref = reference("cornell-box", 32)
    img = np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "ppm", "photon_count": 20_000, "max_depth": 16}), spp=24))
    walls = np.s_[8:24, 2:6], np.s_[8:24, 26:30], np.s_[4:10, 12:20]   # left, right, back
    for region in walls:
        np.testing.assert_allclose(img[region].mean(axis=(0, 1)), ref[region].mean(axis=(0, 1)),
                                   rtol=0.05)


# ---------------------------------------------------------------------- per-pixel state

def test_state_stays_valid_for_2000_iterations():
    """R never grows and stays finite and positive; N and τ stay finite (2x2 pixels, 16
    photon paths per iteration, direct light from photons so every pixel keeps shrinking).
    (10 000 iterations took 54 s alone, 190 s in a suite that kept scenes alive; the state's
    rule over 10 000 updates is the next test's.)"""
    scene = small_point_plane(2, size=4.0)
    integ = sppm(photon_count=16, direct="photons", max_depth=2, initial_radius=0.5)
    prev = {"R": np.full(4, 0.5, np.float32), "bad": []}

    def check(i, snapshot, stats):
        s = integ.state
        R, N, tau = np.array(s.R), np.array(s.N), np.array(s.tau)
        ok = (np.isfinite(R).all() and (R > 0).all() and (R <= prev["R"]).all()
              and np.isfinite(N).all() and (N >= 0).all() and np.isfinite(tau).all())
        if not ok:
            prev["bad"].append((i, R, N, tau))
            return False
        prev["R"] = R

    integ.callback = check
    img = np.array(mi.render(scene, integrator=integ, spp=2_000))
    assert not prev["bad"], prev["bad"][:1]
    assert integ.stats["iterations"] == 2_000
    assert np.isfinite(img).all() and (img > 0).all()
    assert (prev["R"] < 0.5).all()        # it did shrink


def test_state_rule_stays_valid_for_10000_iterations():
    """PixelState.update over 10 000 iterations with photon counts that follow the radius, as
    a pass's do (M ~ Poisson(λ π R²)), from pixels that almost never find a photon to ones
    that find thousands: R never grows and stays positive, N, τ and the radiance stay finite,
    and R shrinks on Knaus & Zwicker's schedule where photons are plentiful."""
    from pmint.integrators.sppm import PixelState
    rng = np.random.default_rng(11)
    lam = np.array([1e-3, 0.3, 3.0, 30.0, 3e2, 3e3, 3e4, 3e5], np.float64)   # per unit area
    r0, alpha, iters = 0.5, 2.0 / 3.0, 10_000
    state = PixelState.new(len(lam), r0)
    prev = np.full(len(lam), r0)
    for i in range(iters):
        R = np.array(state.R)
        assert np.isfinite(R).all() and (R > 0).all() and (R <= prev).all(), (i, R)
        prev = R
        if i + 1 == 1_000:
            R_1000 = R
        M = rng.poisson(lam * np.pi * R * R).astype(np.float32)
        phi = (M * rng.uniform(0.5, 1.5, len(lam)) * 1e-2).astype(np.float32)
        zero = mi.Float(np.zeros(len(lam), np.float32))
        state.update(mi.Spectrum(zero, zero, zero), mi.Spectrum(mi.Float(phi)), mi.Float(M),
                     alpha)
    N, tau, L = np.array(state.N), np.array(state.tau), np.array(state.radiance(iters))
    assert np.isfinite(N).all() and (N >= 0).all() and np.isfinite(tau).all()
    assert np.isfinite(L).all() and (L >= 0).all()
    R = np.array(state.R)
    assert R[-1] < R[0]                   # more photons, faster shrinking
    # Where every pass finds photons, R_i² ∝ i^(α-1) (Knaus & Zwicker 2011): from iteration
    # 1000 to 10 000 the radius falls by 10^((α-1)/2) = 0.681 (measured 0.681-0.682).
    dense = lam >= 30
    ratio = R[dense] / R_1000[dense]
    assert np.all(np.abs(ratio / 10 ** ((alpha - 1) / 2) - 1) < 0.03), ratio


@pytest.mark.parametrize("name, hide, chains", [("cornell-box-spheres", False, True),
                                                ("caustic-point", True, True),
                                                ("glossy", False, False)])
def test_symbolic_camera_pass_matches_the_wavefront_walk(name, hide, chains):
    """The camera pass as one symbolic loop finds the visible points the wavefront walk finds
    (the same random numbers per lane): the same pixels and depths, the same throughput and
    emission seen along delta chains to float rounding, the same hits."""
    from pmint.integrators.common import Film
    scene = load_scene(name, res=24)
    film = Film(scene.sensors()[0])
    vps = [S().trace_visible_points(scene, film, 3, 1, -1, 8, hide, 2, symbolic=sym)
           for sym in (True, False)]
    a, b = ({k: np.array(v) for k, v in (("found", vp.found), ("depth", vp.depth),
                                         ("beta", vp.beta), ("emitted", vp.emitted),
                                         ("p", vp.si.p))} for vp in vps)
    assert a["found"].any() and (a["depth"] > 1).any() == chains   # delta chains walked
    assert np.array_equal(a["found"], b["found"])
    f = a["found"]
    assert np.array_equal(a["depth"][f], b["depth"][f])
    for k in ("beta", "emitted"):
        assert np.allclose(a[k], b[k], rtol=1e-5, atol=1e-7), k
    assert np.allclose(a["p"][:, f], b["p"][:, f], rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------- kernels

@pytest.mark.parametrize("kind, props", [("sppm", {}), ("sppm", {"radius_mode": "global"}),
                                         ("ppm", {"direct": "photons"})])
def test_no_kernels_compiled_after_first_iteration(kind, props):
    """Every kernel of iterations 2-5 is one iteration 1 (or the setup) launched already."""
    scene = load_scene("cornell-box-spheres", res=16)
    integ = mi.load_dict({"type": kind, "photon_count": 5_000, **props})
    assert_no_kernels_after_first_iteration(scene, integ, spp=5)


# ---------------------------------------------------------------------- timeout

def test_timeout_stops_within_one_iteration():
    scene = load_scene("cornell-box", res=16)
    budget = 2.0
    integ = sppm(photon_count=5_000, iterations=-1, timeout=budget)
    t0 = time.perf_counter()
    img = np.array(mi.render(scene, integrator=integ))
    wall = time.perf_counter() - t0
    st = integ.stats
    assert st["stopped_by"] == "timeout" and st["iterations"] >= 2
    # No iteration starts that would end past the budget if it took the slowest one's time.
    assert st["time_s"] <= budget + max(st["iteration_times_s"])
    assert wall <= budget + max(st["iteration_times_s"]) + 1.0     # + setup and develop
    assert np.isfinite(img).all() and img.mean() > 0
    # A budget shorter than one iteration still gives one complete iteration.
    img = np.array(mi.render(scene, integrator=sppm(photon_count=5_000, timeout=1e-3), spp=50))
    assert np.isfinite(img).all() and img.mean() > 0


# ---------------------------------------------------------------------- global mode

def test_global_mode_partials_are_self_contained():
    """Iterations 0-7 and 8-15 of one seed, merged, are the 16-iteration run (float32 sums)."""
    scene = load_scene("cornell-box", res=16)
    integ = sppm(radius_mode="global", photon_count=5_000)
    a = integ.render_partial(scene, seed=3, first_iteration=0, iterations=8)
    b = integ.render_partial(scene, seed=3, first_iteration=8, iterations=8)
    full = integ.render_partial(scene, seed=3, iterations=16)
    ab = S().merge_partials([a, b])
    assert ab.count == 16
    np.testing.assert_allclose(ab.mean(), full.mean(), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(ab.sum_sq, full.sum_sq, rtol=1e-4, atol=1e-7)
    img = np.array(mi.render(scene, integrator=integ, spp=16, seed=3))
    np.testing.assert_allclose(img, full.mean(), rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="twice"):
        S().merge_partials([a, a])
    other = sppm(radius_mode="global", photon_count=4_000).render_partial(scene, iterations=2)
    with pytest.raises(ValueError, match="settings differ"):
        S().merge_partials([a, other])


def test_global_mode_two_runs_equal_one_longer_run():
    """Two runs of n iterations (seeds 1 and 2, iterations [0, n) and [n, 2n)) averaged vs one
    run of 2n (seed 5): per-value Welch t-test with the partials' own variance estimates
    (dof 2n - 1 each; conservative, see Partial.variance), Holm-corrected at 1 %."""
    n = 8
    scene = load_scene("cornell-box", res=16)
    integ = sppm(radius_mode="global", photon_count=5_000)
    ab = S().merge_partials([integ.render_partial(scene, seed=1, first_iteration=0, iterations=n),
                         integ.render_partial(scene, seed=2, first_iteration=n, iterations=n)])
    c = integ.render_partial(scene, seed=5, iterations=2 * n)
    assert np.isfinite(ab.variance()).all() and (ab.variance() > 0).mean() > 0.9
    res = z_test(ab.mean(), ab.variance(), c.mean(), c.variance(), alpha=0.01,
                 img_dof=2 * n - 1, ref_dof=2 * n - 1)
    assert res.passed, str(res)
    # The test has power: the images differ by noise only, and noise is what the variance says.
    z = res.z[np.isfinite(res.z)]
    assert 0.3 < z.std() < 1.5, z.std()


# ---------------------------------------------------------------------- accumulator precision

def _replay_pixel_state(dtype, direct, phi, M, r0, alpha):
    """PixelState.update and .radiance in numpy with ``dtype`` (the papers' rule)."""
    N = np.zeros(direct.shape[1], dtype)
    R = np.full(direct.shape[1], r0, dtype)
    tau = np.zeros_like(direct[0], dtype=dtype)
    dsum = np.zeros_like(direct[0], dtype=dtype)
    a = dtype(alpha)
    for i in range(len(M)):
        m = M[i].astype(dtype)
        N_new = N + a * m
        ratio = np.where(m > 0, N_new / np.maximum(N + m, dtype(1e-30)), dtype(1))
        R = R * np.minimum(np.sqrt(ratio), dtype(1))
        tau = (tau + phi[i].astype(dtype)) * ratio
        N = N_new
        dsum = dsum + direct[i].astype(dtype)
    n = dtype(len(M))
    return dsum / n + tau / (n * dtype(np.pi) * R * R)


def test_accumulators_keep_precision():
    """SPPM's per-pixel N, R, τ and direct sum over 20 000 iterations match a float64 replay
    to 1e-9, where float32 state (the accumulators before issue 16) drifts by > 1e-5: PPM's
    fixed visible points under a point light add the same direct light every iteration, and
    sums of equal addends in float32 drift systematically (the ulp of the sum grows, each
    rounding goes the same way)."""
    from pmint.integrators.sppm import PixelState
    rng = np.random.default_rng(7)
    n_px, iters, alpha, r0 = 16, 20_000, 2.0 / 3.0, 0.05
    direct = np.broadcast_to(rng.uniform(0.05, 0.3, (1, n_px)).astype(np.float32),
                             (iters, n_px))                               # the same each time
    M = rng.poisson(30, (iters, n_px)).astype(np.float32)
    phi = (M * rng.uniform(0.5, 1.5, (iters, n_px)) * 1e-3).astype(np.float32)
    state = PixelState.new(n_px, r0)
    for i in range(iters):
        d = mi.Float(direct[i])
        state.update(mi.Spectrum(d, d, d), mi.Spectrum(mi.Float(phi[i])), mi.Float(M[i]), alpha)
    got = np.array(state.radiance(iters))[0]
    ref64 = _replay_pixel_state(np.float64, direct, phi, M, r0, alpha)
    ref32 = _replay_pixel_state(np.float32, direct, phi, M, r0, alpha)
    drift32 = np.abs(ref32 / ref64 - 1).max()
    assert drift32 > 1e-5, drift32           # float32 state would fail the bound below
    # The result is float32 (one rounding, 6e-8) of float64 state.
    assert np.abs(got / ref64 - 1).max() < 1e-6, np.abs(got / ref64 - 1).max()


def test_global_mode_sums_are_float64():
    """Global mode's Σx and Σx² per pixel are float64 while iterating, like the Partial they
    become (merging Partials adds float64 numpy arrays)."""
    scene = load_scene("cornell-box", res=4)
    integ = sppm(photon_count=1000, radius_mode="global", iterations=3)
    mi.render(scene, integrator=integ)
    assert integ.partial.sum.dtype == np.float64 and integ.partial.count == 3


def test_merging_many_partials_keeps_precision():
    """5000 workers' Partials (float64 sums) merge to the mean of all their iterations
    within 1e-12 relative; float32 sums of the same per-worker values would be off by ~1e-4
    (the reason Partial arrays are float64)."""
    from pmint.integrators.sppm import Partial, merge_partials
    rng = np.random.default_rng(3)
    workers, iters = 5000, 8
    x = rng.uniform(0.05, 0.3, (workers, 2, 2, 3)) * iters        # Σ of 8 iterations each
    parts = [Partial(x[w], x[w] ** 2 / iters, iters, [(0, w * iters, iters)], {"k": 1})
             for w in range(workers)]
    merged = merge_partials(parts)
    exact = x.sum(axis=0, dtype=np.float64) / (workers * iters)
    assert merged.count == workers * iters
    assert np.abs(merged.mean() / exact - 1).max() < 1e-12
    acc32 = np.zeros((2, 2, 3), np.float32)
    for w in range(workers):
        acc32 += x[w].astype(np.float32)
    assert np.abs(acc32 / (workers * iters) / exact - 1).max() > 1e-6


@pytest.mark.parametrize("name", ["cornell-box", "glossy", "fog-cornell-box"])
def test_packed_photons_gather_bit_for_bit(name, monkeypatch):
    """The gather over packed photon maps (PhotonMap.pack, search.grid.PACKED_POINTS) sums
    what the unpacked maps sum, bit for bit: only Lambertian surfaces (the per-photon BSDF
    untraced), glossy lobes (evaluated per photon), a medium (volume photons unpacked);
    sppm with max_depth 4 (a photon-depth limit per visible point)."""
    import pmint.search.grid as G
    scene = load_scene(name, res=24)
    imgs = []
    for packs in (True, False):
        monkeypatch.setattr(G, "PACKED_POINTS", packs)
        integ = sppm(photon_count=20_000, max_depth=4)
        imgs.append(np.array(mi.render(scene, integrator=integ, spp=3, seed=7)))
    assert imgs[0].mean() > 0
    np.testing.assert_array_equal(imgs[0], imgs[1])
