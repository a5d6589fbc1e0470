"""``pmint render / reference / compare`` and pmint.scenes, in-process at tiny sizes: the
outputs they write, and a clear error for each kind of bad input."""
from __future__ import annotations

import json

import mitsuba as mi
import numpy as np
import pytest

from pmint import cli, compare as cmp, metrics, progress, reference as R, scenes

from test_packaging import USER_SCENE
from test_references import REQUIRED


@pytest.fixture
def user_scene(tmp_path):
    f = tmp_path / "my_scene.xml"
    f.write_text(USER_SCENE)
    return f


def _main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


# ---------------------------------------------------------------------------- scenes

def test_bundled_scene_names_and_paths():
    names = scenes.names()
    assert {"cornell-box", "cornell-box-spheres", "pool", "caustic-point"} <= set(names)
    p = scenes.path("cornell-box")
    assert p.is_file() and p.name == "cornell-box.xml"
    assert scenes.path("cornell-box.xml") == p
    assert scenes.resolve("pool") == scenes.path("pool")
    assert scenes.reference("cornell-box").is_file()
    assert scenes.reference("not-a-scene") is None
    assert all(d.is_file() for d in scenes.dependencies(scenes.path("torus-in-glass")))


def test_unknown_scene_lists_bundled():
    with pytest.raises(FileNotFoundError, match="no bundled scene 'nope'.*cornell-box"):
        scenes.path("nope")
    with pytest.raises(FileNotFoundError, match="'nope.xml'.*bundled scenes: .*pool"):
        scenes.resolve("nope.xml")


def test_missing_mesh_named(tmp_path, capsys):
    f = tmp_path / "broken.xml"
    f.write_text(USER_SCENE.replace(
        '<shape type="sphere">',
        '<shape type="obj"><string name="filename" value="meshes/gone.obj"/></shape>'
        '<shape type="sphere">'))
    with pytest.raises(FileNotFoundError, match="gone.obj"):
        scenes.check_dependencies(f)
    for cmd in (["render", f], ["reference", f, "-o", tmp_path / "r.exr"]):
        rc, _, err = _main(capsys, *cmd)
        assert rc == 2 and "missing file" in err and "gone.obj" in err


# ---------------------------------------------------------------------------- render

def test_param_values_typed_like_xml():
    assert cli._plain_params(["a=5", "b=0.5", "c=true", "d=False", "e=global", "f=-1"]) == \
        {"a": 5, "b": 0.5, "c": True, "d": False, "e": "global", "f": -1}
    assert type(cli._plain_params(["a=5"])["a"]) is int
    with pytest.raises(ValueError, match="NAME=VALUE"):
        cli._plain_params(["novalue"])


def test_render_param_writes_exr_png_json(tmp_path, capsys):
    out = tmp_path / "r" / "img.exr"
    rc, stdout, _ = _main(capsys, "render", "cornell-box", "--res", "8", "--spp", "2",
                          "--integrator", "sppm", "--param", "photon_count=3000",
                          "--param", "radius_mode=global", "-o", out)
    assert rc == 0, stdout
    assert out.is_file() and out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["integrator"] == "sppm" and info["params"] == {"photon_count": 3000,
                                                               "radius_mode": "global"}
    assert info["stats"]["iterations"] == 2 and info["stats"]["photon_paths"] == 6000
    assert info["resolution"] == [8, 8] and info["variant"] == "llvm_ad_rgb"
    assert metrics.load_exr(out).shape == (8, 8, 3)


def test_render_time_budget(tmp_path, capsys):
    out = tmp_path / "t.exr"
    rc, stdout, _ = _main(capsys, "render", "cornell-box", "--res", "8", "--integrator", "vcm",
                          "--time", "0.5", "-o", out)
    assert rc == 0, stdout
    stats = json.loads(out.with_suffix(".json").read_text())["stats"]
    assert stats["stopped_by"] == "timeout" and stats["iterations"] >= 1


def test_render_time_needs_timeout(tmp_path, capsys):
    rc, _, err = _main(capsys, "render", "cornell-box", "--res", "8", "--integrator",
                       "photonmapper", "--time", "1", "-o", tmp_path / "x.exr")
    assert rc == 2 and "--time needs an integrator with a 'timeout'" in err


def test_render_variant_after_command(tmp_path, capsys):
    out = tmp_path / "m.exr"
    rc, stdout, _ = _main(capsys, "render", "cornell-box", "--variant", "llvm_ad_mono",
                          "--res", "8", "--spp", "1", "--integrator", "path", "-o", out)
    assert rc == 0, stdout
    assert json.loads(out.with_suffix(".json").read_text())["variant"] == "llvm_ad_mono"


