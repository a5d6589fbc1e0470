"""Photon emission and tracing against analytic answers (seed document, Phase 1)."""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from conftest import closed_sphere, diffuse, point_over_plane
from pmint.tracing.emission import emitter_powers, sample_emission
from pmint.tracing.photons import trace_photons


def three_lights():
    return {
        "type": "scene",
        **{f"l{i}": {"type": "point", "position": [i, 0, 0],
                     "intensity": {"type": "rgb", "value": [I] * 3}}
           for i, I in enumerate([0.5, 5.0, 50.0])},
        "floor": {"type": "rectangle", "bsdf": diffuse([0.5] * 3)},
    }


def test_light_choice_proportional_to_power():
    scene = mi.load_dict(three_lights())
    powers = emitter_powers(scene)
    expected = np.array([0.5, 5.0, 50.0]) * 4 * math.pi
    # Point lights sample their emission exactly: the power estimate is exact.
    assert np.allclose(powers.power, expected, rtol=1e-5)
    n = 200_000
    rng = mi.PCG32(n, initseq=mi.UInt64(7))
    ray, flux, idx = sample_emission(scene, powers, n, rng)
    counts = np.bincount(np.array(idx), minlength=3)
    p = expected / expected.sum()
    chi2 = float(((counts - n * p) ** 2 / (n * p)).sum())
    assert chi2 < 13.8, (counts, n * p)   # chi-square, 2 dof, p = 0.001
    f = np.array(flux)                    # every photon carries Φ_total / N
    assert np.allclose(f, expected.sum() / n, rtol=1e-5)


def test_area_light_total_flux_is_pi_L_A():
    L, w, h = 3.0, 0.4, 0.25
    scene = mi.load_dict({
        "type": "scene",
        "light": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale([w, h, 1]),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [L] * 3}}},
    })
    area = 4 * w * h   # Mitsuba's rectangle spans [-1, 1]^2
    powers = emitter_powers(scene)
    assert abs(powers.total / (math.pi * L * area) - 1) < 0.005
    n = 10_000
    _, flux, _ = sample_emission(scene, powers, n, mi.PCG32(n))
    assert abs(float(dr.sum(flux[0])[0]) / (math.pi * L * area) - 1) < 0.005


@pytest.mark.parametrize("albedo", [0.3, 0.7])
def test_closed_box_energy_per_depth(albedo):
    """Stored flux at depth d equals Φ ρ^(d-1) within statistical tolerance."""
    scene = mi.load_dict(closed_sphere(albedo))
    n = 200_000
    pm = trace_photons(scene, n, seed=3)
    Phi = 4 * math.pi
    depth = np.array(pm.depth)
    flux = np.array(pm.flux[0])
    for d in range(1, 6):
        stored = flux[depth == d].sum()
        expect = Phi * albedo ** (d - 1)
        # With q = ρ every photon keeps Φ/N: the count at depth d is Binomial(N, ρ^(d-1)).
        p = albedo ** (d - 1)
        sigma = Phi * math.sqrt(p * (1 - p) / n) + 1e-6
        assert abs(stored - expect) < 5 * sigma + 1e-4 * expect, (d, stored, expect, sigma)
    assert pm.n_dropped == 0


def test_only_delta_surfaces_store_nothing():
    scene = mi.load_dict({
        "type": "scene",
        "light": {"type": "point", "position": [0, 0, 0.2]},
        "sphere": {"type": "sphere", "radius": 1.0, "bsdf": {"type": "conductor"}},
    })
    pm = trace_photons(scene, 10_000, seed=0)
    assert len(pm) == 0


def test_caustic_records_are_LS_plus_D():
    scene = mi.load_dict({
        "type": "scene",
        "light": {"type": "point", "position": [0, 0, 2]},
        "glass": {"type": "sphere", "center": [0, 0, 1], "radius": 0.3, "bsdf": {"type": "dielectric"}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale([5, 5, 1]),
                  "bsdf": diffuse([0.5] * 3)},
    })
    full = trace_photons(scene, 100_000, seed=1)
    caustic = np.array(full.caustic)
    assert caustic.any() and not caustic.all()
    # Caustic photons land under the sphere; direct photons (depth 1) are never caustic.
    assert not (caustic & (np.array(full.depth) == 1)).any()
    only = trace_photons(scene, 100_000, seed=1, caustic_only=True)
    assert np.array(only.caustic).all()
    assert len(only) == int(caustic[np.array(full.depth) <= 3].sum()) or len(only) > 0


