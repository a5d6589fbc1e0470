"""Renders and comparison studies on a Ray cluster (optional extra: ``pip install 'pmint[ray]'``).

One render, many workers. An integrator whose iterations are independent given
(seed, global iteration index) -- ``sppm``/``ppm`` with ``radius_mode='global'`` (Knaus &
Zwicker 2011), ``vcm`` and ``bdpt`` -- has a ``render_partial(scene, sensor, seed,
first_iteration, iterations)`` that returns a mergeable
:class:`pmint.partial.Partial`. The driver splits the global iterations
``[first_iteration, first_iteration + iterations)`` into disjoint chunks, hands them to
long-lived worker actors (one per CPU worker, or one per GPU), and merges the chunks'
partials with :func:`pmint.partial.merge_partials`. Each worker derives seeds and
radii from the global index, so the merged result *is* the estimator of one long run::

    from pmint.distributed import render_distributed
    r = render_distributed("scenes/cornell-box.xml",
                           {"type": "sppm", "radius_mode": "global", "photon_count": 100_000},
                           iterations=256, workers=2, output="out/box.exr")
    r.partial.mean(), r.partial.variance(), r.partial.count, r.partial.ranges

Each worker loads the scene (from a file path, or a scene dict) and the integrator once and
keeps them, so its kernels compile once; :class:`RenderPool` keeps the workers for several
renders. Per-pixel-state SPPM (Hachisuka & Jensen 2009, ``radius_mode='per_pixel'``) is
refused: its pixel statistics N, R, τ after iteration i depend on every earlier iteration,
so disjoint ranges of iterations are not independent estimates.

Faults. A worker that dies (its process, or its node) has the chunks it held re-run on
another worker, and a replacement worker is started (at most ``max_replacements``).
Results are keyed by their range (seed, first iteration, count): a range is merged once,
and the merged result says which iterations it holds (``Partial.ranges``, the EXR
header and the JSON sidecar).

Starting. Without an address, :func:`connect` starts a local Ray cluster on this machine
(and stops it afterwards); ``address=`` joins an existing one (``"auto"``: the cluster of
``ray start`` on this machine; ``"ray://host:10001"``, ``"host:6379"``). On a cluster, pmint
must be installed on every node and scene files must be readable at the same path.
If Ray is already initialised in this process, it is used as it is.

Comparison studies: :func:`pmint.compare.compare` with ``executor="ray"`` fans its
renders out to :class:`CompareWorker` actors (see there).
"""
from __future__ import annotations

import collections
import json
import logging
import math
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .partial import Partial, merge_partials

log = logging.getLogger("pmint")

__all__ = ["render_distributed", "RenderPool", "DistributedRender", "connect", "check_splittable",
           "write_outputs", "NotSplittableError", "WorkerPool"]

#: Why Hachisuka-Jensen SPPM (and PPM) in per-pixel mode cannot be split into ranges.
PER_PIXEL_REASON = (
    "radius_mode='per_pixel' (Hachisuka & Jensen's per-pixel statistics N, R, tau) cannot be "
    "distributed: a pixel's radius and flux after iteration i depend on the photons of every "
    "earlier iteration, so disjoint ranges of iterations are not independent estimates and "
    "their results cannot be merged. Use radius_mode='global' (Knaus & Zwicker 2011: one "
    "radius per global iteration index, independent iterations; the same algorithm family, "
    "with a per-pixel variance estimate), e.g. {'type': 'sppm', 'radius_mode': 'global'}")


class NotSplittableError(ValueError):
    """The integrator's iterations are not independent: it cannot be split into ranges."""


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError("pmint.distributed needs Ray: pip install 'pmint[ray]'") from None
    return ray


# ---------------------------------------------------------------------------- cluster