def test_bad_names(tmp_path, capsys):
    rc, _, err = _main(capsys, "render", "no-such-scene")
    assert rc == 2 and "bundled scenes:" in err and "cornell-box" in err
    rc, _, err = _main(capsys, "render", "cornell-box", "--integrator", "pathh")
    assert rc == 2 and "'pathh' is not registered" in err and "photonmapper" in err
    rc, _, err = _main(capsys, "compare", "cornell-box", "--integrators", "path,sppmm",
                       "--spp", "1", "-o", tmp_path)
    assert rc == 2 and "'sppmm' is not registered" in err and "vcm" in err
    rc, _, err = _main(capsys, "reference", "cornell-box", "--integrator", "nope",
                       "-o", tmp_path / "r.exr")
    assert rc == 2 and "'nope' is not registered" in err and "volpath" in err


def test_refused_scene_feature_is_a_clean_error(tmp_path, capsys):
    """An integrator that does not handle a scene feature (point-plane's orthographic sensor
    in vcm, bdpt): exit status 2 and its refusal on stderr, naming the sensor and what to
    use instead; sppm renders the scene."""
    for name in ("vcm", "bdpt"):
        rc, _, err = _main(capsys, "render", "point-plane", "--res", "8", "--integrator", name,
                           "-o", tmp_path / f"{name}.exr")
        assert rc == 2 and "sensor" in err and "orthographic" in err.lower() and \
            "Traceback" not in err, err
    rc, _, err = _main(capsys, "render", "point-plane", "--res", "8", "--integrator", "sppm", "--param",
                       "photon_count=5000", "--param", "iterations=1", "-o", tmp_path / "s.exr")
    assert rc == 0 and (tmp_path / "s.exr").exists(), err


# ---------------------------------------------------------------------------- reference

def test_reference_of_a_user_scene(user_scene, tmp_path, capsys):
    out = tmp_path / "refs" / "mine.exr"
    rc, _, err = _main(capsys, "reference", user_scene, "--spp", "16", "--passes", "4",
                       "-o", out)
    assert rc == 0, err
    side = json.loads(out.with_name("mine.json").read_text())
    for key, tp in REQUIRED.items():
        assert isinstance(side[key], tp), key           # the bundled references' sidecar
    assert side["integrator"] == {"type": "path"} and side["runs"] == 4
    assert side["spp_per_run"] == 4 and side["seeds"] == [1_000_000 + k for k in range(4)]
    assert side["res"] == 12 and side["height"] == 10 and side["files"]["variance"] == "mine.var.exr"
    mean, var, _ = metrics.load_reference(out.with_name("mine.json"))
    assert mean.shape == (10, 12, 3) and (var >= 0).all() and var.max() > 0 and mean.max() > 0


def test_reference_time_budget(user_scene, tmp_path, capsys):
    out = tmp_path / "t.exr"
    rc, _, err = _main(capsys, "reference", user_scene, "--time", "1", "--pass-spp", "2",
                       "-o", out)
    assert rc == 0, err
    side = json.loads(out.with_name("t.json").read_text())
    assert side["time_budget_s"] == 1.0 and side["runs"] >= 2 and side["spp_per_run"] == 2
    assert side["spp_total"] == 2 * side["runs"]


def test_reference_warns_about_unreachable_paths(tmp_path, capsys):
    """caustic-point: a point light's caustic through glass, which path cannot sample."""
    rc, _, err = _main(capsys, "reference", "caustic-point", "--res", "8", "--spp", "4",
                       "--passes", "2", "-o", tmp_path / "cp.exr")
    assert rc == 0
    assert "warning: path cannot sample light" in err and "--integrator vcm" in err
    side = json.loads((tmp_path / "cp.json").read_text())
    assert any("cannot sample" in n for n in side["notes"])
    # The diffuse box has no such paths: no warning.
    mi.set_variant("llvm_ad_rgb")
    box = mi.load_file(str(scenes.path("cornell-box")), res="8", integrator="path")
    assert R.reachability_warnings(box, "path") == []
    cp = mi.load_file(str(scenes.path("caustic-point")), res="8", integrator="path")
    assert R.reachability_warnings(cp, "vcm") == []


def test_default_integrator_volpath_with_media(tmp_path):
    f = tmp_path / "fog.xml"
    f.write_text(USER_SCENE.replace('<shape type="sphere">',
                                    '<shape type="sphere"><medium type="homogeneous" '
                                    'name="interior"/>'))
    assert R.default_integrator(f) == "volpath"
    assert R.default_integrator(scenes.path("cornell-box")) == "path"