def test_irradiance_under_point_light():
    """Σ Φ_p / (π r²) over photons near x matches I cosθ / d² (and the exact disk average)."""
    from pmint.search.grid import HashGrid
    I, h = 10.0, 1.0
    scene = mi.load_dict(point_over_plane(intensity=I, height=h))
    n = 4_000_000
    pm = trace_photons(scene, n, seed=5, max_depth=1)
    r = 0.1
    grid = HashGrid(pm.position, 2 * r)
    xs = np.array([0.0, 0.3, 0.6])
    q = mi.Point3f(mi.Float(xs), 0.0, 0.0)
    acc, cnt = grid.range_query(q, r, lambda j, d2, m: dr.gather(mi.Float, pm.flux[0], j, m), mi.Float(0))
    E = np.array(acc) / (math.pi * r * r)
    cnt = np.array(cnt)
    # exact average of E over each disk (numerical quadrature in polar coordinates)
    rho, phi = np.meshgrid(np.linspace(0, r, 400), np.linspace(0, 2 * math.pi, 400, endpoint=False))
    for i, x in enumerate(xs):
        px, py = x + rho * np.cos(phi), rho * np.sin(phi)
        Ex = I * h / (px ** 2 + py ** 2 + h * h) ** 1.5
        avg = (Ex * rho).sum() / rho.sum()
        sigma = avg / math.sqrt(cnt[i])          # Poisson count of equal-flux photons
        assert abs(E[i] - avg) < 4 * sigma, (x, E[i], avg, sigma)
        point = I * h / (x * x + h * h) ** 1.5   # I cosθ / d²
        assert abs(E[i] / point - 1) < 0.02, (x, E[i], point)


def test_bad_counts_rejected():
    scene = mi.load_dict(closed_sphere())
    for bad in (0, -5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="n_paths"):
            trace_photons(scene, bad)


def test_no_emitter_warns_and_stores_nothing(caplog):
    scene = mi.load_dict({"type": "scene", "s": {"type": "sphere"}})
    pm = trace_photons(scene, 1000)
    assert len(pm) == 0
    assert "no emitter" in caplog.text


def test_chunking_gives_the_same_photons():
    scene = mi.load_dict(closed_sphere(0.5))
    a = trace_photons(scene, 30_000, seed=9)
    b = trace_photons(scene, 30_000, seed=9, chunk_size=7_000)
    assert len(a) == len(b)
    ta, tb = a.total_flux(), b.total_flux()
    assert np.allclose(ta, tb, rtol=1e-5)


@pytest.mark.parametrize("emitter", [
    {"type": "point", "position": [0, 0, 1]},
    {"type": "spot", "position": [0, 0, 2], "target": [0, 0, 0], "cutoff_angle": 30},
    {"type": "directional", "direction": [0.2, 0.1, -1]},
    {"type": "constant"},
])
def test_every_emitter_type_traces(emitter):
    """Point, spot, directional and constant emitters give finite, positive photon flux."""
    if emitter["type"] == "spot":
        emitter = {"type": "spot", "cutoff_angle": 30, "to_world": mi.ScalarTransform4f().look_at(
            emitter["position"], emitter["target"], [0, 1, 0])}
    scene = mi.load_dict({"type": "scene", "light": emitter,
                          "floor": {"type": "rectangle", "bsdf": diffuse([0.5] * 3)}})
    powers = emitter_powers(scene)
    assert powers.total > 0 and math.isfinite(powers.total)
    pm = trace_photons(scene, 20_000, seed=2)
    assert len(pm) > 0
    f = np.array(pm.flux)
    assert np.isfinite(f).all() and (f >= 0).all() and f.sum() > 0


def test_memory_budget_is_a_clear_error():
    scene = mi.load_dict(closed_sphere(0.9))
    with pytest.raises(MemoryError, match="n_paths"):
        trace_photons(scene, 50_000, memory_budget=1_000_000, chunk_size=10_000)


