"""Small Dr.Jit helpers shared by pmint's modules."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


def concat(arrays: list):
    """Concatenate dynamic arrays of one type, including static-of-dynamic ones (Point3f, Color3f).

    Scatters at opaque offsets: ``dr.concat`` bakes each part's offset into its kernel,
    so a photon pass with a different number of records per bounce compiled new kernels
    every pass.
    """
    if not arrays:
        raise ValueError("concat: nothing to concatenate")
    if len(arrays) == 1:
        return arrays[0]
    tp = type(arrays[0])
    out = dr.empty(tp, sum(dr.width(a) for a in arrays))
    at = 0
    for a in arrays:
        w = dr.width(a)
        if w:
            dr.scatter(out, a, dr.arange(mi.UInt32, w) + dr.opaque(mi.UInt32, at))
        at += w
    dr.eval(out)
    return out


def gather(tp, source, index, active=True):
    """``dr.gather`` that keeps the type of ``source`` for static-of-dynamic arrays."""
    return dr.gather(tp, source, index, active)


def opaque_float(value: float) -> mi.Float:
    """A float that changes between passes without recompiling the kernels that read it."""
    return dr.opaque(mi.Float, float(value))


def opaque_uint(value: int) -> mi.UInt32:
    return dr.opaque(mi.UInt32, int(value))


def max_channel(x):
    """Largest spectral channel, per lane (Russian roulette and flux tests)."""
    return dr.max(x, axis=0)


def sync():
    """Wait for every launched kernel; call before reading a clock."""
    dr.eval()
    dr.sync_thread()
