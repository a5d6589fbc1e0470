"""pmint.metrics on synthetic images with known answers."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pmint import metrics as M

RNG_SEED = 1234


def img(shape=(4, 5, 3), value=1.0):
    return np.full(shape, value, dtype=np.float64)


# ---------------------------------------------------------------------------- error metrics

def test_rmse_known_value():
    ref = np.zeros((2, 2, 1))
    x = np.array([1.0, 2.0, 3.0, 4.0]).reshape(2, 2, 1)
    assert M.rmse(x, ref) == pytest.approx(math.sqrt(30 / 4))
    assert M.rmse(ref + 0.5, ref) == pytest.approx(0.5)


def test_relmse_and_mare_known_values():
    ref = img(value=1.0)
    assert M.relmse(ref * 2, ref) == pytest.approx(1 / 1.01)
    assert M.relmse(ref * 2, ref, eps=1.0) == pytest.approx(0.5)
    assert M.relmse(ref * 6, ref * 2) == pytest.approx(16 / 4.01)      # (6-2)^2 / (2^2 + eps)
    assert M.mean_abs_rel_error(ref * 6, ref * 2) == pytest.approx(4 / 2.01)
    assert M.mean_abs_rel_error(ref * 1.1, ref) == pytest.approx(0.1 / 1.01)
    # half the pixels 10% too bright, half exact
    x = ref.copy()
    x[:2] *= 1.1
    assert M.mean_abs_rel_error(x, ref, eps=1e-12) == pytest.approx(0.1 * 2 / 4)


def test_metrics_tolerate_zero_pixels():
    ref = np.zeros((3, 3, 3))
    x = ref.copy()
    x[0, 0, 0] = 0.1
    # (0.1)^2 / (0 + 0.01) on 1 of 27 values
    assert M.relmse(x, ref) == pytest.approx(1 / 27)
    assert M.mean_abs_rel_error(x, ref) == pytest.approx(10 / 27)
    for f in (M.rmse, M.relmse, M.mean_abs_rel_error):
        assert f(ref, ref) == 0.0


def test_eps_must_be_positive():
    with pytest.raises(ValueError, match="eps"):
        M.relmse(img(), img(), eps=0)
    with pytest.raises(ValueError, match="eps"):
        M.mean_abs_rel_error(img(), img(), eps=-1)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("which", ["img", "ref"])
def test_non_finite_inputs_raise_naming_the_input(bad, which):
    a, b = img(), img()
    (a if which == "img" else b)[1, 2, 0] = bad
    for f in (M.rmse, M.relmse, M.mean_abs_rel_error):
        msg = rf"^{which} contains 1 NaN/Inf value\(s\) \(first at \(1, 2, 0\)\)"
        with pytest.raises(ValueError, match=msg):
            f(a, b)


def test_shape_mismatch_names_both_shapes():
    with pytest.raises(ValueError, match=r"img \(4, 4, 3\), ref \(4, 5, 3\)"):
        M.rmse(img((4, 4, 3)), img((4, 5, 3)))
    with pytest.raises(ValueError, match="HxW or HxWxC"):
        M.rmse(np.zeros(5), np.zeros(5))


def test_accepts_mitsuba_tensor_and_bitmap():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("llvm_ad_rgb")
    rng = np.random.default_rng(RNG_SEED)
    a = rng.random((6, 7, 3)).astype(np.float32)
    b = rng.random((6, 7, 3)).astype(np.float32)
    expect = M.rmse(a, b)
    assert M.rmse(mi.TensorXf(a), mi.Bitmap(b)) == pytest.approx(expect, rel=1e-6)
    assert M.relmse(mi.Bitmap(a), mi.TensorXf(b)) == pytest.approx(M.relmse(a, b), rel=1e-6)


# ---------------------------------------------------------------------------- region_mean

def test_region_mean_slices_and_masks():
    x = np.zeros((4, 6, 3))
    x[1:3, 2:5] = [1.0, 2.0, 3.0]
    x[0, 0] = 100.0
    np.testing.assert_allclose(M.region_mean(x, np.s_[1:3, 2:5]), [1, 2, 3])
    np.testing.assert_allclose(M.region_mean(x, np.s_[0:2, 0:2]), [25, 25, 25])
    mask = np.zeros((4, 6), bool)
    mask[1:3, 2:5] = True
    np.testing.assert_allclose(M.region_mean(x, mask), [1, 2, 3])
    np.testing.assert_allclose(M.region_mean(x, mask.astype(np.float32)), [1, 2, 3])
    assert M.region_mean(x[..., 1], np.s_[1:3, 2:5]) == pytest.approx(2.0)


def test_region_mean_rejects_bad_regions():
    x = np.zeros((4, 6, 3))
    with pytest.raises(ValueError, match="no pixels"):
        M.region_mean(x, np.s_[2:2, :])
    with pytest.raises(ValueError, match="no pixels"):
        M.region_mean(x, np.zeros((4, 6), bool))
    with pytest.raises(ValueError, match=r"region mask \(4, 5\) vs img pixels \(4, 6\)"):
        M.region_mean(x, np.ones((4, 5), bool))
    with pytest.raises(ValueError, match="only 0 and 1"):
        M.region_mean(x, np.full((4, 6), 0.5))


# ---------------------------------------------------------------------------- z_test

def test_z_test_identical_images_pass():
    ref = img((8, 8, 3), 0.3)
    r = M.z_test(ref, img((8, 8, 3), 1e-4), ref, img((8, 8, 3), 1e-4))
    assert r.passed and bool(r) and r.n_rejected == 0 and r.n_tests == 192
    np.testing.assert_array_equal(r.p_values, 1.0)


def test_z_test_known_p_value():
    # a 3 sigma difference: two-sided p = erfc(3 / sqrt 2) = 0.0026997960632601866
    sigma2 = 0.04
    r = M.z_test(img((1, 1, 1), 1.0 + 3 * math.sqrt(2 * sigma2)), img((1, 1, 1), sigma2),
                 img((1, 1, 1), 1.0), img((1, 1, 1), sigma2), correction="none")
    assert r.z[0, 0, 0] == pytest.approx(3.0)
    assert r.p_values[0, 0, 0] == pytest.approx(0.0026997960632601866, rel=1e-9)
    assert r.rejected[0, 0, 0]            # p < alpha = 0.01


def test_z_test_student_known_p_value():
    # t = 2 with 10 degrees of freedom: two-sided p = 0.0733880348 (tables)
    r = M.z_test(img((1, 1, 1), 2.0), img((1, 1, 1), 1.0), img((1, 1, 1), 0.0),
                 img((1, 1, 1), 0.0), img_dof=10, correction="none")
    assert r.p_values[0, 0, 0] == pytest.approx(0.0733880348, rel=1e-7)


def test_betainc_closed_forms():
    x = np.linspace(0.01, 0.99, 25)
    one = np.ones_like(x)
    np.testing.assert_allclose(M._betainc(one, one, x), x, rtol=1e-12)
    np.testing.assert_allclose(M._betainc(3.5 * one, one, x), x ** 3.5, rtol=1e-10)
    np.testing.assert_allclose(M._betainc(one, 2.5 * one, x), 1 - (1 - x) ** 2.5, rtol=1e-10)
    np.testing.assert_allclose(M._betainc(0.5 * one, 0.5 * one, x),
                               2 / np.pi * np.arcsin(np.sqrt(x)), rtol=1e-10)


def test_student_large_dof_approximation_is_close():
    t = np.linspace(0, 6, 61)
    for nu in (201.0, 1000.0):
        exact = M._betainc(np.full_like(t, nu / 2), np.full_like(t, 0.5), nu / (nu + t * t))
        np.testing.assert_allclose(M._student_two_sided(t, np.full_like(t, nu)), exact, rtol=0.03)


def test_z_test_single_outlier_is_found():
    rng = np.random.default_rng(RNG_SEED)
    ref = rng.random((64, 64, 3))
    var = np.full(ref.shape, 1e-4)
    x = ref.copy()
    x[10, 20, 1] += 10 * math.sqrt(2e-4)
    for corr in ("holm", "bonferroni", "sidak"):
        r = M.z_test(x, var, ref, var, correction=corr)
        assert not r.passed, corr
        assert r.n_rejected == 1 and r.rejected[10, 20, 1], corr
    assert M.z_test(x, var, ref, var, pass_fraction=0.999).passed
    # masking the outlier's pixel out leaves nothing to reject
    mask = np.ones((64, 64), bool)
    mask[10, 20] = False
    r = M.z_test(x, var, ref, var, mask=mask)
    assert r.passed and r.n_tests == 64 * 64 * 3 - 3 and r.p_values[10, 20, 1] == 1.0


def test_holm_rejects_more_than_bonferroni():
    # p = 0.001, 0.011, 0.02, 0.5 at alpha 0.05 with m = 4: Bonferroni (p <= 0.0125)
    # rejects 2, Holm (0.0125, 0.0167, 0.025, 0.05 in turn) rejects 3
    target = np.array([0.001, 0.011, 0.02, 0.5])
    z = np.array([_inverse_two_sided(p) for p in target]).reshape(1, 4, 1)
    zero, one = np.zeros_like(z), np.ones_like(z)
    kw = dict(alpha=0.05)
    b = M.z_test(z, one, zero, zero, correction="bonferroni", **kw)
    h = M.z_test(z, one, zero, zero, correction="holm", **kw)
    np.testing.assert_allclose(b.p_values.ravel(), target, rtol=1e-6)
    assert b.n_rejected == 2 and h.n_rejected == 3
    assert not b.passed and not h.passed


def test_sidak_threshold():
    # m = 3 values, alpha = 0.01: threshold 1 - 0.99^(1/3) = 0.0033445
    thr = 1 - 0.99 ** (1 / 3)
    for p, rejected in ((thr * 0.99, True), (thr * 1.01, False)):
        z = _inverse_two_sided(p)
        x = np.array([[[z, 0.0, 0.0]]])
        r = M.z_test(x, np.ones_like(x), np.zeros_like(x), np.zeros_like(x), correction="sidak")
        assert r.rejected[0, 0, 0] == rejected


def test_z_test_is_calibrated_under_the_null():
    """Family-wise: images drawn from the reference distribution fail at rate ~alpha."""
    rng = np.random.default_rng(RNG_SEED)
    alpha, trials, shape = 0.1, 400, (16, 16, 3)
    var = np.full(shape, 0.01)
    ref = np.full(shape, 0.5)
    fails = sum(not M.z_test(ref + rng.normal(0, 0.1, shape), var, ref, var * 0,
                             alpha=alpha).passed for _ in range(trials))
    # Holm on independent tests: P(fail) = 1 - (1 - alpha/m)^m = 0.0952; binomial sd 0.0147
    assert abs(fails / trials - 0.0952) < 0.045
    # per value, without correction, p-values are uniform
    big = (200, 200, 3)
    r = M.z_test(rng.normal(0, 1, big), np.ones(big), np.zeros(big), np.zeros(big),
                 correction="none", alpha=0.05)
    assert r.n_rejected / r.n_tests == pytest.approx(0.05, abs=0.003)
    assert np.mean(r.p_values < 0.5) == pytest.approx(0.5, abs=0.005)


def test_welch_dof_calibrates_estimated_variances():
    """With variances estimated from 5 runs the normal z-test over-rejects (t_4 tails);
    giving the degrees of freedom makes the rejection rate alpha again."""
    rng = np.random.default_rng(RNG_SEED)
    runs, shape = 5, (100, 100, 3)
    samples = rng.normal(0, 1, (runs, *shape))
    mean = samples.mean(0)
    var_of_mean = samples.var(0, ddof=1) / runs
    zero = np.zeros(shape)
    normal = M.z_test(mean, var_of_mean, zero, zero, correction="none")
    welch = M.z_test(mean, var_of_mean, zero, zero, correction="none", img_dof=runs - 1)
    # P(|t_4| > 2.5758) = 0.0617
    assert normal.n_rejected / normal.n_tests == pytest.approx(0.0617, abs=0.006)
    assert welch.n_rejected / welch.n_tests == pytest.approx(0.01, abs=0.003)


def test_z_test_zero_variance():
    x = np.zeros((2, 2, 3))
    y = x.copy()
    y[0, 0, 0] = 1e-3
    assert M.z_test(x, x, x, x).passed          # both exactly known and equal
    r = M.z_test(y, x, x, x, var_floor=0.0)      # exactly known and different
    assert r.p_values[0, 0, 0] == 0.0 and r.n_rejected == 1 and not r.passed
    assert np.isinf(r.z[0, 0, 0]) and r.z[0, 0, 0] > 0


def test_z_test_input_checks():
    a = img((2, 2, 3))
    with pytest.raises(ValueError, match="ref_var contains 1 negative"):
        b = a.copy()
        b[0, 0, 0] = -1
        M.z_test(a, a, a, b)
    with pytest.raises(ValueError, match=r"img_var \(2, 3, 3\)"):
        M.z_test(a, img((2, 3, 3)), a, a)
    with pytest.raises(ValueError, match="^img_mean contains"):
        b = a.copy()
        b[1, 1, 1] = np.nan
        M.z_test(b, a, a, a)
    with pytest.raises(ValueError, match="correction"):
        M.z_test(a, a, a, a, correction="fdr")
    with pytest.raises(ValueError, match="ref_dof"):
        M.z_test(a, a, a, a, ref_dof=0)


def _inverse_two_sided(p: float) -> float:
    """z with erfc(z / sqrt 2) = p, by bisection."""
    lo, hi = 0.0, 40.0
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if math.erfc(mid / math.sqrt(2)) > p else (lo, mid)
    return (lo + hi) / 2


# ---------------------------------------------------------------------------- files

def _write_exr(path, arr):
    import OpenEXR
    name = "RGB" if arr.ndim == 3 else "Y"
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {name: np.ascontiguousarray(arr, dtype=np.float32)}) as f:
        f.write(str(path))


def test_load_exr_round_trip(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    rgb = rng.random((5, 7, 3)).astype(np.float32)
    y = rng.random((5, 7)).astype(np.float32)
    _write_exr(tmp_path / "rgb.exr", rgb)
    _write_exr(tmp_path / "y.exr", y)
    np.testing.assert_array_equal(M.load_exr(tmp_path / "rgb.exr"), rgb)
    np.testing.assert_array_equal(M.load_exr(tmp_path / "y.exr"), y)
    with pytest.raises(FileNotFoundError, match="missing.exr"):
        M.load_exr(tmp_path / "missing.exr")


def test_load_reference_by_name_and_path(tmp_path, monkeypatch):
    rng = np.random.default_rng(RNG_SEED)
    mean = rng.random((4, 4, 3)).astype(np.float32)
    var = (rng.random((4, 4, 3)) * 1e-4).astype(np.float32)
    mask = np.ones((4, 4), np.float32)
    mask[0, 0] = 0
    _write_exr(tmp_path / "toy.exr", mean)
    _write_exr(tmp_path / "toy.var.exr", var)
    _write_exr(tmp_path / "toy.mask.exr", mask)
    info = {"scene": "toy", "variance_dof": 31,
            "files": {"mean": "toy.exr", "variance": "toy.var.exr", "valid_mask": "toy.mask.exr"}}
    (tmp_path / "toy.json").write_text(json.dumps(info))
    monkeypatch.setenv("PMINT_REFERENCE_DIR", str(tmp_path))
    for key in ("toy", "scenes/toy.xml", tmp_path / "toy.json", tmp_path / "toy.var.exr"):
        m, v, s = M.load_reference(key)
        np.testing.assert_array_equal(m, mean)
        np.testing.assert_array_equal(v, var)
        assert s["variance_dof"] == 31
    valid = M.reference_mask("toy")
    assert valid.dtype == bool and valid.sum() == 15 and not valid[0, 0]
    with pytest.raises(FileNotFoundError, match="no reference for 'nothing'"):
        M.load_reference("nothing")


def test_load_reference_rejects_non_finite(tmp_path, monkeypatch):
    mean = np.ones((2, 2, 3), np.float32)
    mean[1, 1, 2] = np.nan
    _write_exr(tmp_path / "bad.exr", mean)
    _write_exr(tmp_path / "bad.var.exr", np.zeros((2, 2, 3), np.float32))
    (tmp_path / "bad.json").write_text(json.dumps({"files": {"mean": "bad.exr",
                                                             "variance": "bad.var.exr"}}))
    monkeypatch.setenv("PMINT_REFERENCE_DIR", str(tmp_path))
    with pytest.raises(ValueError, match="reference mean of bad contains 1 NaN"):
        M.load_reference("bad")
