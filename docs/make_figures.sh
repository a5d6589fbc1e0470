#!/usr/bin/env bash
# Regenerates the README's comparison figures, docs/error_vs_time.png and docs/grid.png, with
# `pmint compare` (about 1.5 minutes on 2 cores). Timings depend on the machine and its load:
# the figures in the repository came from a 2-core Xeon shared with other work.
# Usage: docs/make_figures.sh [extra pmint compare options]   (run from anywhere)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
py="$root/.venv/bin/python"
[ -x "$py" ] || py=python3
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
"$py" -c 'import sys; from pmint.cli import main; sys.exit(main())' compare cornell-box-spheres --integrators path,photonmapper,sppm \
    --time 2 4 8 --res 64 -o "$out" "$@"
# Keep the repository small: downscale any figure over 300 KB.
"$py" - "$out" "$root/docs" <<'PY'
import os, sys
from PIL import Image
src, dst = sys.argv[1:]
for name in ("error_vs_time.png", "grid.png"):
    im = Image.open(os.path.join(src, name))
    path = os.path.join(dst, name)
    im.save(path, optimize=True)
    while os.path.getsize(path) > 300_000:
        im = im.resize((im.width * 3 // 4, im.height * 3 // 4), Image.LANCZOS)
        im.save(path, optimize=True)
    print(f"wrote {path} ({im.width}x{im.height}, {os.path.getsize(path) // 1000} KB)")
PY
cp "$out/results.csv" "$root/docs/results.csv"
echo "wrote $root/docs/results.csv"