def test_tools_make_reference_wrapper(tmp_path):
    """tools/make_reference.py's interface writes the bundled references' format."""
    assert R.tools_main([str(scenes.path("cornell-box")), "--res", "8", "--spp", "8",
                         "--runs", "2", "--out", str(tmp_path)]) == 0
    side = json.loads((tmp_path / "cornell-box.json").read_text())
    for key, tp in REQUIRED.items():
        assert isinstance(side[key], tp), key
    assert side["scene_file"] == "scenes/cornell-box.xml"
    assert side["integrator"] == {"type": "path", "max_depth": 64}
    assert side["files"] == {"mean": "cornell-box.exr", "variance": "cornell-box.var.exr"}


# ---------------------------------------------------------------------------- compare

@pytest.fixture
def user_ref(user_scene, tmp_path):
    mi.set_variant("llvm_ad_rgb")
    out = tmp_path / "ref" / "user.exr"
    R.render_reference(user_scene, out, spp=8, runs=2, say=lambda m: None)
    return out


def test_compare_with_reference_and_mask(user_scene, user_ref, tmp_path, capsys):
    mask = np.full((10, 12), 255, np.uint8)
    mask[:, :6] = 0                                          # left half excluded
    mi.Bitmap(mask).write(str(tmp_path / "mask.png"))
    out = tmp_path / "cmp"
    rc, stdout, err = _main(capsys, "compare", user_scene, "--integrators", "path",
                            "--spp", "1", "2", "--reference", user_ref,
                            "--mask", tmp_path / "mask.png", "-o", out)
    assert rc == 0, err
    info = json.loads((out / "results.json").read_text())
    assert info["reference_file"] == str(user_ref) and info["mask_file"].endswith("mask.png")
    ref = metrics.load_exr(user_ref).astype(np.float64)
    keep = mask > 0
    for r in cmp.read_csv(out / "results.csv"):
        img = metrics.load_exr(out / r["image_file"]).astype(np.float64)
        assert r["rmse"] == pytest.approx(metrics.rmse(img[keep], ref[keep]), rel=1e-6)
        assert r["rmse"] != pytest.approx(metrics.rmse(img, ref), rel=1e-6)


def test_compare_resolution_mismatch(user_scene, tmp_path, capsys):
    other = tmp_path / "other.exr"
    R.write_exr(other, np.ones((16, 16, 3), np.float32))
    rc, _, err = _main(capsys, "compare", user_scene, "--integrators", "path", "--spp", "1",
                       "--reference", other, "-o", tmp_path / "c")
    assert rc == 2 and "resolution mismatch" in err and "12x10" in err and "16x16" in err
    with pytest.raises(ValueError, match="mask .* is 8x8, the reference is 16x16"):
        mi.Bitmap(np.zeros((8, 8), np.uint8)).write(str(tmp_path / "m8.png"))
        cmp.reference_at("other", reference=other, mask=tmp_path / "m8.png")


def test_compare_user_scene_without_reference_says_how(user_scene, tmp_path, capsys):
    rc, _, err = _main(capsys, "compare", user_scene, "--integrators", "path", "--spp", "1",
                       "-o", tmp_path / "c")
    assert rc == 2 and "pmint reference" in err and "--reference" in err


def test_reference_sidecar_mask_is_read(tmp_path):
    ref = tmp_path / "lt.exr"
    R.write_exr(ref, np.ones((8, 8, 3), np.float32))
    valid = np.ones((8, 8), np.float32)
    valid[0] = 0
    R.write_exr(tmp_path / "lt.mask.exr", valid)
    (tmp_path / "lt.json").write_text(json.dumps({"files": {"mean": "lt.exr",
                                                            "valid_mask": "lt.mask.exr"}}))
    _, m, info = cmp.reference_at("lt", reference=ref)
    assert not m[0].any() and m[1:].all() and info["reference_file"] == str(ref)
    _, m2, _ = cmp.reference_at("lt", res=4, reference=ref)
    assert not m2[0].any() and m2[1:].all()


# ---------------------------------------------------------------------------- progress

def test_progress_quiet_without_terminal(monkeypatch):
    monkeypatch.delenv("PMINT_PROGRESS", raising=False)
    monkeypatch.delenv("CI", raising=False)          # CI runs this suite with CI=true
    monkeypatch.delenv("PMINT_NO_PROGRESS", raising=False)
    assert not progress.enabled()                  # pytest captures stderr: not a TTY
    with progress.bar(total=3) as b:
        assert b.disable
    monkeypatch.setenv("PMINT_PROGRESS", "1")
    assert progress.enabled()
    monkeypatch.delenv("PMINT_PROGRESS")

    class Tty:
        def isatty(self):
            return True
    assert progress.enabled(Tty())
    monkeypatch.setenv("CI", "true")
    assert not progress.enabled(Tty())
