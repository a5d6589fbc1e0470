"""Image error metrics, a per-pixel statistical test, and pmint's reference images.

Everything works on numpy arrays of shape HxWxC (or HxW); ``mi.TensorXf``,
``mi.Bitmap`` and anything else ``np.asarray`` understands are accepted too.
Inputs are checked, not repaired: a NaN or Inf in an input raises ``ValueError``
naming that input, and so does a shape mismatch (naming both shapes). The
formulas never divide by zero, so finite inputs give finite results.

References (``reference_renders/<scene>.exr``, made by ``tools/make_reference.py``)
are the mean of several independent Mitsuba renders, stored with the per-pixel
variance of that mean (``<scene>.var.exr``) and a JSON sidecar describing how
they were made::

    mean, var, info = load_reference("cornell-box")
    result = z_test(img, img_var, mean, var, ref_dof=info["variance_dof"])
    assert result, result          # result.passed; str(result) summarises
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "rmse", "relmse", "mean_abs_rel_error", "region_mean",
    "z_test", "ZTestResult",
    "load_exr", "load_reference", "reference_mask", "reference_dir",
]


# ---------------------------------------------------------------------------- input checks

def _image(x, name: str) -> np.ndarray:
    """x as a float64 HxW or HxWxC array; ValueError if it is not finite."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim not in (2, 3):
        raise ValueError(f"{name}: expected an HxW or HxWxC image, got shape {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name} contains {int(bad.sum())} NaN/Inf value(s) (first at {first})")
    return a


