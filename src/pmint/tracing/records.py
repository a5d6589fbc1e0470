"""Compact photon records: encode once when a photon is stored, decode inside the kernels.

Jensen's photon (2001, §5.2) is 20 bytes: position, shared-exponent power, quantised
direction. pmint's record is 24 bytes in RGB (20 in mono):

    position   3 x float32                                                      12 B
    flux       RGB: 3 x 9-bit mantissas + 5-bit shared exponent (RGB9E5's layout)
               relative to the map's ``flux_scale``; mono: float32               4 B
    wi         octahedral map (Cigolle et al. 2014), 2 x 16 bits                 4 B
    normal     octahedral, 2 x 10 bits | depth 11 bits | caustic flag 1 bit      4 B

Error bounds (tests/test_records.py checks them by brute force):

* flux: each channel c is stored as q 2^(e-40) S with q < 512 and the largest channel's q
  >= 256 where max(r,g,b) >= 2^-31 S, so there |c' - c| <= 2^-8 max(r,g,b) (one
  mantissa step), and below it |c' - c| <= 2^-39 S. The mantissa is rounded
  stochastically (floor(x + u), u a hash of the record's position and channel), so
  E[c'] = c: equal photon fluxes (what Russian roulette keeps) rounded to nearest would
  all round the same way, a bias of up to half a step relative to the largest channel
  (measured 8 % on a channel 1/100 of the largest). Photons below 2^-31 S (S >= 2^12 Φ/N,
  so below 2^-19 of a typical photon) lose mantissa bits gradually, still unbiased.
* wi: |wi' - wi| <= 2.2 h = 6.8e-5 (h = 2/(2^16 - 2) the grid step; ~4e-3 degrees).
* normal: |n' - n| <= 4.4e-3 (10 bits; the normals only enter side and edge tests with
  thresholds of 0, 0.5 and 0.7). The grid's centre line and axes are exact, so the normals of
  axis-aligned walls decode exactly.
* depth: exact up to DEPTH_MAX (2047 >= SAFETY_MAX_DEPTH = 1024); caustic: exact.

All functions are Dr.Jit-vectorised and may be called inside symbolic loops (the grid's
query callbacks).
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

#: Bits of each octahedral coordinate of the incident direction and of the normal.
WI_BITS = 16
NORMAL_BITS = 10
#: Depth field of the packed word (normal | depth | caustic).
DEPTH_BITS = 11
DEPTH_MAX = (1 << DEPTH_BITS) - 1
#: Shared-exponent flux: mantissa bits per channel and exponent bits.
MANTISSA_BITS = 9
EXPONENT_BITS = 5
#: Exponent e in [0, 31] stands for channels below 2^(e - EXPONENT_TOP) S.
EXPONENT_TOP = (1 << EXPONENT_BITS) - 1
#: Headroom of the flux scale above the emitted flux per photon path (see flux_scale_for).
SCALE_HEADROOM_BITS = 12


def record_bytes(channels: int) -> int:
    """Bytes of one stored record: position, flux, wi, normal|depth|caustic."""
    return 12 + 4 + 4 + 4 if channels in (1, 3) else 12 + 4 * channels + 4 + 4


# ---------------------------------------------------------------------- octahedral map

def _oct_scale(bits: int) -> float:
    # Codes 0 .. 2^bits - 2: an even count of steps, so that 0 (and ±1) decode exactly.
    return ((1 << bits) - 2) / 2.0


def oct_encode(v, bits: int) -> mi.UInt32:
    """Unit vector -> two ``bits``-bit octahedral coordinates packed into one UInt32
    (x in the low bits, y above it)."""
    v = mi.Vector3f(v)
    l1 = dr.abs(v.x) + dr.abs(v.y) + dr.abs(v.z)
    x, y, z = v.x / l1, v.y / l1, v.z / l1
    # The lower half folds onto the corners: (1 - |y|, 1 - |x|) with the signs of (x, y).
    fx = dr.select(z < 0, dr.mulsign(1.0 - dr.abs(y), x), x)
    fy = dr.select(z < 0, dr.mulsign(1.0 - dr.abs(x), y), y)
    s = _oct_scale(bits)
    qx = mi.UInt32(dr.clip(dr.round((fx + 1.0) * s), 0.0, 2.0 * s))
    qy = mi.UInt32(dr.clip(dr.round((fy + 1.0) * s), 0.0, 2.0 * s))
    return qx | (qy << bits)


def oct_decode(code, bits: int, shift: int = 0) -> mi.Vector3f:
    """Inverse of :func:`oct_encode` for the ``2 bits`` bits of ``code`` from bit ``shift``."""
    mask = (1 << bits) - 1
    c = mi.UInt32(code) >> shift if shift else mi.UInt32(code)
    s = _oct_scale(bits)
    x = mi.Float(c & mask) / s - 1.0
    y = mi.Float((c >> bits) & mask) / s - 1.0
    z = 1.0 - dr.abs(x) - dr.abs(y)
    t = dr.maximum(-z, 0.0)
    x = x - dr.mulsign(t, x)
    y = y - dr.mulsign(t, y)
    return dr.normalize(mi.Vector3f(x, y, z))


# ---------------------------------------------------------------------- normal | depth | caustic

def pack_normal_depth(n, depth, caustic) -> mi.UInt32:
    """Normal (20 bits), depth (11 bits, clamped to DEPTH_MAX) and the caustic flag (1 bit)."""
    d = dr.minimum(mi.UInt32(depth), DEPTH_MAX)
    return oct_encode(n, NORMAL_BITS) | (d << (2 * NORMAL_BITS)) | \
        dr.select(mi.Bool(caustic), mi.UInt32(1 << 31), mi.UInt32(0))


def unpack_normal(code) -> mi.Normal3f:
    return mi.Normal3f(oct_decode(code, NORMAL_BITS))


def unpack_depth(code) -> mi.UInt32:
    return (mi.UInt32(code) >> (2 * NORMAL_BITS)) & DEPTH_MAX


def unpack_caustic(code) -> mi.Bool:
    return (mi.UInt32(code) >> 31) != 0


# ---------------------------------------------------------------------- shared-exponent flux

def flux_scale_for(flux_per_path: float, headroom_bits: int = SCALE_HEADROOM_BITS) -> float:
    """The map's flux scale S: a power of two 2^headroom_bits above ``flux_per_path``
    (the largest channel of Φ_total / N). Russian roulette keeps the largest channel of a
    photon's flux at most that of its emission; the headroom covers BSDF weights above one
    and emitters that sample their emission unevenly. Larger channels are clamped (counted
    by :func:`flux_clamped`). (The irradiance cache passes its known largest value and a
    headroom of 1 bit: encode_flux holds channels below 511/512 of S.)"""
    if not (flux_per_path > 0 and math.isfinite(flux_per_path)):
        return 1.0
    return 2.0 ** (math.ceil(math.log2(flux_per_path)) + headroom_bits)


def _pow2(k) -> mi.Float:
    """2^k for integer k in [-126, 127] (mi.Int32), exactly, by building the float's bits."""
    return dr.reinterpret_array(mi.Float, mi.UInt32(mi.Int32(k) + 127) << 23)


