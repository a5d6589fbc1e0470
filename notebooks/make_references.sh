#!/bin/sh
# 256x256 references for the notebooks' full runs (the bundled 64x64 ones in
# reference_renders/ stay as they are: the tests use them). Not shipped in the wheel.
# Run from the repository root: sh notebooks/make_references.sh   (~60 min on 2 cores)
# (a ptracer spp is one light path per pixel: 4096 at 256 x 256 is 2.7e8 light paths)
set -e
PY=${PY:-.venv/bin/python}
R="$PY tools/make_reference.py --res 256 --runs 16 --out notebooks/references"
$R scenes/cornell-box.xml   --spp 4096
$R scenes/glossy.xml        --spp 4096
$R scenes/caustic-area.xml  --spp 4096 --integrator ptracer --fill path --fill-spp 4096
$R scenes/caustic-point.xml --spp 8192 --integrator ptracer \
   --note "no Mitsuba integrator renders caustics seen through the glass (point light: L S S D S S E)"
# sds.ipynb: Mitsuba's path tracer only, as in reference_renders/make_all.sh (SDS: nothing else
# renders these). 18 min (torus-in-glass, ~2x pool's time per sample) and 24 min (pool) on 2 cores
# shared with other jobs. The pool's reference is noisier per pixel than the others' (relative
# std. error of a value: median 5.7%, p95 9.0%, vs 1.4-3.6% medians; torus-in-glass 1.8%): its
# floor is lit only by paths that refract through the waves and hit the small light.
$R scenes/torus-in-glass.xml --spp 16384
$PY tools/make_reference.py --res 256 --runs 32 --out notebooks/references scenes/pool.xml --spp 32768 \
   --note "path tracing only (SDS: the floor is lit and seen through water); per-pixel noise is higher than the other notebook references' (median relative std. error ~6%), compare region means or use the variance"
# media.ipynb: volpath at 128 x 128 (256 x 256 would take ~30 min each); ~8 min each on 2 shared
# cores (median relative std. error of a value 2.4% fog, 0.7% glass). No reference for
# volumetric-caustic: volpath does not converge there (the notebook compares region means).
$PY tools/make_reference.py --res 128 --runs 16 --integrator volpath --out notebooks/references scenes/fog-cornell-box.xml --spp 16384
$PY tools/make_reference.py --res 128 --runs 16 --integrator volpath --out notebooks/references scenes/glass-of-liquid.xml --spp 16384
