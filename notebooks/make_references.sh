#!/bin/sh
# 256x256 references for the notebooks' full runs (the bundled 64x64 ones in
# reference_renders/ stay as they are: the tests use them). Not shipped in the wheel.
# Run from the repository root: sh notebooks/make_references.sh   (~20 min on 2 cores)
# (a ptracer spp is one light path per pixel: 4096 at 256 x 256 is 2.7e8 light paths)
set -e
PY=${PY:-.venv/bin/python}
R="$PY tools/make_reference.py --res 256 --runs 16 --out notebooks/references"
$R scenes/cornell-box.xml   --spp 4096
$R scenes/glossy.xml        --spp 4096
$R scenes/caustic-area.xml  --spp 4096 --integrator ptracer --fill path --fill-spp 4096
$R scenes/caustic-point.xml --spp 8192 --integrator ptracer \
   --note "no Mitsuba integrator renders caustics seen through the glass (point light: L S S D S S E)"