class connect:
    """Context manager: Ray as this process finds it, a cluster at ``address``, or a new
    local cluster of ``num_cpus`` CPUs (None: all). What it started (or joined), it shuts
    down (or leaves) on exit; a Ray already initialised is left running."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 num_gpus: int | None = None):
        self.address, self.num_cpus, self.num_gpus = address, num_cpus, num_gpus
        self.owned = False

    def __enter__(self):
        ray = _ray()
        if ray.is_initialized():
            return self
        kw = {"include_dashboard": False, "logging_level": logging.WARNING}
        if self.address:
            ray.init(address=self.address, **kw)
        else:
            ray.init(num_cpus=self.num_cpus, num_gpus=self.num_gpus, **kw)
        self.owned = True
        return self

    def __exit__(self, *exc):
        if self.owned:
            _ray().shutdown()
            self.owned = False
        return False


# ---------------------------------------------------------------------------- specs

def _plain(value):
    """A scene dict with Mitsuba's transforms (which do not pickle) as plain matrices."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    if type(value).__name__ in ("ScalarTransform4f", "ScalarAffineTransform4f",
                                "ScalarProjectiveTransform4f"):
        return {"__pmint_transform__": np.array(value.matrix, dtype=np.float64).tolist()}
    if type(value).__module__.startswith(("mitsuba", "drjit")) and hasattr(value, "__len__"):
        return [float(v) for v in value]          # ScalarColor3f, ScalarPoint3f, ...
    return value


def _unplain(mi, value):
    if isinstance(value, dict):
        if set(value) == {"__pmint_transform__"}:
            return mi.ScalarTransform4f(np.array(value["__pmint_transform__"]))
        return {k: _unplain(mi, v) for k, v in value.items()}
    if isinstance(value, list):
        return [_unplain(mi, v) for v in value]
    return value


def scene_spec(scene, scene_params: dict | None = None) -> dict:
    """What a worker needs to load `scene`: a file path (or a name in the checkout's
    scenes/) with ``$name`` parameters, or a scene dict (for ``mi.load_dict``)."""
    if isinstance(scene, dict):
        if scene_params:
            raise ValueError("scene_params apply to scene files, not to scene dicts")
        return {"dict": _plain(scene)}
    if isinstance(scene, (str, os.PathLike)):
        from .compare import resolve_scene
        path = resolve_scene(scene).resolve()
        return {"file": str(path), "params": {k: str(v) for k, v in (scene_params or {}).items()}}
    raise TypeError(f"scene: a file path or a scene dict, got {type(scene).__name__} (a loaded "
                    f"mi.Scene cannot be sent to other processes)")


def integrator_spec(integrator, integrator_params: dict | None = None) -> dict | None:
    """``"sppm"`` + params, or a dict ``{"type": ..., ...}``; None: the scene's own."""
    if integrator is None:
        if integrator_params:
            raise ValueError("integrator_params need an integrator name")
        return None
    if isinstance(integrator, str):
        spec = {"type": integrator, **(integrator_params or {})}
    elif isinstance(integrator, dict) and "type" in integrator:
        spec = {**integrator, **(integrator_params or {})}
    else:
        raise TypeError("integrator: a plugin name or a dict with a 'type'")
    # The refusal needs no cluster: say it before one starts.
    if spec["type"] in ("sppm", "ppm") and spec.get("radius_mode", "per_pixel") != "global":
        raise NotSplittableError(f"{spec['type']}: {PER_PIXEL_REASON}")
    return _plain(spec)


def check_splittable(integ) -> None:
    """Raise :class:`NotSplittableError` unless `integ` has independent iterations that
    :meth:`render_partial` computes by global index."""
    name = str(getattr(integ, "NAME", type(integ).__name__))
    if getattr(integ, "radius_mode", "global") == "per_pixel":
        raise NotSplittableError(f"{name}: {PER_PIXEL_REASON}")
    if not callable(getattr(integ, "render_partial", None)):
        raise NotSplittableError(
            f"{name}: has no render_partial() (independent iterations by global index); "
            f"distributed renders need sppm/ppm with radius_mode='global', vcm or bdpt")


def _load_scene(mi, spec: dict):
    if "dict" in spec:
        return mi.load_dict(_unplain(mi, spec["dict"]))
    return mi.load_file(spec["file"], **spec["params"])


def _partial_to_dict(p) -> dict:
    return {"sum": p.sum, "sum_sq": p.sum_sq, "count": int(p.count),
            "ranges": [tuple(int(v) for v in r) for r in p.ranges],
            "settings": dict(p.settings), "layers": dict(p.layers)}


def _partial_from_dict(d: dict):
    return Partial(d["sum"], d["sum_sq"], d["count"], list(d["ranges"]),
                                  d["settings"], d["layers"])


# ---------------------------------------------------------------------------- workers

