"""Small Dr.Jit helpers shared by pmint's modules."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


def concat(arrays: list):
    """Concatenate dynamic arrays of one type, including static-of-dynamic ones (Point3f, Color3f)."""
    if not arrays:
        raise ValueError("concat: nothing to concatenate")
    first = arrays[0]
    if len(arrays) == 1:
        return first
    tp = type(first)
    if dr.depth_v(tp) > 1:
        return tp(*[concat([a[i] for a in arrays]) for i in range(dr.size_v(tp))])
    return dr.concat(list(arrays))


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
