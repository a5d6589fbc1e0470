"""Render reference images of pmint's test scenes with Mitsuba's own integrators.

    python tools/make_reference.py scenes/cornell-box.xml --spp 16384 --runs 32
    python tools/make_reference.py scenes/caustic-point.xml --integrator ptracer

A thin wrapper: the logic (independent runs, variance of the mean, light-tracer masks,
``--fill``, the JSON sidecar) lives in :mod:`pmint.reference`, which ``pmint reference``
uses for any scene. Outputs go to ``--out`` (default reference_renders/) as
``<scene>.exr``, ``<scene>.var.exr``, ``<scene>.mask.exr`` (light tracers) and
``<scene>.json``; see pmint/reference.py's docstring for what each holds.
"""
from __future__ import annotations

import sys

import pmint  # noqa: F401  (configures LLVM before drjit loads; registers the integrators)
from pmint.reference import tools_main

if __name__ == "__main__":
    sys.exit(tools_main())