def _start_worker_process(variant: str, threads: int | None):
    """In a fresh worker process: the GPU Ray gave it made the only visible one, before
    Dr.Jit starts CUDA; pmint before mitsuba (LLVM set-up); the variant; LLVM threads."""
    ray = _ray()
    gpus = [str(g) for g in ray.get_gpu_ids()]
    if gpus:
        os.environ["CUDA_VISIBLE_DEVICES"] = ",".join(gpus)
    import pmint  # noqa: F401
    import drjit as dr
    import mitsuba as mi
    mi.set_variant(variant)
    if threads and variant.startswith("llvm"):
        dr.set_thread_count(int(threads))
    return mi, dr, gpus


class RenderWorker:
    """A long-lived worker: scene and integrator loaded once; renders ranges of global
    iterations with ``render_partial``. (A Ray actor class; see :class:`RenderPool`.)"""

    def __init__(self, index: int, scene: dict, integrator: dict | None, variant: str,
                 threads: int | None, sensor: int = 0):
        t0 = time.perf_counter()
        self.index, self.sensor, self.error = index, sensor, None
        self.mi, self.dr, self.gpus = _start_worker_process(variant, threads)
        try:
            self.scene = _load_scene(self.mi, scene)
            self.integ = (self.mi.load_dict(_unplain(self.mi, integrator)) if integrator
                          else self.scene.integrator())
            check_splittable(self.integ)
        except Exception as e:          # reported by info(): the driver raises it
            self.error = f"{type(e).__name__}: {e}"
        self.tasks = 0
        self.setup_s = time.perf_counter() - t0

    def info(self) -> dict:
        return {"index": self.index, "pid": os.getpid(), "host": socket.gethostname(),
                "gpus": self.gpus, "threads": self.dr.thread_count(), "error": self.error,
                "setup_s": self.setup_s}

    def ping(self) -> float:
        return time.perf_counter()

    def render(self, seed: int, start: int, count: int, crash_after: int | None = None) -> dict:
        """Iterations ``start .. start + count - 1`` of `seed` as a Partial (dict form).
        ``crash_after`` (fault injection for tests): render that many iterations of the
        range, then end the process without answering."""
        self.tasks += 1
        t0 = time.perf_counter()
        if crash_after is not None:
            self.integ.render_partial(self.scene, sensor=self.sensor, seed=seed,
                                      first_iteration=start, iterations=int(crash_after))
            os._exit(17)
        p = self.integ.render_partial(self.scene, sensor=self.sensor, seed=int(seed),
                                      first_iteration=int(start), iterations=int(count))
        if p.count != count or [tuple(r) for r in p.ranges] != [(seed, start, count)]:
            raise RuntimeError(f"render_partial({seed}, {start}, {count}) returned "
                               f"{p.count} iterations, ranges {p.ranges}")
        stats = {k: v for k, v in getattr(self.integ, "stats", {}).items()
                 if isinstance(v, (int, float, str)) and not isinstance(v, bool)}
        return {"partial": _partial_to_dict(p), "time_s": time.perf_counter() - t0,
                "worker": self.index, "pid": os.getpid(), "host": socket.gethostname(),
                "stats": stats}


@dataclass
class _Slot:
    index: int
    handle: object
    alive: bool = True
    inflight: int = 0
    info: dict | None = None
    tags: set = field(default_factory=set)     # e.g. integrators a compare worker warmed


def _actor_died_errors():
    ray = _ray()
    ex = ray.exceptions
    return tuple(c for c in (getattr(ex, "RayActorError", None),
                             getattr(ex, "WorkerCrashedError", None),
                             getattr(ex, "NodeDiedError", None),
                             getattr(ex, "ObjectLostError", None)) if c is not None)


