"""Compact photon records (pmint.tracing.records): brute-force round trips against the error
bounds of the module docstring, and the stored record's size."""
import numpy as np
import pytest

import mitsuba as mi

from pmint.tracing import records as R


def unit_vectors(n=200_000, seed=0):
    """Random unit vectors plus the axes, the diagonals and vectors near the octahedron's
    folds (z = 0, x = 0, y = 0)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(3, n))
    v[2, : n // 10] *= 1e-4        # near the equator (the fold of the lower half)
    v[0, n // 10: n // 5] *= 1e-4
    special = np.concatenate([np.eye(3), -np.eye(3), np.array([[1, 1, 1], [-1, -1, -1],
                                                             [1, -1, 0], [0, 1, -1]]).T], axis=1)
    v = np.concatenate([v, special], axis=1)
    return (v / np.linalg.norm(v, axis=0)).astype(np.float32)


@pytest.mark.parametrize("bits", [R.WI_BITS, R.NORMAL_BITS])
def test_octahedral_round_trip(bits):
    """|v' - v| <= 2.2 h with h = 2 / (2^bits - 2) the grid step of the octahedron (rounding
    moves each coordinate by h/2; the map stretches by up to ~3 near the folds):
    6.8e-5 for wi, 4.4e-3 for the normal."""
    bound = 2.2 * 2.0 / (2 ** bits - 2)
    v = unit_vectors()
    d = np.array(R.oct_decode(R.oct_encode(mi.Vector3f(v), bits), bits))
    err = np.linalg.norm(d - v, axis=0)
    assert err.max() < bound, err.max()
    assert np.abs(np.linalg.norm(d, axis=0) - 1).max() < 1e-6
    # Axis-aligned vectors (the walls of a box) decode exactly.
    assert np.array_equal(d[:, -10:-4], v[:, -10:-4])


def test_normal_depth_caustic_round_trip():
    v = unit_vectors(5000)
    n = v.shape[1]
    depth = np.random.default_rng(1).integers(0, R.DEPTH_MAX + 1, n).astype(np.uint32)
    depth[:3] = [0, 1, R.DEPTH_MAX]
    caustic = np.arange(n) % 3 == 0
    code = R.pack_normal_depth(mi.Vector3f(v), mi.UInt32(depth), mi.Bool(caustic))
    assert np.array_equal(np.array(R.unpack_depth(code)), depth)
    assert np.array_equal(np.array(R.unpack_caustic(code)), caustic)
    d = np.array(R.unpack_normal(code))
    assert np.linalg.norm(d - v, axis=0).max() < 2.2 * 2.0 / (2 ** R.NORMAL_BITS - 2)
    # Depths beyond the field saturate (paths are cut at 1024 < DEPTH_MAX).
    big = R.pack_normal_depth(mi.Vector3f(0, 0, 1), mi.UInt32(5000), mi.Bool(False))
    assert int(R.unpack_depth(big)[0]) == R.DEPTH_MAX


def test_flux_round_trip_error_bound():
    """|c' - c| <= 2^-8 max(r, g, b) for every channel where max(r, g, b) >= 2^-31 S (all
    exponents in range), and <= 2^-39 S (a step of the lowest exponents) below, over
    10 decades below the scale S = 1."""
    rng = np.random.default_rng(2)
    n = 200_000
    f = (rng.random((3, n)) * 10.0 ** rng.uniform(-10, 0, (1, n))).astype(np.float32)
    f[:, :3] = [[1e-3, 0, 0], [0, 1e-3, 0], [0, 0, 0]]          # single channels and black
    for key in (None, R.position_key(mi.Point3f(rng.random((3, n)).astype(np.float32)))):
        g = np.array(R.decode_flux(R.encode_flux(mi.Color3f(f), 1.0, key), 1.0))
        top = np.maximum(f.max(axis=0), 1e-30)
        full = top >= 2.0 ** -31
        rel = np.abs(g - f)[:, full] / top[full]
        assert (rel <= 2.0 ** -8 * (1 + 1e-6)).all(), rel.max()
        assert (np.abs(g - f)[:, ~full] <= 2.0 ** -39).all()
        assert full.mean() > 0.8
        assert (g[:, 2] == 0).all()
        assert (g >= 0).all()


def test_flux_rounding_is_unbiased():
    """Equal photon fluxes (what Russian roulette keeps): the dithered mean over a million
    records is exact to its noise, while rounding to nearest is off by up to half a step of
    the largest channel (measured 8 % on a channel 1/100 of it)."""
    n = 1_000_000
    c = np.array([3e-5, 3e-5 * 0.37, 3e-5 * 0.011], dtype=np.float32)
    f = mi.Color3f(*[mi.Float(np.full(n, x, dtype=np.float32)) for x in c])
    S = R.flux_scale_for(3e-5)
    keys = mi.UInt32(np.arange(n, dtype=np.uint32)) * 0x9E3779B1
    g = np.array(R.decode_flux(R.encode_flux(f, S, keys), S)).mean(axis=1)
    # noise of the mean: one mantissa step of the largest channel / sqrt(12 n) per channel
    step = 2.0 ** -8 * c.max()
    assert (np.abs(g - c) < 5 * step / np.sqrt(12 * n)).all(), g / c - 1
    nearest = np.array(R.decode_flux(R.encode_flux(f, S), S))[:, 0]
    assert np.abs(nearest / c - 1).max() > 1e-2


def test_flux_scale_and_clamping():
    S = R.flux_scale_for(1e-5)
    assert S >= 2 ** R.SCALE_HEADROOM_BITS * 1e-5 and np.log2(S) == int(np.log2(S))
    f = mi.Color3f(mi.Float([0.5 * S, 2 * S]), 0.0, 0.0)
    assert list(np.array(R.flux_clamped(f, S))) == [False, True]
    g = np.array(R.decode_flux(R.encode_flux(f, S), S))[0]
    assert g[0] == pytest.approx(0.5 * S, rel=2 ** -8) and g[1] <= S


def test_record_is_24_bytes_in_rgb():
    assert R.record_bytes(3) == 24 and R.record_bytes(1) == 24
    from pmint.tracing.photons import trace_photons
    from conftest import closed_sphere
    scene = mi.load_dict(closed_sphere())
    pm = trace_photons(scene, 2000, seed=1)
    arrays = (pm.position, pm.flux_code, pm.wi_code, pm.nd_code)
    nbytes = sum(np.array(a).nbytes for a in arrays)
    assert nbytes == 24 * len(pm)


@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "llvm_ad_mono"])
def test_records_in_grid_order_through_packets_and_array_by_array(variant, monkeypatch):
    """PhotonMap.in_grid_order: the packet path (up to PACKET_POINTS records) and the
    array-by-array one give the same records, each at its grid position (mono: the flux code
    is a float)."""
    mi.set_variant(variant)
    import pmint.tracing.photons as P
    from pmint.search.grid import HashGrid
    from pmint.tracing.photons import trace_photons
    from conftest import closed_sphere
    scene = mi.load_dict(closed_sphere())
    out = []
    for limit in (P.PACKET_POINTS, 0):
        monkeypatch.setattr(P, "PACKET_POINTS", limit)
        pm = trace_photons(scene, 3000, seed=2)
        ref = [np.array(a) for a in (pm.flux_code, pm.wi_code, pm.nd_code)]
        grid = HashGrid(pm.position, 0.1, index=False)
        order = np.array(grid.order)
        pm = pm.in_grid_order(grid)
        got = [np.array(a) for a in (pm.flux_code, pm.wi_code, pm.nd_code)]
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(g, r[order])
        out.append(got)
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)
    del scene


@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "llvm_ad_mono"])
def test_packed_map_reads_the_same_records(variant, monkeypatch):
    """PhotonMap.pack: direction codes in the grid's packets, (normal | depth, flux) in 8-byte
    pairs; every record reads back as the unpacked map's (wi, nd, flux, both through
    gather_nd_flux), and where the grid does not pack (PACKED_POINTS false) the map is
    returned unchanged."""
    mi.set_variant(variant)
    import pmint.search.grid as G
    from pmint.search.grid import HashGrid
    from pmint.tracing.photons import trace_photons
    from conftest import closed_sphere
    scene = mi.load_dict(closed_sphere())
    for packs in (True, False):
        monkeypatch.setattr(G, "PACKED_POINTS", packs)
        pm = trace_photons(scene, 3000, seed=4)
        grid = HashGrid(pm.position, 0.1, index=False)
        pm = pm.in_grid_order(grid)
        n = len(pm)
        j = mi.UInt32(np.random.default_rng(5).permutation(n).astype(np.uint32))
        want = [np.array(x) for x in (pm.gather_wi(j), pm.gather_nd(j), pm.gather_flux(j))]
        packed = pm.pack(grid)
        assert (packed is pm) == (not packs) and grid.packed == packs and len(packed) == n
        if packs:
            assert packed.position is None and packed.wi_code is None and packed.nd_code is None
        nd, flux_of = packed.gather_nd_flux(j, True)
        got = [np.array(x) for x in (packed.gather_wi(j), packed.gather_nd(j),
                                     packed.gather_flux(j), nd, flux_of(True))]
        for g, w in zip(got, want + want[1:]):
            np.testing.assert_array_equal(g, w)
    del scene


def test_packed_maps_render_bit_for_bit_on_a_mixed_scene(monkeypatch):
    """sppm and the photonmapper over packed photon maps (PhotonMap.pack) render what they
    render over unpacked ones, bit for bit, on a scene of what the bundled ones lack together:
    rough transmission (photons merged through the surface), a texture, a two-sided card, a
    point and an area light, with and without a max_depth that limits photon depths."""
    mi.set_variant("llvm_ad_rgb")
    import pmint.search.grid as G
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 45,
                   "to_world": T().look_at(origin=[0, 1.2, 4], target=[0, 0.5, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24,
                            "rfilter": {"type": "box"}}},
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(3),
                  "bsdf": {"type": "diffuse",
                           "reflectance": {"type": "checkerboard", "to_uv": T().scale(6)}}},
        "back": {"type": "rectangle", "to_world": T().translate([0, 1.5, -2]).scale(3),
                 "bsdf": {"type": "roughplastic", "alpha": 0.2}},
        "ball": {"type": "sphere", "center": [0, 0.6, 0], "radius": 0.5,
                 "bsdf": {"type": "roughdielectric", "alpha": 0.1, "int_ior": 1.5}},
        "card": {"type": "rectangle",
                 "to_world": T().translate([1.2, 0.5, 0]).rotate([0, 1, 0], 60).scale(0.4),
                 "bsdf": {"type": "twosided", "bsdf": {"type": "diffuse"}}},
        "glass": {"type": "sphere", "center": [-1.1, 0.4, 0.3], "radius": 0.35,
                  "bsdf": {"type": "dielectric"}},
        "light": {"type": "point", "position": [0.5, 2.5, 1.0],
                  "intensity": {"type": "rgb", "value": 8.0}},
        "area": {"type": "rectangle",
                 "to_world": T().translate([-0.5, 2.6, 0]).rotate([1, 0, 0], 90).scale(0.3),
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 5.0}}},
    })
    for kind, props in [("sppm", {"photon_count": 20_000, "max_depth": 6}),
                        ("photonmapper", {"global_photons": 20_000, "caustic_photons": 5_000}),
                        ("photonmapper", {"global_photons": 20_000, "caustic_photons": 5_000,
                                          "max_depth": 5})]:
        imgs = []
        for packs in (True, False):
            monkeypatch.setattr(G, "PACKED_POINTS", packs)
            integ = mi.load_dict({"type": kind, **props})
            imgs.append(np.array(mi.render(scene, integrator=integ, spp=2, seed=11)))
        assert imgs[0].mean() > 0 and np.isfinite(imgs[0]).all()
        np.testing.assert_array_equal(imgs[0], imgs[1], err_msg=f"{kind} {props}")
    del scene