def test_nothing_stored_is_a_warning(caplog):
    scene = mi.load_dict({
        "type": "scene",
        "light": {"type": "point", "position": [0, 0, 0.2]},
        "sphere": {"type": "sphere", "radius": 1.0, "bsdf": {"type": "conductor"}},
    })
    pm = trace_photons(scene, 1000)
    assert len(pm) == 0 and "stored no photon" in caplog.text


def test_reserved_records_grow_and_give_the_same_photons(monkeypatch, caplog):
    """Past the pilot, records are written into arrays reserved from its prediction; a
    prediction far too short grows them (INFO line) and changes no photon."""
    import logging
    from pmint.tracing import photons
    scene = mi.load_dict(closed_sphere(0.5))
    ref = trace_photons(scene, 60_000, seed=5)
    monkeypatch.setattr(photons, "RESERVE_MARGIN", -0.8)
    with caplog.at_level(logging.INFO, logger="pmint"):
        pm = trace_photons(scene, 60_000, seed=5)
    assert "growing" in caplog.text
    assert len(pm) == len(ref)
    for a, b in [(pm.position, ref.position), (pm.flux_code, ref.flux_code),
                 (pm.wi_code, ref.wi_code), (pm.nd_code, ref.nd_code)]:
        assert np.array_equal(np.array(a), np.array(b))


def test_passes_without_a_pilot_store_the_same_photons(monkeypatch):
    """A pass whose longest paths fit PILOT_FREE_BYTES (max_depth 5 here) runs in one chunk
    without the pilot; forced to run the pilot, it stores the same records (in another
    order: the pilot's bounces come first)."""
    from pmint.tracing import photons
    scene = mi.load_dict(closed_sphere(0.5))
    n = 3 * photons.PILOT_PATHS
    calls = []
    real = photons._trace_chunk
    monkeypatch.setattr(photons, "_trace_chunk", lambda *a, **k: calls.append(a[4]) or real(*a, **k))
    one = trace_photons(scene, n, seed=4, max_depth=5)
    assert calls == [n]
    monkeypatch.setattr(photons, "PILOT_FREE_BYTES", 0)
    calls.clear()
    two = trace_photons(scene, n, seed=4, max_depth=5)
    assert calls == [photons.PILOT_PATHS, n - photons.PILOT_PATHS]

    assert len(one) == len(two) > n
    assert np.array_equal(sorted_records(one), sorted_records(two))


def sorted_records(pm):
    """A map's records as rows of their 32-bit words, sorted (maps equal up to order)."""
    cols = [np.array(pm.position).reshape(3, -1), np.array(pm.flux_code).reshape(-1, len(pm)),
            np.array(pm.wi_code)[None], np.array(pm.nd_code)[None]]
    rec = np.concatenate([c.view(np.uint32) for c in cols]).T
    return rec[np.lexsort(rec.T[::-1])]


def _tail_scenes():
    glass = mi.cornell_box()
    glass["large-box"]["bsdf"] = {"type": "dielectric"}
    glass["small-box"]["bsdf"] = {"type": "conductor"}
    mask = mi.cornell_box()
    mask["pane"] = {"type": "rectangle", "bsdf": {"type": "mask", "opacity": 0.3,
                                                  "material": diffuse([0.7] * 3)},
                    "to_world": mi.ScalarTransform4f().translate([0, 0.5, 0]).rotate(
                        [1, 0, 0], 90).scale(0.6)}
    fog = mi.cornell_box()
    fog["fog"] = {"type": "homogeneous", "sigma_t": 0.5, "albedo": 0.8, "id": "fog"}
    fog["light"]["exterior"] = {"type": "ref", "id": "fog"}
    fog["sensor"]["medium"] = {"type": "ref", "id": "fog"}
    # A milky hg medium inside a glass ball: long paths of delta and medium events.
    liquid = mi.cornell_box()
    liquid["ball"] = {"type": "sphere", "center": [0, -0.4, 0], "radius": 0.45,
                      "bsdf": {"type": "dielectric"},
                      "interior": {"type": "homogeneous", "sigma_t": 4.0, "albedo": 0.95,
                                   "phase": {"type": "hg", "g": 0.6}}}
    return {"glass": glass, "mask": mask, "fog": fog, "liquid": liquid}