class WorkerPool:
    """Long-lived Ray actors of one class and a keyed job queue over them.

    ``run(jobs, submit)`` runs each job (key -> anything) once: ``submit(slot, job)`` returns
    an ObjectRef; a job whose worker died is put back and run on another worker (a
    replacement is started, at most ``max_replacements`` over the pool's life). Results are
    keyed by job key, so none is counted twice or lost.
    """

    def __init__(self, actor_cls, make_args, workers: int, cpus_per_worker: float = 1,
                 gpus_per_worker: float = 0, max_replacements: int | None = None,
                 depth: int = 2):
        ray = _ray()
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self._remote = ray.remote(actor_cls).options(
            num_cpus=cpus_per_worker, num_gpus=gpus_per_worker, max_restarts=0,
            max_task_retries=0)
        self._make_args = make_args          # index -> (args tuple)
        self.depth = depth
        self.max_replacements = workers if max_replacements is None else max_replacements
        self.replacements = 0
        self.deaths: list[dict] = []          # over the pool's life
        self.run_deaths: list[dict] = []      # in the last run()
        self.slots: list[_Slot] = []
        self._next_index = 0
        for _ in range(workers):
            self._spawn()
        self.startup_s = None

    def _spawn(self) -> _Slot:
        i = self._next_index
        self._next_index += 1
        slot = _Slot(i, self._remote.remote(*self._make_args(i)))
        self.slots.append(slot)
        return slot

    def ready(self) -> list[dict]:
        """Wait until every live worker has started; raise the first set-up error."""
        ray = _ray()
        t0 = time.perf_counter()
        live = [s for s in self.slots if s.alive and s.info is None]
        for s, info in zip(live, ray.get([s.handle.info.remote() for s in live])):
            s.info = info
        self.startup_s = time.perf_counter() - t0
        for s in live:
            if s.info.get("error"):
                raise ValueError(f"worker {s.index}: {s.info['error']}")
        return [s.info for s in self.slots if s.alive]

    @property
    def alive(self) -> list[_Slot]:
        return [s for s in self.slots if s.alive]

    def kill_worker(self, index: int) -> None:
        """End worker `index` now (fault injection: its running job is re-run elsewhere)."""
        _ray().kill(self.slots[index].handle, no_restart=True)

    def close(self) -> None:
        ray = _ray()
        for s in self.slots:
            if s.alive:
                try:
                    ray.kill(s.handle, no_restart=True)
                except Exception:       # already gone
                    pass
                s.alive = False

    def run(self, jobs: dict, submit, choose=None, on_result=None) -> dict:
        """Run every job once; returns {key: result}. ``choose(slot, pending_keys)`` picks
        the next key for a free worker (default: the first); ``on_result(event)`` is called
        with dicts {"event": "done" | "died", "key", "worker", "result"/"error", ...}."""
        ray = _ray()
        died = _actor_died_errors()
        pending = collections.deque(jobs)
        results: dict = {}
        inflight: dict = {}             # ref -> (slot, key, attempt)
        attempts = collections.Counter()
        self.run_deaths = []

        def requeue_slot(slot, key, error):
            """`slot` died running `key`: its jobs (that one and any queued behind it) go
            back to the front of the queue, in their order."""
            slot.alive = False
            lost = [key]
            for ref, (s, k, _) in list(inflight.items()):
                if s is slot:
                    del inflight[ref]
                    lost.append(k)
            lost.sort()
            for k in reversed(lost):
                pending.appendleft(k)
            death = {"worker": slot.index, "error": error, "requeued": lost}
            self.deaths.append(death)
            self.run_deaths.append(death)
            log.warning("pmint.distributed: worker %d died (%s); re-running %s elsewhere",
                        slot.index, error, lost)
            if on_result:
                on_result({"event": "died", "worker": slot.index, "key": lost, "error": error,
                           "pool": self})
            if self.replacements < self.max_replacements:
                self.replacements += 1
                self._spawn()

        while pending or inflight:
            for slot in self.alive:
                while slot.inflight < self.depth and pending:
                    key = choose(slot, list(pending)) if choose else pending[0]
                    pending.remove(key)
                    attempts[key] += 1
                    inflight[submit(slot, key, jobs[key])] = (slot, key, attempts[key])
                    slot.inflight += 1
            if not inflight:
                raise RuntimeError(f"pmint.distributed: no worker left ({len(self.deaths)} died, "
                                   f"{self.replacements} replacements started); "
                                   f"{len(pending)} jobs not run")
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                if ref not in inflight:         # dropped with a dead worker
                    continue
                slot, key, attempt = inflight.pop(ref)
                slot.inflight -= 1
                try:
                    res = ray.get(ref)
                except died as e:
                    requeue_slot(slot, key, type(e).__name__)
                    continue
                if key in results:               # cannot happen: each key runs until done once
                    raise RuntimeError(f"pmint.distributed: job {key} finished twice")
                results[key] = res
                if on_result:
                    on_result({"event": "done", "key": key, "worker": slot.index,
                               "attempt": attempt, "result": res, "pool": self,
                               "done": len(results), "total": len(jobs)})
        return results


