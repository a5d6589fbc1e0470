"""Machinery shared by pmint's integrators: film and camera rays, RNG, specular chains."""
from __future__ import annotations


import drjit as dr
import mitsuba as mi

from ..util import no_single_lane
from ..variants import require_supported


def seed_hash(*values: int) -> int:
    """Mix integers into a 32-bit seed (derived seeds for the passes of one render)."""
    h = 0x811C9DC5
    for v in values:
        for byte in int(v & 0xFFFFFFFFFFFFFFFF).to_bytes(8, "little"):
            h = ((h ^ byte) * 0x01000193) & 0xFFFFFFFF
    return h


class RNG:
    """PCG32 streams for a batch, with the next_1d/next_2d interface of mi.Sampler."""

    def __init__(self, n: int, seed: int):
        # Opaque seeds: a literal would give every pass its own kernel (recompiled each time).
        self.pcg = mi.PCG32(n, initstate=dr.opaque(mi.UInt64, seed_hash(seed, 1) << 16 | 0x9B),
                            initseq=dr.opaque(mi.UInt64, seed_hash(seed, 2)))
        # Materialised: a later gather (take) from the lazy arange-based state would bake
        # the batch size into its kernel, one new kernel per batch size.
        dr.eval(self.pcg.state, self.pcg.inc)

    def take(self, idx) -> "RNG":
        """The streams of lanes ``idx`` (for compacted wavefronts)."""
        out = RNG.__new__(RNG)
        out.pcg = mi.PCG32(self.pcg)
        out.pcg.state = dr.gather(mi.UInt64, self.pcg.state, idx)
        out.pcg.inc = dr.gather(mi.UInt64, self.pcg.inc, idx)
        return out

    def next_1d(self, active=True):
        return self.pcg.next_float32()

    def next_2d(self, active=True):
        return mi.Point2f(self.pcg.next_float32(), self.pcg.next_float32())


class Film:
    """One pass of camera samples on a sensor's film (one sample per pixel per pass)."""

    def __init__(self, sensor: mi.Sensor):
        self.sensor = sensor
        self.film = sensor.film()
        self.size = self.film.crop_size()
        self.n_pixels = int(self.size[0] * self.size[1])
        if self.film.sample_border():
            raise ValueError("pmint: films with sample_border=true are not supported")

    def camera_rays(self, seed: int, pass_index: int, spp: int = 1):
        """``spp`` rays per pixel; returns (sampler, ray, weight, pixel position).

        Pass ``pass_index`` seeds the sampler, so passes are independent and
        reproducible whatever the number of passes a render is split into.
        """
        sampler = self.sensor.sampler().clone()
        level = mi.log_level()
        mi.set_log_level(mi.LogLevel.Error)   # (its warning that it rounds: handled below)
        try:
            sampler.set_sample_count(spp)
        finally:
            mi.set_log_level(level)
        if sampler.sample_count() != spp:
            # The sensor's sampler takes only some counts (stratified and ldsampler: squares
            # or powers of two, ...) and rounded this one: this pass's samples are
            # independent ones (e.g. photonmapper's (K - 1) spp emission-only rays).
            sampler = mi.load_dict({"type": "independent", "sample_count": spp})
        sampler.set_samples_per_wavefront(spp)
        sampler.seed(dr.opaque(mi.UInt32, seed_hash(seed, pass_index, 0xCA3E)), self.n_pixels * spp)
        ray, weight, pos = _sample_rays(self.sensor, sampler, spp)
        return sampler, ray, weight, pos

    def new_block(self):
        self.film.prepare([])
        return self.film.create_block()

    def put(self, block, pos, value, weight: float = 1.0, per_pixel: int = 1):
        """Splat camera-sample values into ``block`` (weight 1; 0 adds to the value channels
        only, for extra samples of one term of a pixel's estimate). ``per_pixel``: the lanes
        come in runs of that many samples of one pixel (:meth:`camera_rays`' order).

        With a box filter every sample splats at its pixel, so a pixel's run is summed first
        (:func:`sum_runs`) and written by one lane: the same sum in a fixed order. Several
        lanes of one pixel in one splat are atomic adds whose order depends on which thread
        ran which part of the kernel, and a run split across two of them made the
        photonmapper's emission samples ((K - 1) spp per pixel) differ from run to run at a
        fixed seed (3.8e-6 of pixel values in 13 of 15 renders at 64² 8 spp, 2 threads).
        Other filters splat each sample at its own position (Mitsuba's order-dependent sums).
        """
        rgb = _to_rgb(value)
        channels = [rgb.x, rgb.y, rgb.z]
        if per_pixel > 1 and self.film.rfilter().is_box_filter():
            lanes = dr.width(pos.x)
            channels, first = sum_runs(channels, lanes, per_pixel)
            pos = dr.gather(type(pos), pos, first)
            # (opaque: the weight, per_pixel x weight, is not baked into the kernel)
            w = dr.opaque(mi.Float, weight * per_pixel)
        else:
            w = mi.Float(weight)
        channels += [w, w] if mi.has_flag(self.film.flags(), mi.FilmFlags.Alpha) else [w]
        block.put(pos, channels)

    def develop(self, block):
        self.film.put_block(block)
        return self.film.develop()


