"""Which Mitsuba variants pmint runs on, and the refusal for the others."""
from __future__ import annotations

import mitsuba as mi

#: Variants whose kernels pmint is written and tested for.
SUPPORTED = ("llvm_ad_rgb", "llvm_ad_mono", "cuda_ad_rgb", "cuda_ad_mono",
             "llvm_rgb", "llvm_mono", "cuda_rgb", "cuda_mono")


class UnsupportedVariantError(RuntimeError):
    """pmint's integrators cannot run on the active Mitsuba variant."""


def why_unsupported(variant: str | None) -> str | None:
    """The reason pmint refuses ``variant``, or None when it is supported."""
    if variant is None:
        return "no Mitsuba variant is set (call mi.set_variant('llvm_ad_rgb') first)"
    if variant.startswith("scalar"):
        return (f"variant '{variant}' is scalar; pmint's integrators are vectorized Dr.Jit "
                "kernels (photon tracing, sorting, grid queries) and need an llvm_* or cuda_* variant")
    if "polarized" in variant:
        return (f"variant '{variant}' is polarized; pmint's photons carry unpolarized flux "
                "(Stokes vectors are not tracked), use the matching unpolarized variant")
    if "spectral" in variant:
        return (f"variant '{variant}' is spectral; pmint's density estimates add photons of "
                "different wavelengths and would need wavelengths shared per pass, which is not "
                "implemented: use an *_rgb or *_mono variant")
    if variant not in SUPPORTED:
        return f"variant '{variant}' is not one pmint supports ({', '.join(SUPPORTED)})"
    return None


def require_supported() -> str:
    """Return the active variant or raise :class:`UnsupportedVariantError`."""
    variant = mi.variant()
    reason = why_unsupported(variant)
    if reason:
        raise UnsupportedVariantError("pmint: " + reason)
    if variant.startswith("llvm"):
        from .llvm import require_working_llvm
        require_working_llvm()
    return variant