# ---------------------------------------------------------------------------- one render

@dataclass
class DistributedRender:
    """What :meth:`RenderPool.render` returns."""
    partial: object                 # the merged Partial (mean(), variance(), count, ranges)
    parts: dict                     # (seed, first, count) -> that chunk's Partial
    chunks: list                    # per chunk: range, worker, host, time_s, attempts
    deaths: list                    # workers that died, and the ranges they had
    wall_s: float                   # from the first chunk handed out to the merge
    workers: list                   # the workers' info()
    files: dict = field(default_factory=dict)   # what write_outputs wrote

    @property
    def iterations(self) -> int:
        return self.partial.count

    def mean(self):
        return self.partial.mean()

    def variance(self):
        return self.partial.variance()


def split_range(first: int, iterations: int, chunk: int) -> list[tuple[int, int]]:
    """[(start, count)] covering [first, first + iterations) in chunks of `chunk`."""
    return [(s, min(chunk, first + iterations - s)) for s in range(first, first + iterations, chunk)]


def _ranges_cover(ranges, seed: int, first: int, iterations: int) -> bool:
    its = sorted(i for s, a, n in ranges if s == seed for i in range(a, a + n))
    return its == list(range(first, first + iterations)) and all(s == seed for s, _, _ in ranges)


class RenderPool:
    """Long-lived workers for distributed renders of one scene and integrator.

        with RenderPool("scenes/cornell-box.xml", {"type": "vcm"}, workers=4) as pool:
            a = pool.render(256, seed=0)
            b = pool.render(256, seed=0, first_iteration=256)   # continues the same run

    ``workers``: actors (None: the cluster's CPUs / ``cpus_per_worker``, or its GPUs for a
    CUDA variant). ``cpus_per_worker``: CPUs Ray reserves for each, and the LLVM threads it
    runs. ``gpus_per_worker`` (default 1 for ``cuda_*`` variants): each worker sees only its
    own GPU (CUDA_VISIBLE_DEVICES, set before Dr.Jit starts). ``variant``: the workers'
    (None: this process's, else llvm_ad_rgb). ``scene_params``: ``$name`` values of a scene
    file (e.g. ``{"res": 64}``). ``address``: see :class:`connect`.
    """

    def __init__(self, scene, integrator=None, *, integrator_params: dict | None = None,
                 workers: int | None = None, cpus_per_worker: int = 1,
                 gpus_per_worker: float | None = None, variant: str | None = None,
                 sensor: int = 0, scene_params: dict | None = None, address: str | None = None,
                 num_cpus: int | None = None, max_replacements: int | None = None):
        self._scene = scene_spec(scene, scene_params)
        self._integ = integrator_spec(integrator, integrator_params)
        if variant is None:
            import mitsuba as mi
            variant = mi.variant() or "llvm_ad_rgb"
        self.variant = variant
        cuda = variant.startswith("cuda")
        gpus_per_worker = (1 if cuda else 0) if gpus_per_worker is None else gpus_per_worker
        self._cluster = connect(address, num_cpus=num_cpus)
        self._cluster.__enter__()
        try:
            ray = _ray()
            res = ray.cluster_resources()
            if workers is None:
                workers = int(res.get("GPU", 0) // gpus_per_worker) if gpus_per_worker else \
                    int(res.get("CPU", 1) // max(cpus_per_worker, 1))
                workers = max(workers, 1)
            threads = None if cuda else cpus_per_worker
            args = lambda i: (i, self._scene, self._integ, variant, threads, sensor)
            self.pool = WorkerPool(RenderWorker, args, workers, cpus_per_worker, gpus_per_worker,
                                   max_replacements)
            self.workers = self.pool.ready()
        except BaseException:
            self.close()
            raise

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self) -> None:
        if getattr(self, "pool", None) is not None:
            self.pool.close()
            self.pool = None
        self._cluster.__exit__(None, None, None)

    def ping(self, n: int = 20) -> float:
        """Mean round trip of an empty call to a worker, in seconds."""
        ray = _ray()
        h = self.pool.alive[0].handle
        ray.get(h.ping.remote())
        t0 = time.perf_counter()
        for _ in range(n):
            ray.get(h.ping.remote())
        return (time.perf_counter() - t0) / n

    def render(self, iterations: int, seed: int = 0, first_iteration: int = 0,
               chunk: int | None = None, output=None, progress=None,
               _crash: dict | None = None) -> DistributedRender:
        """Global iterations ``[first_iteration, first_iteration + iterations)`` of `seed`,
        in chunks of `chunk` (None: about 4 per worker), merged. ``output``: write the image
        there (:func:`write_outputs`). ``progress(event)``: called after each chunk (and
        each worker death). ``_crash`` {worker index: iterations}: that worker ends its
        process after so many iterations of its first chunk (fault-injection for tests)."""
        iterations, first, seed = int(iterations), int(first_iteration), int(seed)
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if first < 0:
            raise ValueError(f"first_iteration must be >= 0, got {first}")
        n_workers = len(self.pool.alive)
        chunk = int(chunk) if chunk else max(1, math.ceil(iterations / (4 * n_workers)))
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        jobs = {(seed, s, n): None for s, n in split_range(first, iterations, chunk)}
        crash = dict(_crash or {})

        def submit(slot, key, _):
            after = crash.pop(slot.index, None)
            return slot.handle.render.remote(*key, crash_after=after)

        t0 = time.perf_counter()
        results = self.pool.run(jobs, submit, on_result=progress)
        wall = time.perf_counter() - t0
        parts = {k: _partial_from_dict(r["partial"]) for k, r in results.items()}
        merged = merge_partials([parts[k] for k in sorted(parts)])
        if merged.count != iterations or not _ranges_cover(merged.ranges, seed, first, iterations):
            raise RuntimeError(f"pmint.distributed: merged {merged.count} iterations, ranges "
                               f"{merged.ranges}; expected [{first}, {first + iterations})")
        attempts = collections.Counter()
        for d in self.pool.run_deaths:
            for k in d["requeued"]:
                attempts[k] += 1
        chunks = [{"range": list(k), "worker": results[k]["worker"], "host": results[k]["host"],
                   "pid": results[k]["pid"], "time_s": results[k]["time_s"],
                   "attempts": 1 + attempts[k]} for k in sorted(results)]
        out = DistributedRender(merged, parts, chunks, list(self.pool.run_deaths), wall,
                                [s.info for s in self.pool.slots if s.info])
        if output is not None:
            out.files = write_outputs(out, output)
        return out


def render_distributed(scene, integrator=None, iterations: int = 64, *, seed: int = 0,
                       first_iteration: int = 0, chunk: int | None = None, output=None,
                       progress=None, **pool_kw) -> DistributedRender:
    """One distributed render: a :class:`RenderPool` (``workers``, ``address``,
    ``integrator_params``, ``variant``, ``scene_params``, ...) for one
    :meth:`RenderPool.render`, closed afterwards."""
    with RenderPool(scene, integrator, **pool_kw) as pool:
        return pool.render(iterations, seed=seed, first_iteration=first_iteration, chunk=chunk,
                           output=output, progress=progress)


# ---------------------------------------------------------------------------- outputs

def _write_exr(path: Path, img: np.ndarray, attrs: dict) -> None:
    import OpenEXR
    img = np.ascontiguousarray(img, dtype=np.float32)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    channels = {"RGB": img} if img.ndim == 3 and img.shape[2] == 3 else \
        {"Y": img} if img.ndim == 2 else {c: np.ascontiguousarray(img[..., i])
                                          for i, c in enumerate("RGBA"[:img.shape[2]])}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **attrs}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))