def sum_runs(arrays, lanes: int, run: int):
    """Sums of consecutive runs of ``run`` lanes of each of ``arrays`` (``lanes`` wide; a
    one-lane array counts as that value on every lane), each run added in lane order, and
    the first lane of each run: (sums, first). One symbolic loop over an opaque ``run``,
    unlike ``dr.block_sum``, whose kernel has the run length in it (one kernel per spp)."""
    if run < 1 or lanes % run:
        raise ValueError(f"sum_runs(): {lanes} lanes are not runs of {run}")
    n = lanes // run
    count = dr.opaque(mi.UInt32, run)
    first = dr.arange(mi.UInt32, n) * count
    state = (mi.UInt32(0), dr.full(mi.Bool, True, n)) + tuple(dr.zeros(mi.Float, n) for _ in arrays)

    def body(j, active, *acc):
        at = first + j
        acc = tuple(a + (x if dr.width(x) == 1 else dr.gather(mi.Float, x, at))
                    for a, x in zip(acc, arrays))
        j = j + 1
        return (j, j < count) + acc

    labels = ("j", "active") + tuple(f"sum{i}" for i in range(len(arrays)))
    _, _, *sums = while_active(state, body, labels, "pmint runs per pixel")
    return list(sums), first


def _to_rgb(value):
    if mi.is_monochromatic:
        return mi.Color3f(value[0])
    return value


