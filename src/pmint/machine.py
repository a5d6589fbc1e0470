"""What machine a measurement ran on, for reference sidecars and comparison tables."""
from __future__ import annotations

import os
import platform
import re
from pathlib import Path


def _simd(flags: set) -> str | None:
    """The widest x86 vector extension Dr.Jit's LLVM backend uses: it runs 16 lanes wide
    with AVX-512, 8 with AVX2, so the same "AMD EPYC, 2 cores" ran pmint's kernels (and
    Mitsuba's) at different speeds on different days."""
    for flag, name in (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"),
                       ("sse4_2", "SSE4.2")):
        if flag in flags:
            return name
    return None


def machine_info() -> dict:
    """CPU model and vector extension, core counts (all and usable by this process),
    platform and Python."""
    cpu, simd = None, None
    try:
        text = Path("/proc/cpuinfo").read_text()
        m = re.search(r"^model name\s*:\s*(.*)$", text, re.M)
        cpu = m.group(1).strip() if m else None
        f = re.search(r"^flags\s*:\s*(.*)$", text, re.M)
        simd = _simd(set(f.group(1).split())) if f else None
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu": cpu or platform.processor() or platform.machine(), "simd": simd,
            "cores": os.cpu_count(), "usable_cores": usable, "platform": platform.platform(),
            "python": platform.python_version()}


def machine_line() -> str:
    """One line: 'CPU model (vector extension), N cores' (usable cores)."""
    info = machine_info()
    simd = f" ({info['simd']})" if info.get("simd") else ""
    return f"{info['cpu']}{simd}, {info['usable_cores']} cores"
