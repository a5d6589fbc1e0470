"""Execute notebooks in full mode (PMINT_QUICK unset) and store them with their outputs.

    .venv/bin/python notebooks/run_full.py caustics diffuse glossy     # from the repository root

Needs the 256 x 256 references of notebooks/references/ (sh notebooks/make_references.sh).
Each notebook takes minutes of both cores (its budgets are wall times of renders).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent


def main(names) -> int:
    os.environ.pop("PMINT_QUICK", None)
    for name in names:
        path = HERE / f"{name}.ipynb"
        nb = nbformat.read(path, as_version=4)
        t0 = time.perf_counter()
        nbclient.NotebookClient(nb, timeout=3600, kernel_name="python3",
                                resources={"metadata": {"path": str(HERE)}}).execute()
        nbformat.write(nb, path)
        print(f"{name}: {time.perf_counter() - t0:.0f} s -> {path}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or ["caustics", "diffuse", "glossy"]))