@pytest.mark.parametrize("case, caustic_only", [("glass", False), ("glass", True),
                                                ("mask", False), ("fog", False),
                                                ("liquid", False)])
def test_tail_loop_stores_the_wavefronts_records(monkeypatch, case, caustic_only):
    """Russian roulette's tail traced in one symbolic loop (photons._trace_tail) stores the
    records, rays and counts of the wavefront, bit for bit up to order: per path the same
    bounce and the same random numbers. Also with the loop handing paths back to the
    loop again after TAIL_STEPS = 3 bounces, and with the whole pass in the loop. In media
    (fog, liquid) the volume records too."""
    from pmint.tracing import photons
    scene = mi.load_dict(_tail_scenes()[case])
    n = 20_000
    out, tails = {}, {}
    real = photons._trace_tail
    for name, lanes, steps in [("wavefront", 0, 32), ("default", photons.TAIL_LANES, 32),
                               ("loop", 1 << 30, 32), ("hand-back", 1 << 30, 3)]:
        monkeypatch.setattr(photons, "TAIL_LANES", lanes)
        monkeypatch.setattr(photons, "TAIL_STEPS", steps)
        tails[name] = 0

        def counted(*a, name=name, **kw):
            tails[name] += 1
            return real(*a, **kw)
        monkeypatch.setattr(photons, "_trace_tail", counted)
        out[name] = trace_photons(scene, n, seed=6, caustic_only=caustic_only)
    assert tails["wavefront"] == 0 and min(tails["loop"], tails["hand-back"]) > 0, tails
    ref = out.pop("wavefront")
    assert len(ref) > n // 10
    media = case in ("fog", "liquid")
    if media:
        assert len(ref.volume) > n // 10
    for name, pm in out.items():
        assert (len(pm), pm.n_rays, pm.n_dropped, pm.n_capped) == \
            (len(ref), ref.n_rays, ref.n_dropped, ref.n_capped), name
        assert np.array_equal(sorted_records(pm), sorted_records(ref)), name
        if media:
            assert np.array_equal(sorted_records(pm.volume), sorted_records(ref.volume)), name


def test_tail_loop_counts_paths_at_the_safety_cap(monkeypatch):
    """Albedo 1 and no max_depth: every path runs to SAFETY_MAX_DEPTH, in and out of the
    tail loop (32 bounces a run), and is counted once."""
    from pmint.tracing import photons
    scene = mi.load_dict(closed_sphere(1.0))
    pm = trace_photons(scene, 300, seed=1)
    assert pm.n_capped == 300
    assert pm.n_rays == 300 * photons.SAFETY_MAX_DEPTH


def test_photons_far_from_the_origin_start_on_their_light():
    """Moved 1e4 from the origin, an area light's photons start within two small ray offsets
    of the light (pmint.tracing.rays: 2^-18 (1 + |p|) = 0.04 there; Mitsuba's sample_ray
    put them 0.9 units off, mid-room), and the direct photons land where they do unmoved."""
    from pmint.tracing.rays import SPAWN_OFFSET

    def scene_at(shift):
        return mi.load_dict({
            "type": "scene",
            "light": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate(
                [shift, 0.0, 0.99]).rotate([1, 0, 0], 180).scale(0.2),
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1, 1, 1]}}},
            "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([shift, 0, 0]),
                      "bsdf": diffuse([0.5] * 3)}})

    far = scene_at(1e4)
    ray, _, _ = sample_emission(far, emitter_powers(far), 10_000, mi.PCG32(10_000))
    z = np.array(ray.o.z)
    off = SPAWN_OFFSET * (1 + 1e4)
    assert (z <= 0.99).all() and (z >= 0.99 - 2 * off).all(), (z.min(), z.max())
    ref, moved = (trace_photons(scene_at(s), 20_000, seed=2, max_depth=1) for s in (0.0, 1e4))
    assert abs(len(moved) - len(ref)) <= 5
    r_ref = np.linalg.norm(np.array(ref.position)[:2], axis=0)
    r_far = np.linalg.norm(np.array(moved.position)[:2] - [[1e4], [0]], axis=0)
    assert abs(r_far.mean() / r_ref.mean() - 1) < 1e-3
