"""Peak memory of a photon pass and of a photonmapper render against photon count.

Each count runs in a fresh subprocess, which reports its peak resident set (VmHWM of
/proc/self/status) before and after the work; the difference over the records stored gives
bytes per record, compared with pmint.tracing.records.record_bytes (the stored arrays alone,
measured from the map's arrays too) and RECORD_PEAK_FACTOR (the factor the memory-budget
check assumes). The marginal cost per record between the two largest counts (the chunks'
in-flight state cancels there) gives the largest pass that fits this machine's memory.

    .venv/bin/python bench/bench_memory.py [--counts 250000 1000000 4000000] [--what trace|sppm_pass|photonmapper]

Scene: the closed diffuse sphere of albedo 0.5 lit by a point light (every path stores
1/(1-a) = 2 records on average, no photon escapes).
"""
import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys
def hwm():
    for line in open('/proc/self/status'):
        if line.startswith('VmHWM:'):
            return int(line.split()[1]) * 1024
import pmint, mitsuba as mi, drjit as dr
mi.set_variant('llvm_ad_rgb')
from pmint.tracing.photons import trace_photons, RECORD_PEAK_FACTOR
from pmint.tracing.records import record_bytes
what, n = sys.argv[1], int(sys.argv[2])
scene = mi.load_dict({'type': 'scene',
    'light': {'type': 'point', 'position': [0.1, -0.2, 0.05]},
    'sphere': {'type': 'sphere', 'flip_normals': True,
               'bsdf': {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.5] * 3}}},
    'sensor': {'type': 'perspective', 'fov': 90, 'film': {'type': 'hdrfilm', 'width': 16, 'height': 16}}})
trace_photons(scene, 1000)           # kernels compiled, LLVM and Mitsuba loaded
dr.flush_malloc_cache()
base = hwm()
stored = 0
if what == 'trace':
    pm = trace_photons(scene, n)
    records = len(pm)
    # Bytes of the map's arrays, from their widths (a numpy copy would add to the peak).
    stored = sum(dr.width(c) * dr.itemsize_v(c) for c in (pm.position.x, pm.position.y,
                 pm.position.z, pm.flux_code, pm.wi_code, pm.nd_code))
elif what == 'sppm_pass':
    # One SPPM photon pass: the trace, the index-free grid, the map in grid order, packed.
    from pmint.search.grid import HashGrid
    pm = trace_photons(scene, n)
    records = len(pm)
    grid = HashGrid(pm.position, 0.02, table_size=len(pm), index=False)
    pm = pm.in_grid_order(grid).pack(grid)     # (as sppm's gather: PhotonMap.pack)
    dr.eval(grid.cell_offsets)
else:
    integ = mi.load_dict({'type': 'photonmapper', 'global_photons': n, 'caustic_photons': 0,
                          'direct_samples': 1, 'glossy_samples': 1})
    mi.render(scene, integrator=integ, spp=1)
    records = integ.stats['global_photons_stored']
dr.sync_thread()
peak = hwm()
print(json.dumps({'what': what, 'paths': n, 'records': records, 'base': base, 'peak': peak,
                  'record_bytes': record_bytes(3), 'stored': stored, 'factor': RECORD_PEAK_FACTOR}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--counts", type=int, nargs="+", default=[250_000, 1_000_000, 4_000_000])
    ap.add_argument("--what", choices=("trace", "sppm_pass", "photonmapper"), nargs="+",
                    default=["trace", "sppm_pass", "photonmapper"])
    args = ap.parse_args()
    print(f"{'what':>12} {'paths':>10} {'records':>10} {'peak-base MiB':>14} "
          f"{'B/record':>9} {'B/path':>7} {'record_bytes':>12} {'stored B/rec':>12}")
    import os
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for what in args.what:
        rows = []
        for n in args.counts:
            out = subprocess.run([sys.executable, "-c", CHILD, what, str(n)],
                                 capture_output=True, text=True, check=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            d = r["peak"] - r["base"]
            rows.append((n, r["records"], d))
            stored = r["stored"] / max(r["records"], 1) if r["stored"] else float("nan")
            print(f"{what:>12} {n:>10} {r['records']:>10} {d / 2**20:>14.1f} "
                  f"{d / max(r['records'], 1):>9.1f} {d / n:>7.1f} {r['record_bytes']:>12} "
                  f"{stored:>12.1f}")
        if len(rows) >= 2:
            (n0, r0, d0), (n1, r1, d1) = rows[-2], rows[-1]
            per_rec = (d1 - d0) / max(r1 - r0, 1)
            per_path = (d1 - d0) / max(n1 - n0, 1)
            fits = int((mem - 2 * 2**30 - d0 + per_path * n0) / per_path)
            print(f"{what:>12}: marginal peak {per_rec:.1f} B per record ({per_path:.1f} B per path); "
                  f"this machine ({mem / 2**30:.1f} GiB, 2 GiB left to the rest) fits "
                  f"~{fits / 1e6:.0f} M paths in one pass (~{fits * r1 / n1 / 1e6:.0f} M records); "
                  f"24 GiB would fit ~{(24 * 2**30 - d0 + per_path * n0) / per_path / 1e6:.0f} M paths")


if __name__ == "__main__":
    main()
