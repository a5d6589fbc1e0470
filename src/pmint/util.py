"""Small Dr.Jit helpers shared by pmint's modules."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np


def concat(arrays: list, copy: bool = False):
    """Concatenate dynamic arrays of one type, including static-of-dynamic ones (Point3f, Color3f).

    Scatters at opaque offsets: ``dr.concat`` bakes each part's offset into its kernel,
    so a photon pass with a different number of records per bounce compiled new kernels
    every pass. ``copy``: a single part is copied by the same kernel too (else returned),
    so a caller runs the same kernels whatever the number of parts.
    """
    if not arrays:
        raise ValueError("concat: nothing to concatenate")
    if len(arrays) == 1 and not copy:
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


def channel_mean(s) -> mi.Float:
    """The mean over colour channels, per lane, written out: Dr.Jit's ``dr.mean(s, axis=0)``
    bakes the lane count into the kernel as a literal (measured, drjit 1.5), so every
    wavefront or batch size compiled a kernel of its own."""
    c = dr.size_v(mi.Spectrum)
    out = s[0]
    for i in range(1, c):
        out = out + s[i]
    return out / c


def no_single_lane(idx: mi.UInt32) -> mi.UInt32:
    """Lane indices ``idx`` with a lone lane given twice: Dr.Jit compiles a width-1 input as
    a broadcast scalar, a second variant of every kernel it feeds, met by chance where one
    lane is left (one photon alive, one k-NN query still open). The copy is built on the
    host (no kernel of its own); what it may do is the caller's to say: be weighted 0, be
    masked off, or write the same value twice."""
    if dr.width(idx) == 1:
        i = int(idx[0])
        return mi.UInt32([i, i])
    return idx


def uint32_from_numpy(a) -> mi.UInt32:
    """A numpy integer array as ``mi.UInt32`` in 64-byte aligned memory. Dr.Jit maps numpy's
    memory without a copy and compiles a kernel's loads with the alignment it finds there
    (``align 1`` or ``align 32`` in the IR), so arrays at other offsets of numpy's heap gave
    the same kernel another IR (a kernel compiled again in the next render)."""
    a = np.asarray(a, dtype=np.uint32).reshape(-1)
    buf = np.empty(a.size + 16, dtype=np.uint32)
    off = (-buf.ctypes.data % 64) // 4
    out = buf[off:off + a.size]
    out[...] = a
    return mi.UInt32(out)


def arange(start: int, stop: int, step: int = 1) -> mi.UInt32:
    """``dr.arange(mi.UInt32, start, stop, step)`` with ``start`` and ``step`` opaque: Dr.Jit
    bakes them into the kernels that compute the indices as literals, so a step that follows
    a photon count (every n // 4096-th photon) compiled a kernel in each render where the
    count crossed a multiple of 4096."""
    if step < 1:
        raise ValueError(f"arange(): `step` must be >= 1, got {step!r}")
    count = max(0, -(-(stop - start) // step))
    if count == 0:
        return dr.zeros(mi.UInt32, 0)
    return dr.arange(mi.UInt32, count) * dr.opaque(mi.UInt32, step) + dr.opaque(mi.UInt32, start)
