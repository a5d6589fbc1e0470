#!/bin/sh
# Regenerate every reference in this folder (about 15 minutes on 2 cores).
# Settings per scene: see README.md in this folder for why each uses what.
set -e
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
R="$PY tools/make_reference.py --res 64 --runs 32"
$R scenes/point-plane.xml          --spp 4096
$R scenes/cornell-box.xml          --spp 16384
$R scenes/envmap.xml               --spp 16384
$R scenes/glossy.xml               --spp 12288
$R scenes/torus-in-glass.xml       --spp 12288
$R scenes/pool.xml                 --spp 24576 \
   --note "path tracing only (SDS: the floor is lit and seen through water); per-pixel noise is high, compare region means or use the variance"
$R scenes/cornell-box-spheres.xml  --spp 16384 --integrator ptracer --fill path --fill-spp 8192
$R scenes/caustic-area.xml         --spp 65536 --integrator ptracer --fill path --fill-spp 32768
$R scenes/lamp-in-glass.xml        --spp 8192  --integrator ptracer --fill path --fill-spp 8192
$R scenes/caustic-point.xml        --spp 65536 --integrator ptracer \
   --note "no Mitsuba integrator renders caustics seen through the glass (point light: L S S D S S E)"
