#!/bin/sh
# Regenerate every reference in this folder (about 30 minutes on 2 cores; the three
# media scenes at the end take about half of that).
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
# participating media (volpath: the only Mitsuba integrator that renders them)
$R scenes/fog-cornell-box.xml      --spp 49152 --integrator volpath
$R scenes/glass-of-liquid.xml      --spp 32768 --integrator volpath
$R scenes/volumetric-caustic.xml   --spp 32768 --integrator volpath \
   --note "not converged: volpath reaches the small lamp through the glass sphere only by rare phase-function or BSDF samples (next-event estimation is blocked by the glass), so the volumetric caustic cone below the sphere, the floor caustic and the light they scatter onto the fog and the walls (most of the image outside the direct beam) are heavy-tailed fireflies whose variance estimate is unreliable; not a reference of the full image: a photon-mapping reference will replace it"
