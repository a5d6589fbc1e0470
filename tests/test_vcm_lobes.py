"""vcm / bdpt on glossy transmission and textured area emitters (issue 17's support matrix).

Merging at glossy-transmission vertices: a roughdielectric and a principled (spec_trans)
sphere resting on a floor, under an area light (support.py's cell stage), against Mitsuba's
path. Before the fix, vcm/bpm gave +31 %/+43 % (roughdielectric) and +7 %/+10 % (principled)
image means: the floor's vertices (the sphere's caustic) round the contact point merged into
the sphere and the sphere's inner ones onto the floor (vcm._merge). bdpt (no merging) was
right and stays so.

Textured area emitters: a checkerboard radiance, which has no ``sample_spectrum``, so a
vectorised ``sample_ray`` over the emitters failed (vcm._delta_emission).
"""
import numpy as np
import pytest
import mitsuba as mi

import pmint.registry  # noqa: F401
from pmint import support
from test_vcm import assert_unbiased


BSDFS = {
    "roughdielectric": {"type": "roughdielectric", "alpha": 0.2},
    "principled": {"type": "principled", "spec_trans": 0.7, "roughness": 0.3},
}
#: Measured (6 seeds x 256 iterations, 32², max_depth 64): relative standard deviation of
#: one 256-iteration image mean.
NOISE = {("roughdielectric", "vcm"): 0.008, ("roughdielectric", "bpm"): 0.008,
         ("principled", "vcm"): 0.0055, ("principled", "bpm"): 0.0075}
#: Merging's bias: measured here -0.6, -0.6, -0.3, -0.6 % (± 0.3 %) of path for the four
#: (vcm on the glass Cornell box: +0.06 %, test_vcm); allowed: 1.5 %.
MERGE_BIAS = 0.015


def _sphere_scene(name, res=32):
    d, _ = support.cell_stage([support._sphere_on(BSDFS[name])], res=res)
    return mi.load_dict(d)


def _path(scene, runs, spp, seed0=1000, max_depth=64):
    imgs = np.stack([np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "path", "max_depth": max_depth}), spp=spp, seed=seed0 + i))[..., :3]
        for i in range(runs)])
    return imgs.mean(0), imgs.var(0, ddof=1) / runs, runs - 1


@pytest.mark.parametrize("name", list(BSDFS))
@pytest.mark.parametrize("mode", ["vcm", "bpm"])
def test_merging_through_glossy_transmission_matches_path(name, mode):
    scene = _sphere_scene(name)
    ref, ref_var, _ = _path(scene, runs=8, spp=256)
    part = mi.load_dict({"type": "vcm", "mode": mode, "max_depth": 64}).render_partial(
        scene, seed=3, iterations=256)
    m = part.mean()
    assert np.isfinite(m).all()
    rel = m.mean() / ref.mean() - 1.0
    ref_se = np.sqrt(ref_var.sum()) / ref.size / ref.mean()
    tol = 4.0 * np.hypot(NOISE[name, mode], ref_se) + MERGE_BIAS
    assert abs(rel) < tol, f"{mode} on a {name} sphere: mean {rel:+.2%} vs path (tol {tol:.1%})"


def test_bpm_error_falls_on_a_roughdielectric_sphere():
    from pmint.integrators.sppm import merge_partials
    from pmint.metrics import rmse
    scene = _sphere_scene("roughdielectric")
    ref, _, _ = _path(scene, runs=4, spp=1024)
    integ = mi.load_dict({"type": "vcm", "mode": "bpm", "max_depth": 64})
    parts, errors, counts, first = [], [], [], 0
    for n in (4, 28, 96):
        parts.append(integ.render_partial(scene, seed=21, first_iteration=first, iterations=n))
        first += n
        merged = merge_partials(parts)
        errors.append(rmse(merged.mean(), ref))
        counts.append(merged.count)
    slope = np.polyfit(np.log(counts), np.log(errors), 1)[0]
    assert errors[2] < errors[0] and slope < -0.2, (errors, slope)


def test_bdpt_on_a_roughdielectric_sphere():
    """Image mean against path. (A block z-test is not cheap here: at 128 iterations some
    floor blocks lit through the glass are heavy-tailed, low with a small estimated
    variance; lt alone is ±10 % at this count.) pmint's own pt mode measured +0.8 % against
    Mitsuba's path on this scene (Mitsuba's ray offsets round the contact point, see
    tracing/rays.py), bdpt +1.2 % (± 0.1 %, 2 seeds), the same before and after the
    merging fix."""
    scene = _sphere_scene("roughdielectric")
    ref, ref_var, _ = _path(scene, runs=8, spp=256)
    part = mi.load_dict({"type": "bdpt", "max_depth": 64}).render_partial(
        scene, seed=5, iterations=128)
    rel = part.mean().mean() / ref.mean() - 1.0
    ref_se = np.sqrt(ref_var.sum()) / ref.size / ref.mean()
    tol = 4.0 * np.hypot(0.003, ref_se) + 0.015
    assert abs(rel) < tol, f"bdpt on a roughdielectric sphere: {rel:+.2%} vs path (tol {tol:.1%})"


def _checker_light_scene(res=32):
    e = support.find("area (checkerboard radiance)")
    return mi.load_dict(e.edit(support.emitter_stage(res)))


def test_bdpt_with_a_checkerboard_area_light():
    scene = _checker_light_scene()
    ref, ref_var, dof = _path(scene, runs=16, spp=256)
    part = mi.load_dict({"type": "bdpt", "max_depth": 64}).render_partial(
        scene, seed=7, iterations=128)
    assert_unbiased(part, ref, ref_var, dof, b=4, what="bdpt with a checkerboard area light")


def test_vcm_with_a_checkerboard_area_light_and_a_point_light():
    """A point light beside it: delta emitters sample_ray one by one, not through the
    vectorised call that reaches the checkerboard's missing sample_spectrum."""
    e = support.find("area (checkerboard radiance)")
    d = e.edit(support.emitter_stage(24))
    d["point"] = {"type": "point", "position": [-0.6, -0.4, 1.5],
                  "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
    scene = mi.load_dict(d)
    ref, _, _ = _path(scene, runs=4, spp=256)
    img = np.array(mi.render(scene, integrator=mi.load_dict({"type": "vcm", "max_depth": 64}),
                             spp=128, seed=2))[..., :3]
    assert np.isfinite(img).all()
    assert abs(img.mean() / ref.mean() - 1.0) < 0.03


def test_transmission_merge_compiles_once_and_repeats():
    """The transmission merge (shape ids, the depth field's flag bit): no kernel compiled
    after the first iteration; the same seed gives the same image."""
    from render_utils import assert_no_kernels_after_first_iteration
    scene = _sphere_scene("roughdielectric", res=16)
    assert_no_kernels_after_first_iteration(scene, mi.load_dict({"type": "vcm"}), spp=6)
    a, b = (np.array(mi.render(scene, integrator=mi.load_dict({"type": "vcm", "max_depth": 12}),
                               spp=3, seed=4)) for _ in range(2))
    np.testing.assert_array_equal(a, b)
