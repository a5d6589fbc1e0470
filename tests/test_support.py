"""The support matrix (issue 17): every line of ``pmint.support.table()`` with every integrator.

A supported line renders its tiny scene with the integrator and with Mitsuba's ``path``
over SEEDS seeds each; the image mean (cell lines: the mean of the pixels that see only
that line's cell) must agree within

    t(1 - ALPHA/2, ν) · sqrt(se_int² + se_path²) + BIAS[integrator] · |mean_path|,

where the standard errors come from the spread over the seeds (ν by Welch-Satterthwaite)
and BIAS is the integrator's measured bias at these settings (see BIAS). A refused line
must raise a ValueError/NotImplementedError naming the plugin and the scene object; a line
Mitsuba itself cannot load must fail to load. Renders are shared: the supported cell lines
(shapes, BSDFs, textures, spectra) stand on the cells of one scene, and every scene is
rendered once per integrator and cached for the module.
"""
import traceback

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from scipy import stats

import pmint  # noqa: F401
from pmint import support

#: Seeds per integrator (renders of each scene); path is cheap, so it gets more.
SEEDS = {"path": 16, "volpath": 16, "photonmapper": 8, "sppm": 8, "ppm": 8, "vcm": 8, "bdpt": 8}
#: Per comparison; about 330 comparisons, so a false alarm in ~0.3 % of full runs.
ALPHA = 1e-5
#: Small settings per integrator: (plugin dict, spp). spp: path samples, photonmapper camera
#: samples, sppm/ppm/vcm/bdpt iterations. The cost of a render is mostly tracing its kernels
#: (every BSDF of the scene in each), not running them: few passes with many photons.
#: max_depth 5 for all (path too): fewer bounce kernels, the same transport in every one.
DEPTH = 5
SETTINGS = {
    "path": ({"type": "path", "max_depth": DEPTH}, 64),
    "volpath": ({"type": "volpath", "max_depth": DEPTH}, 64),   # the media lines' reference
    "photonmapper": ({"type": "photonmapper", "max_depth": DEPTH, "global_photons": 40_000,
                      "caustic_photons": 40_000, "volume_photons": 40_000, "direct_samples": 4,
                      "glossy_samples": 4}, 4),
    "sppm": ({"type": "sppm", "max_depth": DEPTH, "photon_count": 100_000, "camera_samples": 4}, 1),
    "ppm": ({"type": "ppm", "max_depth": DEPTH, "photon_count": 40_000}, 4),
    "vcm": ({"type": "vcm", "max_depth": DEPTH}, 4),
    "bdpt": ({"type": "bdpt", "max_depth": DEPTH}, 4),
}
#: Relative bias of the image / cell mean at SETTINGS, measured: the largest excess of
#: |mean - path| / path over 3 standard errors among the supported lines, in runs of this
#: matrix (8 seeds each, 2026-12-15; photonmapper 0.6 %, sppm 0.6 %, ppm 1.9 %, vcm 1.6 %,
#: bdpt 0.3 %, which is within chance for an unbiased method). Photon density estimates blur
#: shadows and caustics across cell borders; vcm merges with a radius too.
BIAS = {"photonmapper": 0.01, "sppm": 0.01, "ppm": 0.02, "vcm": 0.02, "bdpt": 0.0}

_CACHE: dict = {}


def _image(scene, name: str, seed: int) -> np.ndarray:
    props, spp = SETTINGS[name]
    img = np.array(mi.render(scene, integrator=mi.load_dict(props), spp=spp, seed=seed))
    if img.ndim == 2:
        img = img[..., None]
    return img[..., : min(img.shape[-1], 3)]      # colour channels (no alpha, no weight)


def _cell_regions(scene, centres, sub: int = 3, margin: float = 0.06) -> list:
    """Per cell, the pixels all of whose sub×sub primary hits lie in that cell (inset)."""
    sensor = scene.sensors()[0]
    w, h = (int(c) for c in sensor.film().crop_size())
    j, i, sj, si_ = np.meshgrid(np.arange(h), np.arange(w), np.arange(sub), np.arange(sub), indexing="ij")
    u, v = (i + (si_ + 0.5) / sub) / w, (j + (sj + 0.5) / sub) / h
    ray, _ = sensor.sample_ray(0.0, 0.0, mi.Point2f(mi.Float(u.ravel()), mi.Float(v.ravel())), mi.Point2f(0.5))
    hit = scene.ray_intersect(ray)
    p = np.array(hit.p).reshape(3, -1) if np.array(hit.p).shape[0] == 3 else np.array(hit.p).T
    ok = np.array(hit.is_valid())
    shape = (h, w, sub, sub)
    out = []
    for cx, cy in centres:
        inside = ok & (np.abs(p[0] - cx) < 0.5 - margin) & (np.abs(p[1] - cy) < 0.5 - margin)
        out.append(inside.reshape(shape).all(axis=(2, 3)))
    return out