def _dither(key, channel: int) -> mi.Float:
    """A uniform number in [0, 1) from a 32-bit key and a channel (a hash: deterministic)."""
    h = mi.UInt32(key) ^ mi.UInt32(0x9E3779B9 * (channel + 1) & 0xFFFFFFFF)
    h = (h ^ (h >> 16)) * 0x7FEB352D
    h = (h ^ (h >> 15)) * 0x846CA68B
    h = h ^ (h >> 16)
    return mi.Float(h >> 8) * (1.0 / (1 << 24))


def position_key(p) -> mi.UInt32:
    """A 32-bit key of a position's bits (the dither's seed: the same record, the same key)."""
    b = lambda c: dr.reinterpret_array(mi.UInt32, mi.Float(c))
    p = mi.Point3f(p)
    return b(p.x) * 0x27D4EB2D ^ b(p.y) * 0x165667B1 ^ b(p.z)


def encode_flux(flux, scale, key=None):
    """Spectrum -> stored flux: RGB as one UInt32 (shared exponent relative to ``scale``, an
    opaque mi.Float or python float), mono as float32 unchanged. ``key``: the dither seed
    per record (None: round to nearest)."""
    if dr.size_v(mi.Spectrum) == 1:
        return mi.Float(flux[0])
    inv = 1.0 / scale if isinstance(scale, (int, float)) else dr.rcp(scale)
    lim = float((1 << MANTISSA_BITS) - 1)
    top = lim / (1 << MANTISSA_BITS)
    c = [dr.minimum(dr.maximum(mi.Float(flux[i]) * inv, 0.0), top) for i in range(3)]
    m = dr.maximum(dr.maximum(c[0], c[1]), c[2])
    # Shared exponent: the smallest e with m < 2^(e - TOP), from m's float exponent; one more
    # where m's mantissa would round past the largest code (so that every code is reachable
    # by the dithered rounding from both sides: unbiased).
    fexp = mi.Int32(dr.reinterpret_array(mi.UInt32, m) >> 23) - 127   # floor(log2 m)
    e = dr.clip(fexp + 1 + EXPONENT_TOP, 0, EXPONENT_TOP)
    inv_step = _pow2(EXPONENT_TOP + MANTISSA_BITS - e)      # 1 / (one mantissa unit)
    bump = (m * inv_step > lim) & (e < EXPONENT_TOP)
    e = dr.select(bump, e + 1, e)
    inv_step = dr.select(bump, inv_step * 0.5, inv_step)
    q = []
    for i in range(3):
        u = 0.5 if key is None else _dither(key, i)
        q.append(mi.UInt32(dr.clip(dr.floor(c[i] * inv_step + u), 0.0, lim)))
    return q[0] | (q[1] << MANTISSA_BITS) | (q[2] << (2 * MANTISSA_BITS)) | \
        (mi.UInt32(e) << (3 * MANTISSA_BITS))


def decode_flux(code, scale) -> mi.Spectrum:
    """Inverse of :func:`encode_flux` (``scale`` an opaque mi.Float or python float)."""
    if dr.size_v(mi.Spectrum) == 1:
        return mi.Spectrum(mi.Float(code))
    c = mi.UInt32(code)
    mask = (1 << MANTISSA_BITS) - 1
    e = mi.Int32(c >> (3 * MANTISSA_BITS))
    step = _pow2(e - EXPONENT_TOP - MANTISSA_BITS) * scale
    return mi.Spectrum(mi.Float(c & mask) * step,
                       mi.Float((c >> MANTISSA_BITS) & mask) * step,
                       mi.Float((c >> (2 * MANTISSA_BITS)) & mask) * step)


def flux_clamped(flux, scale) -> mi.Bool:
    """Records whose largest channel exceeds what the scale can hold (clamped on encoding)."""
    if dr.size_v(mi.Spectrum) == 1:
        return dr.zeros(mi.Bool, dr.width(flux))
    lim = (1 << MANTISSA_BITS) - 1
    return dr.max(flux, axis=0) > lim / (1 << MANTISSA_BITS) * scale