def write_outputs(result: DistributedRender, output) -> dict:
    """Write ``output`` (.exr: the mean), ``<stem>.variance.exr`` (the per-pixel variance of
    the mean, :meth:`Partial.variance`), ``<stem>.<layer>.exr`` per extra layer (vcm's
    technique images, as means) and ``<stem>.json`` (iterations, ranges, chunks, workers,
    settings). The EXR headers carry ``pmint_iterations`` and ``pmint_ranges`` too."""
    p = result.partial
    out = Path(output)
    if out.suffix.lower() != ".exr":
        out = out.with_suffix(".exr")
    out.parent.mkdir(parents=True, exist_ok=True)
    stem = out.with_suffix("")
    ranges = sorted(tuple(r) for r in p.ranges)
    attrs = {"pmint_iterations": int(p.count), "pmint_ranges": json.dumps(ranges),
             "pmint_integrator": str(p.settings.get("integrator", "")),
             "pmint_quantity": "mean"}
    files = {"image": out}
    _write_exr(out, p.mean(), attrs)
    var = p.variance()
    files["variance"] = Path(f"{stem}.variance.exr")
    _write_exr(files["variance"], np.where(np.isfinite(var), var, np.float32(np.inf)),
               {**attrs, "pmint_quantity": "variance of the mean"})
    for name in sorted(p.layers):
        files[f"layer:{name}"] = Path(f"{stem}.{name}.exr")
        _write_exr(files[f"layer:{name}"], p.layer(name), {**attrs, "pmint_quantity": name})
    files["json"] = Path(f"{stem}.json")

    def plain(v):
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v if isinstance(v, (int, float, str, bool)) or v is None else str(v)

    files["json"].write_text(json.dumps(plain({
        "iterations": p.count, "ranges": ranges, "settings": p.settings,
        "layers": sorted(p.layers), "wall_s": result.wall_s, "chunks": result.chunks,
        "deaths": [{k: v for k, v in d.items()} for d in result.deaths],
        "workers": result.workers, "files": {k: str(v) for k, v in files.items()}}), indent=2))
    return files


