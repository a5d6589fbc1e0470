"""What machine a measurement ran on, for reference sidecars and comparison tables."""
from __future__ import annotations

import os
import platform
import re
from pathlib import Path


def machine_info() -> dict:
    """CPU model, core counts (all and usable by this process), platform and Python."""
    cpu = None
    try:
        m = re.search(r"^model name\s*:\s*(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
        cpu = m.group(1).strip() if m else None
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu": cpu or platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "usable_cores": usable, "platform": platform.platform(),
            "python": platform.python_version()}


def machine_line() -> str:
    """One line: 'CPU model, N cores' (usable cores)."""
    info = machine_info()
    return f"{info['cpu']}, {info['usable_cores']} cores"
