#!/usr/bin/env bash
# Install pmint into ./.venv (created if missing) and render the demo scene with photonmapper:
# writes out/demo.exr and out/demo.png. Extra arguments go to `pmint demo` (e.g. --res 256 --spp 16).
set -euo pipefail
cd "$(dirname "$0")"
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e .
exec .venv/bin/pmint demo "$@"