def _sample_rays(sensor: mi.Sensor, sampler: mi.Sampler, spp: int = 1):
    """Primary rays, ``spp`` per pixel (as Mitsuba's ADIntegrator.sample_rays)."""
    film = sensor.film()
    w, h = (int(c) for c in film.crop_size())
    idx = dr.arange(mi.UInt32, w * h * spp) // dr.opaque(mi.UInt32, spp)  # no kernel per spp
    pix = mi.Vector2f(mi.Vector2u(idx % w, idx // w))
    pos_f = pix + sampler.next_2d()
    adjusted = pos_f / mi.ScalarVector2f(w, h)
    aperture = sampler.next_2d() if sensor.needs_aperture_sample() else mi.Point2f(0.5)
    t = mi.Float(sensor.shutter_open())
    if sensor.shutter_open_time() > 0:
        t += sampler.next_1d() * sensor.shutter_open_time()
    ray, weight = sensor.sample_ray_differential(time=t, sample1=0.0, sample2=adjusted,
                                                 sample3=aperture)
    # With a box filter, splat at the pixel itself (Mitsuba does the same).
    splat = (pix if film.rfilter().is_box_filter() else pos_f) + mi.Vector2f(film.crop_offset())
    return ray, weight, splat


def accumulator(tp, n: int):
    """A zero array that scatters write into: materialised (opaque), since scattering into
    a literal bakes its size into the kernel (one new kernel per batch size)."""
    out = dr.zeros(tp, n)
    dr.make_opaque(out)
    return out


def compact(mask):
    """(indices where ``mask`` holds, lane weights): ``dr.compress`` padded to >= 2 lanes.

    Dr.Jit compiles width-1 inputs as broadcast scalars, a second variant of every kernel
    met by chance when one lane is left; the pad is a copy of the lane with weight 0.
    """
    idx = dr.compress(mask)
    n = dr.width(idx)
    if n == 1:
        return no_single_lane(idx), mi.Float([1.0, 0.0])   # host arrays: no kernel of their own
    w = dr.full(mi.Float, 1.0, n)
    dr.make_opaque(w)   # a stored array either way, so both cases run the same kernels
    return idx, w


def add_at(target, value, index, active=True) -> None:
    """``target[index] += value`` where ``active``, with atomics (ReduceMode.Direct).

    Dr.Jit's default for LLVM expands the target into per-thread copies and bakes its size
    into the kernel: every new batch size (spp, vertex count) compiled new kernels.
    """
    dr.scatter_add(target, value, index, active, mode=dr.ReduceMode.Direct)


def mis_power(n_a, pdf_a, n_b, pdf_b):
    """Power heuristic (β = 2) with sample counts: weight of technique a."""
    a = dr.square(n_a * pdf_a)
    b = dr.square(n_b * pdf_b)
    return dr.detach(dr.select(a > 0, a / (a + b), 0.0))


def check_sensor(sensor: mi.Sensor) -> None:
    name = type(sensor).__name__
    if not isinstance(sensor, mi.Sensor):
        raise TypeError(f"pmint: sensor must be a mitsuba Sensor, got {name}")


def plain_seed(seed) -> int:
    """``mi.render``'s seed (an int, or a one-lane Dr.Jit array) as a Python int."""
    return int(seed[0]) if hasattr(seed, "__len__") else int(seed)


def iteration_count(n: int, sensor: mi.Sensor, spp: int = 0):
    """Iterations of a progressive render: ``n``, or if it is 0 ``spp``, or if that is 0 the
    sensor's sample count; None for -1 (until a timeout or a callback stops it)."""
    if n == 0:
        n = spp if spp else sensor.sampler().sample_count()
    return None if n == -1 else n


def begin_render(scene, sensor):
    """Common checks; returns the sensor object."""
    require_supported()
    if isinstance(sensor, int):
        sensors = scene.sensors()
        if not sensors:
            raise ValueError("pmint: the scene has no sensor")
        if not 0 <= sensor < len(sensors):
            raise ValueError(f"pmint: sensor index {sensor} is out of range: the scene has "
                             f"{len(sensors)} sensor(s)")
        sensor = sensors[sensor]
    check_sensor(sensor)
    return sensor


def while_active(state, body, labels, label):
    """``dr.while_loop`` over ``state`` while its second entry (the active mask) holds,
    without Dr.Jit's loop optimisation (constant propagation, loop-invariant state), which
    traces every body twice: in vcm the bodies' tracing was a tenth of an iteration.
    Evaluate the outputs needed in one ``dr.eval`` (a body with scatter_inc cannot run
    twice)."""
    # (New references: the loop rebinds the state's own array objects to its outputs.)
    incs = [(i, mi.UInt64(x.inc)) for i, x in enumerate(state) if isinstance(x, mi.PCG32)]
    with dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, False):
        out = dr.while_loop(state, lambda depth, active, *rest: active, body, labels=labels,
                            label=label)
    keep_increments(out, incs)
    keep_increments(state, incs)   # (Dr.Jit updates PyTree state objects in place)
    return out


def keep_increments(out, incs) -> None:
    """Give the PCG32s of a loop's output state ``out`` the increments ``incs`` ((index,
    inc) pairs) they had on entry. A loop never changes an increment, but its output is a
    new variable of the loop, and reading it in a later ``dr.eval`` (a compaction's gather,
    ``RNG.take``) ran the whole loop a second time (measured on a delta chain walk)."""
    for i, inc in incs:
        if isinstance(out[i], mi.PCG32):
            out[i].inc = inc