def _same_shape(**arrays: np.ndarray) -> None:
    shapes = {k: v.shape for k, v in arrays.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError("shape mismatch: " + ", ".join(f"{k} {s}" for k, s in shapes.items()))


def _pair(img, ref) -> tuple[np.ndarray, np.ndarray]:
    a, b = _image(img, "img"), _image(ref, "ref")
    _same_shape(img=a, ref=b)
    return a, b


def _check_eps(eps: float) -> float:
    eps = float(eps)
    if not (eps > 0 and math.isfinite(eps)):
        raise ValueError(f"eps must be a positive finite number, got {eps}")
    return eps


# ---------------------------------------------------------------------------- error metrics

def _pixel_mask(mask, pixels, param: str, what: str, against: str) -> np.ndarray:
    """A HxW boolean mask from booleans or 0/1 values; ValueError naming ``param`` otherwise."""
    m = np.asarray(mask)
    if m.shape != pixels:
        raise ValueError(f"shape mismatch: {what} {m.shape} vs {against} pixels {pixels}")
    if m.dtype != bool:
        if not np.isin(m, (0, 1)).all():
            raise ValueError(f"{param}: a non-boolean mask must contain only 0 and 1")
        m = m.astype(bool)
    return m


def rmse(img, ref) -> float:
    """Root mean squared error, sqrt(mean((img - ref)^2)), over all pixels and channels."""
    a, b = _pair(img, ref)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def relmse(img, ref, eps: float = 1e-2) -> float:
    """Relative MSE, mean((img - ref)^2 / (ref^2 + eps)) (Rousselle et al. 2011); eps > 0
    keeps dark pixels from dominating."""
    a, b = _pair(img, ref)
    return float(np.mean((a - b) ** 2 / (b * b + _check_eps(eps))))


def mean_abs_rel_error(img, ref, eps: float = 1e-2) -> float:
    """Mean absolute relative error, mean(|img - ref| / (|ref| + eps)), eps > 0."""
    a, b = _pair(img, ref)
    return float(np.mean(np.abs(a - b) / (np.abs(b) + _check_eps(eps))))


def region_mean(img, region):
    """Mean of `img` over a region, per channel (an array of C values for HxWxC,
    a float for HxW).

    `region` is either a tuple of slices over (rows, columns), e.g.
    ``np.s_[10:20, 30:40]``, or an HxW mask: booleans, or numbers that are all
    0 or 1 (such as :func:`reference_mask`'s output or a mask EXR)."""
    a = _image(img, "img")
    if isinstance(region, (slice, tuple)):
        sl = region if isinstance(region, tuple) else (region,)
        if len(sl) > 2 or not all(isinstance(s, slice) for s in sl):
            raise ValueError("region: a slice region is at most two slices (rows, columns), "
                             f"got {region!r}")
        values = a[sl].reshape(-1, *a.shape[2:])
    else:
        values = a[_pixel_mask(region, a.shape[:2], "region", "region mask", "img")]
    if values.shape[0] == 0:
        raise ValueError("region: selects no pixels")
    mean = values.mean(axis=0)
    return float(mean) if a.ndim == 2 else mean


# ---------------------------------------------------------------------------- z-test

@dataclass(frozen=True)
class ZTestResult:
    """Outcome of :func:`z_test`. ``bool(result)`` is ``result.passed``."""
    p_values: np.ndarray   # two-sided p-value per value (1 where not tested)
    z: np.ndarray          # signed statistic (img - ref) / sqrt(img_var + ref_var)
    rejected: np.ndarray   # values whose null hypothesis "same mean" is rejected
    passed: bool           # rejected fraction within the allowed one
    alpha: float           # family-wise significance level
    correction: str
    n_tests: int
    n_rejected: int
    min_p: float

    def __bool__(self) -> bool:
        return self.passed

    def __str__(self) -> str:
        verdict = "passed" if self.passed else "FAILED"
        return (f"z-test {verdict}: {self.n_rejected} of {self.n_tests} values rejected "
                f"(alpha {self.alpha}, {self.correction}), min p-value {self.min_p:.3g}, "
                f"max |z| {float(np.max(np.abs(self.z))) if self.z.size else 0.0:.2f}")


def z_test(img_mean, img_var, ref_mean, ref_var, alpha: float = 0.01,
           correction: str = "holm", img_dof=None, ref_dof=None, mask=None,
           pass_fraction: float = 1.0, var_floor: float = 1e-10) -> ZTestResult:
    """Per-pixel test of "the image and the reference have the same expected value".

    The inputs are two images' per-pixel means and the variances *of those means*
    (per-sample variance / sample count; what ``load_reference`` returns), all of
    one shape. The statistic is z = (img - ref) / sqrt(img_var + ref_var) with a
    two-sided p-value, computed per value (pixel and channel).

    Like Mitsuba's render tests (Z-test against a reference with a variance image,
    Sidak-corrected), the test is run on every value at once and the significance
    level is corrected for the number of tests m: ``correction`` is ``"holm"``
    (default; Holm-Bonferroni step-down), ``"bonferroni"`` (reject p <= alpha/m),
    ``"sidak"`` (p <= 1 - (1 - alpha)^(1/m), Mitsuba's) or ``"none"`` (p <= alpha,
    for per-pixel maps). The three corrected variants decide pass/fail identically
    for ``pass_fraction=1``; they differ in which values they reject. The image
    passes when the fraction of values *not* rejected is at least ``pass_fraction``
    (Mitsuba's test_render uses 0.9975 of pixels).

    Variances estimated from few runs make z heavier-tailed than a normal: give
    their degrees of freedom (``ref_dof = sidecar["variance_dof"]``, runs - 1) and
    the test becomes Welch's t-test (Welch-Satterthwaite degrees of freedom per
    value, Student-t p-values); None means known variance (normal).

    ``mask`` (HxW, bool or 0/1) restricts the test to some pixels, e.g.
    ``reference_mask(scene)``. ``var_floor`` (absolute, on img_var + ref_var)
    keeps pixels where both variances are zero (black background, directly seen
    constant emitters) from failing on float rounding; raise it for images
    with such pixels at large values.
    """
    a, va = _image(img_mean, "img_mean"), _image(img_var, "img_var")
    b, vb = _image(ref_mean, "ref_mean"), _image(ref_var, "ref_var")
    _same_shape(img_mean=a, img_var=va, ref_mean=b, ref_var=vb)
    for name, v in (("img_var", va), ("ref_var", vb)):
        if (v < 0).any():
            raise ValueError(f"{name} contains {int((v < 0).sum())} negative value(s)")
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not 0 <= pass_fraction <= 1:
        raise ValueError(f"pass_fraction must be in [0, 1], got {pass_fraction}")
    if not var_floor >= 0:
        raise ValueError(f"var_floor must be >= 0, got {var_floor}")
    for name, d in (("img_dof", img_dof), ("ref_dof", ref_dof)):
        if d is not None and not float(d) > 0:
            raise ValueError(f"{name} must be positive (or None for a known variance), got {d}")

    tested = np.ones(a.shape, bool)
    if mask is not None:
        m = _pixel_mask(mask, a.shape[:2], "mask", "mask", "img_mean")
        tested = np.broadcast_to(m if a.ndim == 2 else m[..., None], a.shape).copy()

    v = va + vb
    if var_floor > 0:
        z = (a - b) / np.sqrt(np.maximum(v, var_floor))
    else:   # exactly known values: z = 0 if equal, +-inf otherwise
        z = np.divide(a - b, np.sqrt(v), where=v > 0,
                      out=np.where(a == b, 0.0, np.copysign(np.inf, a - b)))
    z = np.where(tested, z, 0.0)
    if img_dof is None and ref_dof is None:
        p = _normal_two_sided(np.abs(z))
    else:
        # Welch-Satterthwaite: nu = (va + vb)^2 / (va^2/nu_a + vb^2/nu_b)
        den = np.zeros_like(v)
        if img_dof is not None:
            den += va * va / float(img_dof)
        if ref_dof is not None:
            den += vb * vb / float(ref_dof)
        nu = np.divide(v * v, den, out=np.full_like(v, np.inf), where=den > 0)
        p = _student_two_sided(np.abs(z), nu)
    p = np.where(tested, p, 1.0)

    n = int(tested.sum())
    rejected = np.zeros(a.shape, bool)
    if n:
        pt = p[tested]
        if correction == "bonferroni":
            rej = pt <= alpha / n
        elif correction == "sidak":
            rej = pt <= -math.expm1(math.log1p(-alpha) / n)
        elif correction == "none":
            rej = pt <= alpha
        elif correction == "holm":
            order = np.argsort(pt, kind="stable")
            ok = pt[order] <= alpha / (n - np.arange(n))
            k = n if ok.all() else int(np.argmin(ok))    # first hypothesis kept
            rej = np.zeros(n, bool)
            rej[order[:k]] = True
        else:
            raise ValueError("correction must be 'holm', 'bonferroni', 'sidak' or 'none', "
                             f"got {correction!r}")
        rejected[tested] = rej
    n_rej = int(rejected.sum())
    passed = (1.0 - n_rej / n if n else 1.0) >= pass_fraction
    return ZTestResult(p_values=p, z=z, rejected=rejected, passed=bool(passed),
                       alpha=float(alpha), correction=correction, n_tests=n,
                       n_rejected=n_rej, min_p=float(p[tested].min()) if n else 1.0)


_erfc = np.frompyfunc(math.erfc, 1, 1)
_lgamma = np.frompyfunc(math.lgamma, 1, 1)


def _normal_two_sided(z: np.ndarray) -> np.ndarray:
    """P(|N(0,1)| >= z) = erfc(z / sqrt 2)."""
    return _erfc(z / math.sqrt(2.0)).astype(np.float64)


def _student_two_sided(t: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """P(|T_nu| >= t): I_{nu/(nu+t^2)}(nu/2, 1/2) for nu <= 200; above, the normal tail
    at z = sqrt((nu - 2/3 + 1/(10 nu)) ln(1 + t^2/nu)) (Gaver and Kafadar 1984),
    within 3% relative for |t| <= 8 (the continued fraction slows as nu grows)."""
    t, nu = np.asarray(t, np.float64), np.asarray(nu, np.float64)
    out = _normal_two_sided(t)
    big = np.isfinite(nu) & (nu > 200)
    if big.any():
        n = nu[big]
        z = np.sqrt((n - 2 / 3 + 1 / (10 * n)) * np.log1p(t[big] ** 2 / n))
        out[big] = _normal_two_sided(z)
    small = nu <= 200
    if small.any():
        tt, nn = t[small], nu[small]
        out[small] = _betainc(nn / 2, np.full_like(nn, 0.5), nn / (nn + tt * tt))
    return out


def _betainc(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Regularised incomplete beta I_x(a, b), elementwise: the continued fraction of
    Numerical Recipes (sec. 6.4) by the modified Lentz method, using
    I_x(a, b) = 1 - I_{1-x}(b, a) where it converges faster."""
    a, b, x = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (a, b, x)))
    flip = x > (a + 1) / (a + b + 2)
    a, b, x = np.where(flip, b, a), np.where(flip, a, b), np.where(flip, 1 - x, x)
    with np.errstate(divide="ignore"):
        log_front = (a * np.log(x) + b * np.log1p(-x) - np.log(a)
                     - (_lgamma(a) + _lgamma(b) - _lgamma(a + b)).astype(np.float64))
    tiny, eps = 1e-300, 1e-15
    c = np.ones_like(x)
    d = 1 - (a + b) * x / (a + 1)
    d = 1 / np.where(np.abs(d) < tiny, tiny, d)
    f = d.copy()
    for m in range(1, 2000):
        for num in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                    -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1 + num * d
            d = 1 / np.where(np.abs(d) < tiny, tiny, d)
            c = 1 + num / c
            c = np.where(np.abs(c) < tiny, tiny, c)
            f *= c * d
        if np.all(np.abs(c * d - 1) < eps):
            break
    res = np.exp(log_front) * f
    res = np.where(x <= 0, 0.0, res)
    return np.clip(np.where(flip, 1 - res, res), 0.0, 1.0)


# ---------------------------------------------------------------------------- files

def load_exr(path) -> np.ndarray:
    """An OpenEXR image as float32: HxWx3 for RGB, HxWx4 for RGBA, HxW for one channel."""
    import OpenEXR
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such EXR file: {path}")
    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        for key in ("RGB", "RGBA", "Y"):
            if key in channels:
                return np.array(channels[key].pixels, dtype=np.float32)
        if len(channels) == 1:
            return np.array(next(iter(channels.values())).pixels, dtype=np.float32)
    raise ValueError(f"{path}: expected RGB, RGBA or one channel, found {sorted(channels)}")


def reference_dir() -> Path:
    """The folder of reference renders: $PMINT_REFERENCE_DIR, else the bundled references
    (the checkout's reference_renders/, or the installed wheel's copy: pmint.scenes)."""
    from .scenes import references_dir
    return references_dir()


def _sidecar_path(scene) -> Path:
    """Sidecar JSON for a scene name ('cornell-box'), a scene file ('scenes/x.xml') or a
    reference file (a .json, or a .exr / .var.exr / .mask.exr beside it)."""
    p = Path(scene)
    if p.suffix == ".xml" or (p.suffix == "" and len(p.parts) == 1):
        return reference_dir() / f"{p.stem if p.suffix else p.name}.json"
    name = p.name
    for suffix in (".var.exr", ".mask.exr", ".exr", ".json"):
        if name.endswith(suffix):
            return p.with_name(name[: -len(suffix)] + ".json")
    if p.suffix == "":
        return p.with_name(name + ".json")     # folder/scene-name
    raise ValueError(f"not a scene name, scene file or reference file: {scene!r}")


def load_reference(scene) -> tuple[np.ndarray, np.ndarray, dict]:
    """(mean, variance of the mean, sidecar) of a reference render, both images
    HxWx3 float32. `scene` is a scene name ('cornell-box'), a scene file
    ('scenes/cornell-box.xml') or a path to the reference's .json or .exr."""
    js = _sidecar_path(scene)
    if not js.is_file():
        raise FileNotFoundError(f"no reference for {scene!r}: {js} does not exist "
                                f"(make it with tools/make_reference.py)")
    info = json.loads(js.read_text())
    files = info.get("files", {})
    mean = load_exr(js.parent / files.get("mean", js.stem + ".exr"))
    var = load_exr(js.parent / files.get("variance", js.stem + ".var.exr"))
    _image(mean, f"reference mean of {js.stem}")
    _image(var, f"reference variance of {js.stem}")
    _same_shape(mean=mean, variance=var)
    return mean, var, info


def reference_mask(scene) -> np.ndarray:
    """HxW booleans: where the reference of `scene` is valid (all True unless its
    sidecar names a valid_mask, as light-traced references do)."""
    js = _sidecar_path(scene)
    info = json.loads(js.read_text())
    name = info.get("files", {}).get("valid_mask")
    if name:
        return load_exr(js.parent / name) > 0.5
    return np.ones(load_exr(js.parent / info["files"]["mean"]).shape[:2], bool)