def _scene_of(entry):
    """(cache key, scene dict builder, region list builder) of a supported entry."""
    if entry.cell is not None:
        shared = all(entry.status(i)[0] in (support.SUPPORTED, support.LIMITED)
                     for i in support.INTEGRATORS)
        lines = [e for e in support.table() if e.cell is not None and not e.untested
                 and all(e.status(i)[0] in (support.SUPPORTED, support.LIMITED)
                         for i in support.INTEGRATORS)] if shared else [entry]
        key = "cells" if shared else entry.key
        return key, lambda: support.cell_stage([e.cell for e in lines]), lines.index(entry)
    if entry.edit is support.BASE:
        return "stage", lambda: (support.emitter_stage(), None), None
    lines = [e for e in support.table() if e.group == entry.group] if entry.group else [entry]

    def build():
        stage = support.emitter_stage()
        for e in lines:
            stage = e.edit(stage)
        return stage, None
    return entry.group or entry.key, build, None


def _means(key, build, name: str, entry) -> np.ndarray:
    """seeds × regions array of region means (regions: cells, or the whole image).

    The first request for a scene renders it with path and with every integrator that
    supports the scene's lines, then drops the scene: Dr.Jit traces a virtual call for every
    emitter alive in the process, so a scene kept alive (e.g. a textured area light that
    cannot sample_spectrum) would change what other scenes' kernels trace."""
    if (key, name) not in _CACHE:
        import gc
        # Scenes of earlier tests (refusal checks keep theirs alive in the exception info)
        # go first: with a second, identical hg phase function alive from the hg line's
        # refusal check, Dr.Jit 1.5 emitted its eval_pdf callable twice into the sppm
        # gather kernel ("invalid redefinition of function", an abort) in full-suite runs.
        gc.collect()
        d, centres = build()
        scene = mi.load_dict(d)
        regions = _cell_regions(scene, centres) if centres else None
        users = [entry.reference] + [i for i in support.INTEGRATORS
                            if entry.status(i)[0] in (support.SUPPORTED, support.LIMITED)]
        for who in users:
            rows = []
            try:
                for seed in range(SEEDS[who]):
                    img = _image(scene, who, seed)
                    rows.append([img.mean()] if regions is None else [img[m].mean() for m in regions])
                _CACHE[(key, who)] = np.array(rows, dtype=np.float64)
            except Exception as exc:          # reported by the tests that need it
                # Without its frames' locals: they hold the scene (conftest.py's check).
                e = exc
                while e is not None:
                    traceback.clear_frames(e.__traceback__)
                    e = e.__cause__ or e.__context__
                _CACHE[(key, who)] = exc
        del scene
        import gc
        gc.collect()
    out = _CACHE[(key, name)]
    if isinstance(out, Exception):
        raise out
    return out


def _agreement(ref: np.ndarray, got: np.ndarray, bias: float):
    """(difference, tolerance, description) of two vectors of per-seed means."""
    n_r, n_g = len(ref), len(got)
    m_r, m_g = ref.mean(), got.mean()
    v_r, v_g = ref.var(ddof=1) / n_r, got.var(ddof=1) / n_g
    se = np.sqrt(v_r + v_g)
    # Welch-Satterthwaite degrees of freedom
    dof = ((v_r + v_g) ** 2 / max(v_r ** 2 / (n_r - 1) + v_g ** 2 / (n_g - 1), 1e-300)
           if se > 0 else min(n_r, n_g) - 1)
    t = stats.t.ppf(1 - ALPHA / 2, dof)
    tol = t * se + bias * abs(m_r)
    return abs(m_g - m_r), tol, (f"mean {m_g:.5g} vs path {m_r:.5g} (rel {(m_g - m_r) / max(abs(m_r), 1e-12):+.2%}), "
                                 f"se {np.sqrt(v_g):.3g}/{np.sqrt(v_r):.3g}, t {t:.2f}, bias {bias:.0%}")


def _refusal(exc):
    """The ValueError / NotImplementedError in ``exc``'s chain (``mi.render`` re-raises an
    integrator's exception as the cause of a RuntimeError of its custom operation)."""
    while exc is not None:
        if isinstance(exc, (ValueError, NotImplementedError)):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def _load(entry):
    if entry.cell is not None:
        d, _ = support.cell_stage([entry.cell])
    else:
        d = entry.edit(support.emitter_stage())
    return mi.load_dict(d)


CASES = [pytest.param(e, i, id=f"{e.category}:{e.key}:{i}")
         for e in support.table() for i in support.INTEGRATORS]


