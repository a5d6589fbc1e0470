"""pmint.util: Dr.Jit helpers that keep kernels independent of counts and memory layout."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from pmint.util import arange, no_single_lane, uint32_from_numpy


def _kernels(fn):
    """IR hashes of the kernels ``fn`` launches."""
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory):
        dr.kernel_history_clear()
        fn()
        return tuple(h["hash"] for h in dr.kernel_history([dr.KernelType.JIT]))


def test_numpy_index_arrays_reach_kernels_in_one_alignment():
    """uint32_from_numpy (the irradiance cache's level indices): Dr.Jit maps numpy's memory,
    and a kernel loading it is compiled for the alignment found there, so the same kernel
    over numpy arrays at other offsets has other IR; copied into aligned memory it has one."""
    base = np.arange(1000, dtype=np.uint32)

    def kernel(make, off):
        a = make(base[off:off + 512])
        np.testing.assert_array_equal(a.numpy(), base[off:off + 512])
        return _kernels(lambda: dr.eval(a * 3 + 1))

    assert len({kernel(mi.UInt32, off) for off in range(8)}) > 1   # why it exists
    assert len({kernel(uint32_from_numpy, off) for off in range(8)}) == 1


def test_arange_of_any_start_and_step_runs_one_kernel():
    """util.arange: the indices of np.arange, with start and step opaque. Dr.Jit's strided
    arange bakes them in (every n // 4096-th photon of a volume map's pilot compiled a kernel
    per step), which the first assertion shows."""
    pts = mi.Float(np.arange(5000, dtype=np.float32))
    dr.eval(pts)

    def kernel(make, start, stop, step):
        return _kernels(lambda: dr.eval(dr.gather(mi.Float, pts, make(start, stop, step)) * 2))

    cases = [(0, 4000, 2), (0, 4500, 3), (7, 900, 1), (100, 5000, 13)]
    assert len({kernel(lambda a, b, s: dr.arange(mi.UInt32, a, b, s), *c) for c in cases}) > 1
    assert len({kernel(arange, *c) for c in cases}) == 1
    for a, b, s in cases + [(5, 6, 1), (7, 7, 1), (3, 2, 1), (0, 10, 4)]:
        np.testing.assert_array_equal(arange(a, b, s).numpy(), np.arange(a, b, s))
    with pytest.raises(ValueError, match="step"):
        arange(0, 10, 0)


def test_a_lone_lane_goes_in_twice_and_runs_the_kernels_of_two():
    """no_single_lane: a width-1 index array feeds kernels a broadcast scalar (other IR than
    the same kernel over two or more lanes); given twice, the lane runs the kernel of any
    width >= 2. Wider (and empty) arrays come back as they are."""
    data = dr.arange(mi.Float, 100) * 0.5
    dr.eval(data)

    def kernel(idx):
        out = dr.gather(mi.Float, data, idx) * 3.0 + 1.0
        return _kernels(lambda: dr.eval(out))

    lone = dr.compress(dr.arange(mi.UInt32, 100) == 37)
    assert dr.width(lone) == 1
    assert kernel(lone) != kernel(mi.UInt32([5, 9, 11]))                  # why it exists
    twice = no_single_lane(lone)
    np.testing.assert_array_equal(twice.numpy(), [37, 37])
    assert kernel(twice) == kernel(mi.UInt32([5, 9, 11]))
    three = mi.UInt32([1, 2, 3])
    assert no_single_lane(three) is three
    empty = dr.zeros(mi.UInt32, 0)
    assert dr.width(no_single_lane(empty)) == 0