# ---------------------------------------------------------------------------- comparisons

class CompareWorker:
    """A long-lived worker for :func:`pmint.compare.compare` (``executor="ray"``): loads the
    compared scene once and renders cells (integrator, budget); each integrator's kernels
    are warmed up once per worker, before its first measured render."""

    def __init__(self, index: int, scene_file: str, res: int, variant: str,
                 threads: int | None):
        self.index = index
        self.mi, self.dr, self.gpus = _start_worker_process(variant, threads)
        from . import compare as cmp
        self.cmp = cmp
        self.sc = self.mi.load_file(scene_file, res=str(res), integrator="path")
        self.renderers: dict = {}
        self.error = None

    def info(self) -> dict:
        return {"index": self.index, "pid": os.getpid(), "host": socket.gethostname(),
                "gpus": self.gpus, "threads": self.dr.thread_count(), "error": self.error}

    def cell(self, integ_name: str, params: dict, kind: str, budget, seed: int,
             max_spp: int) -> dict:
        from .machine import machine_line
        r = self.renderers.get(integ_name)
        if r is None:
            r = self.renderers[integ_name] = self.cmp._Renderer(self.mi, self.sc, integ_name,
                                                                params, seed)
        image, n_spp, wall, compile_s, used = r.render(kind, budget, seed, max_spp)
        return {"image": image, "spp": n_spp, "wall_time_s": wall, "compile_s": compile_s,
                "used": used, "machine": machine_line(), "worker": self.index,
                "host": socket.gethostname()}


def compare_cells(scene_file: str, res: int, cells: list, *, workers: int | None = None,
                  cpus_per_worker: int = 1, address: str | None = None,
                  variant: str | None = None, num_cpus: int | None = None) -> list[dict]:
    """Render compare's cells [(integrator, params, kind, budget, seed, max_spp)] on Ray
    workers; returns their results in the order of `cells`. A worker prefers cells of an
    integrator it has warmed up."""
    if variant is None:
        import mitsuba as mi
        variant = mi.variant() or "llvm_ad_rgb"
    with connect(address, num_cpus=num_cpus):
        ray = _ray()
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1) // max(cpus_per_worker, 1)))
        workers = max(1, min(workers, len(cells)))
        threads = None if variant.startswith("cuda") else cpus_per_worker
        gpus = 1 if variant.startswith("cuda") else 0
        pool = WorkerPool(CompareWorker, lambda i: (i, scene_file, res, variant, threads),
                          workers, cpus_per_worker, gpus, depth=1)
        try:
            pool.ready()
            jobs = dict(enumerate(cells))

            def choose(slot, keys):
                warm = [k for k in keys if cells[k][0] in slot.tags]
                return warm[0] if warm else keys[0]

            def submit(slot, key, cell):
                slot.tags.add(cell[0])
                return slot.handle.cell.remote(*cell)

            results = pool.run(jobs, submit, choose=choose)
        finally:
            pool.close()
    return [results[i] for i in range(len(cells))]