@pytest.mark.parametrize("entry,integrator", CASES)
def test_support(entry, integrator):
    status, text = entry.status(integrator)
    if status == support.UNTESTED:
        pytest.skip(text)
    if status == support.MITSUBA:
        with pytest.raises(Exception):      # at load time, or when path evaluates it
            mi.render(_load(entry), integrator=mi.load_dict(SETTINGS["path"][0]), spp=1)
        return
    if status == support.REFUSED:
        scene = _load(entry)
        with pytest.raises(Exception) as err:
            mi.render(scene, integrator=mi.load_dict(SETTINGS[integrator][0]), spp=1)
        del scene
        refusal = _refusal(err.value)
        assert refusal is not None, f"{integrator} failed without a refusal: {err.value!r}"
        msg = str(refusal)
        for name in (integrator, *entry.names):
            assert name in msg, f"the refusal does not name {name!r}: {msg}"
        assert text in msg, f"the refusal does not give the reason: {msg}"
        return
    key, build, region = _scene_of(entry)
    ref = _means(key, build, entry.reference, entry)
    got = _means(key, build, integrator, entry)
    col = 0 if region is None else region
    r, g = ref[:, col], got[:, col]
    assert np.isfinite(g).all(), f"{integrator}: non-finite means {g}"
    diff, tol, desc = _agreement(r, g, max(BIAS[integrator], entry.bias.get(integrator, 0.0)))
    assert diff <= tol, f"{integrator} on {entry.key}: {desc}"


def test_table_is_consistent():
    keys = [e.key for e in support.table()]
    assert len(keys) == len(set(keys)), "duplicate lines"
    for e in support.table():
        assert e.category in ("shape", "bsdf", "texture", "spectrum", "emitter", "sensor", "film",
                              "rfilter", "sampler", "medium", "phase")
        if e.status("photonmapper")[0] != support.UNTESTED:
            assert (e.cell is None) != (e.edit is None), f"{e.key}: one of cell or edit"


def test_docs_are_generated_from_the_table():
    import pathlib
    doc = pathlib.Path(__file__).resolve().parent.parent / "docs" / "support.md"
    assert doc.read_text() == support.markdown(), \
        "docs/support.md is stale: python -m pmint.support --markdown > docs/support.md"


# ---------------------------------------------------------------------- the fixes, unit by unit
def test_instance_area_from_its_group():
    """An instance's area is its group's, scaled by |det A|^(2/3) (exact for uniform scale);
    the group's BSDFs count (the instance's own placeholder does not)."""
    from pmint.scene_info import scene_features
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "grp": {"type": "shapegroup", "s": {"type": "sphere", "radius": 0.5, "bsdf": {"type": "dielectric"}},
                "r": {"type": "rectangle", "bsdf": {"type": "diffuse"}}},
        "a": {"type": "instance", "shapegroup": {"type": "ref", "id": "grp"}, "to_world": T().scale(2.0)},
        "b": {"type": "instance", "shapegroup": {"type": "ref", "id": "grp"},
              "to_world": T().translate([5, 0, 0]).rotate([0, 0, 1], 30)}})
    f = scene_features(scene)
    assert f.has_delta and f.has_smooth
    assert f.smooth_area == pytest.approx(4.0 * 4.0 + 4.0, rel=1e-5)   # rectangles only


def test_textured_area_emitter_power():
    """Photon emission from an area light with a procedural (checkerboard) radiance, which
    Mitsuba's sample_ray cannot sample: the power is π A mean(L_e) (a checkerboard's mean is
    the mean of its two colours), and photons carry it."""
    from pmint.tracing.emission import emitter_powers, sample_emission
    scene = mi.load_dict({"type": "scene", "light": {
        "type": "rectangle", "to_world": mi.ScalarTransform4f().scale(0.5),
        "emitter": {"type": "area", "radiance": support.checker(0.2, 0.8)}},
        "pt": {"type": "point", "position": [0, 0, 1], "intensity": support.rgb(1.0)}})
    p = emitter_powers(scene)
    a = p.area.index(True)
    assert p.per_emitter
    assert p.power[a] == pytest.approx(np.pi * 1.0 * 0.5, rel=4 * p.rel_error[a] + 1e-3)
    assert p.power[1 - a] == pytest.approx(4 * np.pi, rel=1e-5)
    n = 1 << 16
    rng = mi.PCG32(n)
    _, flux, idx = sample_emission(scene, p, n, rng)
    w = np.array(dr.mean(flux, axis=0)) * n          # per photon: Φ / (N pmf) · N
    mine = np.array(idx) == a
    # E[flux sum of the area light's photons] = its power; 5 standard errors
    se = w[mine].std() * np.sqrt(mine.sum()) / n
    assert w[mine].sum() / n == pytest.approx(p.power[a], abs=5 * se)
    assert np.isfinite(w).all()


def test_media_refusal_names_medium_and_shape_in_every_integrator():
    """Every pmint integrator renders media (their lines of the matrix compare with
    volpath); the refusal for a plugin that would not names the medium and the shape."""
    scene = mi.load_dict(support.find("homogeneous (interior of a null-bounded shape)").edit(support.emitter_stage()))
    for name in support.INTEGRATORS:
        assert name in support.MEDIA_INTEGRATORS
        support.check_scene(scene, scene.sensors()[0], name)
    with pytest.raises(support.UnsupportedScene, match=r"medium 'fog' \(homogeneous\).*shape 'ball'"):
        support.check_scene(scene, scene.sensors()[0], "surface-only")
