"""The wheel works outside the checkout: build it, install it into a fresh virtual environment
in a temporary folder, and run ``pmint demo``, ``render``, ``reference`` and ``compare
--reference`` there at tiny sizes.

Cost: ~1 s to build the wheel (with ``--no-build-isolation`` when hatchling is installed,
as the test extra does; otherwise pip fetches hatchling once), well under a second for the
venv, then seven pmint processes (~2-4 s each: import, scene loading, kernels from Dr.Jit's
disk cache). The fresh venv (no ``--system-site-packages``) gets only the wheel, installed
with ``--no-deps --no-index``; its dependencies (mitsuba, drjit, ... ~300 MB) are taken
from this environment through a ``.pth`` path line instead of being downloaded and
unpacked again, and ``pip check`` verifies that the wheel's declared dependencies are met
by them. ``PMINT_PACKAGING_FULL=1`` installs the dependencies for real (from the pip cache
or PyPI; minutes).
"""
from __future__ import annotations

import json
import os
import site
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FULL = os.environ.get("PMINT_PACKAGING_FULL") == "1"

# A user's own scene: no $res / $integrator parameters, not square.
USER_SCENE = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="6"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="50"/>
    <transform name="to_world"><lookat origin="0, 0.5, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
    <film type="hdrfilm"><integer name="width" value="12"/><integer name="height" value="10"/>
      <rfilter type="box"/></film>
  </sensor>
  <shape type="sphere"><bsdf type="diffuse"><rgb name="reflectance" value="0.6"/></bsdf></shape>
  <shape type="rectangle">
    <transform name="to_world"><rotate x="1" angle="90"/><translate y="2"/></transform>
    <emitter type="area"><rgb name="radiance" value="4"/></emitter>
  </shape>
  <shape type="rectangle">
    <transform name="to_world"><scale value="5"/><rotate x="1" angle="-90"/><translate y="-1"/></transform>
    <bsdf type="diffuse"/>
  </shape>
</scene>
"""


def _run(cmd, cwd, env, timeout=300):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} failed ({r.returncode}):\n" \
                              f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("packaging")
    dist, venv, work = tmp / "dist", tmp / "venv", tmp / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PMINT_REFERENCE_DIR", "VIRTUAL_ENV", "PYTHONHOME")}
    try:
        import hatchling  # noqa: F401
        isolation = ["--no-build-isolation"]
    except ImportError:
        isolation = []
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-w", str(dist),
          str(ROOT)], cwd=tmp, env=env)
    (wheel,) = dist.glob("pmint-*.whl")
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp, env=env)
    py = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", str(py)]
    if FULL:
        _run(pip + ["install", str(wheel)], cwd=tmp, env=env, timeout=1800)
    else:
        _run(pip + ["install", "--no-deps", "--no-index", str(wheel)], cwd=tmp, env=env)
        purelib = Path(subprocess.check_output(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            text=True).strip())
        # This environment's packages after the venv's own (a path line: its .pth files,
        # such as an editable pmint's, are not processed).
        (purelib / "zz_pmint_test_deps.pth").write_text(
            "\n".join(p for p in site.getsitepackages() if Path(p).is_dir()) + "\n")
    _run(pip + ["check"], cwd=tmp, env=env)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["PMINT_NO_PROGRESS"] = "1"
    (work / "my_scene.xml").write_text(USER_SCENE)
    return {"venv": venv, "work": work, "env": env, "wheel": wheel}


def test_wheel_is_small_and_carries_the_data(installed):
    import zipfile
    wheel = installed["wheel"]
    assert wheel.stat().st_size < 3 << 20, f"wheel is {wheel.stat().st_size / 1e6:.1f} MB"
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in ("cornell-box", "cornell-box-spheres", "pool", "torus-in-glass"):
        assert f"pmint/data/scenes/{name}.xml" in names
        assert f"pmint/data/reference_renders/{name}.json" in names
    assert "pmint/data/scenes/meshes/water.obj" in names
    assert "pmint/data/scenes/textures/sky.exr" in names


def test_installed_copy_is_used(installed):
    r = _run([str(installed["venv"] / "bin" / "python"), "-c",
              "import pmint, pmint.scenes as s; print(pmint.__file__); print(s.scenes_dir()); "
              "print(s.references_dir()); print(','.join(s.names()))"],
             cwd=installed["work"], env=installed["env"])
    module, scenes_dir, refs, names = r.stdout.split()
    venv = str(installed["venv"].resolve())
    assert module.startswith(venv) and scenes_dir.startswith(venv) and refs.startswith(venv)
    assert "cornell-box" in names.split(",")


def test_demo_render_reference_compare(installed):
    work, env = installed["work"], installed["env"]
    pmint = str(installed["venv"] / "bin" / "pmint")
    _run([pmint, "demo", "--res", "16", "--spp", "1", "--param", "global_photons=2000",
          "--param", "caustic_photons=2000", "-o", "demo.exr"], cwd=work, env=env)
    assert (work / "demo.png").is_file() and (work / "demo.json").is_file()
    _run([pmint, "render", "cornell-box", "--res", "16", "--spp", "2", "--integrator", "path",
          "-o", "box.exr"], cwd=work, env=env)
    assert (work / "box.exr").is_file() and (work / "box.png").is_file()
    _run([pmint, "reference", "my_scene.xml", "--spp", "16", "--passes", "2",
          "-o", "refs/my_ref.exr"], cwd=work, env=env)
    side = json.loads((work / "refs" / "my_ref.json").read_text())
    assert side["runs"] == 2 and side["spp_total"] == 16 and side["integrator"]["type"] == "path"
    assert (work / "refs" / "my_ref.var.exr").is_file()
    _run([pmint, "compare", "my_scene.xml", "--integrators", "path,vcm", "--spp", "1",
          "--reference", "refs/my_ref.exr", "-o", "cmp"], cwd=work, env=env)
    assert (work / "cmp" / "results.csv").read_text().count("\n") == 3
    # A bundled scene's bundled reference, from the wheel.
    _run([pmint, "compare", "cornell-box", "--integrators", "path", "--spp", "1", "--res", "16",
          "-o", "cmp2"], cwd=work, env=env)
    assert (work / "cmp2" / "grid.png").is_file()
