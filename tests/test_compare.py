"""pmint.compare and ``pmint compare``: a tiny comparison on the glass/chrome Cornell box
produces the CSV, the plot and the grid, and its errors are recomputable from the images."""
import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import pmint
from pmint import cli, compare as cmp, metrics

SCENE = "cornell-box-spheres"
# Small photon maps: the test checks the bookkeeping, not the images' quality.
PARAMS = {"photonmapper": {"global_photons": 5000, "caustic_photons": 5000}}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    rows = cmp.compare(SCENE, ["path", "photonmapper"], spp=[1, 2], res=16, seed=3,
                       out_dir=out, integrator_params=PARAMS, verbose=False)
    return out, rows


def _png(path):
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_outputs_written(run):
    out, rows = run
    assert _png(out / "error_vs_time.png")
    assert _png(out / "grid.png")
    assert (out / "results.csv").is_file()
    info = json.loads((out / "results.json").read_text())
    assert info["res"] == 16 and info["seed"] == 3 and len(info["grid_crop_xywh"]) == 4
    assert [r["integrator_params"] for r in info["rows"]][2]["glossy_samples"] == 2
    assert len(rows) == 4
    for r in rows:
        assert (out / r["image_file"]).is_file()


def test_csv_columns_and_values(run):
    out, rows = run
    with open(out / "results.csv", newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        body = list(reader)
    assert tuple(header) == cmp.CSV_COLUMNS == (
        "scene", "integrator", "budget_kind", "budget", "spp", "wall_time_s", "rmse",
        "relmse", "mare", "image_file", "seed", "mitsuba_version", "machine")
    assert len(body) == 4
    table = cmp.read_csv(out / "results.csv")
    assert [(r["integrator"], r["spp"]) for r in table] == [
        ("path", 1), ("path", 2), ("photonmapper", 1), ("photonmapper", 2)]
    import mitsuba as mi
    for r in table:
        assert r["scene"] == SCENE and r["budget_kind"] == "spp" and r["seed"] == 3
        assert r["budget"] == r["spp"]
        assert r["wall_time_s"] > 0 and r["mitsuba_version"] == mi.__version__
        assert all(np.isfinite(r[k]) and r[k] > 0 for k in ("rmse", "relmse", "mare"))
        assert r["machine"]


def test_errors_recomputable_from_images(run):
    out, _ = run
    ref64, _, _ = metrics.load_reference(SCENE)
    mask64 = metrics.reference_mask(SCENE)
    # Independent 64 -> 16 box-downsampling: each pixel is a 4x4 block mean.
    ref = ref64.astype(np.float64).reshape(16, 4, 16, 4, 3).mean(axis=(1, 3))
    mask = mask64.reshape(16, 4, 16, 4).all(axis=(1, 3))
    for r in cmp.read_csv(out / "results.csv"):
        img = metrics.load_exr(out / r["image_file"])
        assert img.shape == (16, 16, 3)
        a, b = img[mask].astype(np.float64), ref[mask]
        expect = {"rmse": metrics.rmse(a, b), "relmse": metrics.relmse(a, b),
                  "mare": metrics.mean_abs_rel_error(a, b)}
        for k, v in expect.items():
            assert r[k] == pytest.approx(v, rel=1e-6), (r["image_file"], k)


def test_more_samples_less_error(run):
    _, rows = run
    path = {r["spp"]: r["rmse"] for r in rows if r["integrator"] == "path"}
    assert path[2] < path[1] * 1.5    # loose: 1-2 spp are noisy, but not wildly so


def test_time_budget(tmp_path):
    names = ["path"] + (["sppm"] if "sppm" in pmint.INTEGRATORS else [])
    rows = cmp.compare(SCENE, names, times=[0.3], res=16, out_dir=tmp_path, verbose=False,
                       integrator_params={"sppm": {"photon_count": 5000}}
                       if "sppm" in names else None)
    assert [r["integrator"] for r in rows] == names
    for r in rows:
        assert r["budget_kind"] == "time" and r["budget"] == 0.3 and r["spp"] >= 1
        assert 0 < r["wall_time_s"] < 10
    if "sppm" in names:
        assert rows[1]["integrator_params"]["timeout"] == 0.3
        assert rows[1]["integrator_params"]["iterations"] == -1


def test_reference_at_box_downsamples_exactly():
    ref64, _, _ = metrics.load_reference(SCENE)
    ref32, mask32, info = cmp.reference_at(SCENE, 32)
    assert ref32.shape == (32, 32, 3) and mask32.shape == (32, 32) and mask32.all()
    np.testing.assert_allclose(ref32[3, 5], ref64[6:8, 10:12].astype(np.float64).mean((0, 1)))
    assert cmp.reference_at(SCENE)[0].shape == ref64.shape
    with pytest.raises(ValueError, match="divisor"):
        cmp.reference_at(SCENE, 24)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="exactly one"):
        cmp.compare(SCENE, ["path"], out_dir=tmp_path, verbose=False)
    with pytest.raises(ValueError, match="exactly one"):
        cmp.compare(SCENE, ["path"], times=[1], spp=[1], out_dir=tmp_path, verbose=False)
    with pytest.raises(ValueError, match="positive"):
        cmp.compare(SCENE, ["path"], spp=[0], out_dir=tmp_path, verbose=False)
    with pytest.raises(ValueError, match="not compared"):
        cmp.compare(SCENE, ["path"], spp=[1], out_dir=tmp_path, verbose=False,
                    integrator_params={"photonmapper": {}})
    with pytest.raises(FileNotFoundError):
        cmp.compare("no-such-scene", ["path"], spp=[1], out_dir=tmp_path, verbose=False)


def test_detail_crop_finds_the_detailed_region():
    img = np.full((32, 32, 3), 0.2)
    img[20:28, 4:12] = np.indices((8, 8)).sum(0)[..., None] % 2   # a checkerboard
    x, y, w, h = cmp.detail_crop(img, size=8)
    assert (w, h) == (8, 8) and abs(x - 4) <= 1 and abs(y - 20) <= 1
    img[0:4, 24:28] = 50.0                                       # an "emitter" edge
    exclude = np.zeros((32, 32), bool)
    exclude[0:4, 24:28] = True
    x, y, _, _ = cmp.detail_crop(img, size=8, exclude=exclude)
    assert abs(x - 4) <= 1 and abs(y - 20) <= 1


def test_cli_compare_subprocess(tmp_path):
    out = tmp_path / "cli"
    proc = subprocess.run(
        [sys.executable, "-m", "pmint.cli", "compare", SCENE, "--integrators", "path",
         "--spp", "1", "2", "--res", "16", "--crop", "2,2,6,6", "-o", str(out)],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "path spp 2" in proc.stdout
    assert len(cmp.read_csv(out / "results.csv")) == 2
    assert _png(out / "grid.png") and _png(out / "error_vs_time.png")
    assert json.loads((out / "results.json").read_text())["grid_crop_xywh"] == [2, 2, 6, 6]


def test_cli_compare_errors(capsys):
    assert cli.main(["compare", SCENE, "--spp", "1", "--res", "15", "-o", "unused"]) == 2
    assert "divisor" in capsys.readouterr().err
    assert cli.main(["compare", SCENE, "--spp", "1", "--param", "glossy=2"]) == 2
    assert "INTEGRATOR.NAME=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["compare", SCENE, "--spp", "1", "--time", "2"])


def test_cli_param_parsing():
    assert cli._integrator_params(["photonmapper.glossy_samples=4", "sppm.alpha=0.5",
                                   "photonmapper.kernel=cone", "sppm.hide_emitters=true"]) == {
        "photonmapper": {"glossy_samples": 4, "kernel": "cone"},
        "sppm": {"alpha": 0.5, "hide_emitters": True}}


def test_cli_render_reports_progress(tmp_path, capsys):
    out = tmp_path / "r.exr"
    assert cli.main(["render", "cornell-box-spheres.xml", "--integrator", "path", "--res", "16",
                     "--spp", "2", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "rendering cornell-box-spheres.xml (16x16) with PathIntegrator, 2 spp" in text
    assert "rendered cornell-box-spheres.xml with PathIntegrator in" in text
    assert out.is_file() and out.with_suffix(".png").is_file()


def test_large_spp_split_into_averaged_renders(tmp_path, monkeypatch):
    # 16x16 pixels x 2 spp per render: 5 spp are three renders (2 + 2 + 1), averaged.
    monkeypatch.setattr(cmp, "MAX_LANES", 16 * 16 * 2)
    import mitsuba as mi
    sc = mi.load_file(str(cmp.resolve_scene(SCENE)), res="16", integrator="path")
    integ = mi.load_dict({"type": "path", "max_depth": 64})
    img, wall, _ = cmp._timed_render(mi, sc, integ, 5, 0, split=True)
    assert img.shape == (16, 16, 3) and np.isfinite(img).all() and wall > 0
    parts = [np.array(mi.render(sc, integrator=integ, spp=n, seed=s))
             for n, s in ((2, 0), (2, 7919), (1, 2 * 7919))]
    np.testing.assert_allclose(img, (2 * parts[0] + 2 * parts[1] + parts[2]) / 5,
                               rtol=1e-5, atol=1e-6)


TOLERANCE = cmp.TIME_TOLERANCE


@pytest.mark.parametrize("tolerance, ok", [(TOLERANCE, True), (float("inf"), False)])
def test_time_budget_met_where_the_calibration_line_misses(monkeypatch, tolerance, ok):
    """A render whose cost per sample falls with spp (t = 0.05 + 0.002 spp^0.7 s here, as
    pmint's batching makes it) is mis-calibrated from small renders: the calibrated render
    ends far off a 2 s budget, and the re-render by budget / wall brings it within
    TIME_TOLERANCE (without it, infinite tolerance, it stays off: the test can fail)."""
    wall_of = lambda spp: 0.05 + 0.002 * spp ** 0.7
    monkeypatch.setattr(cmp, "_timed_render",
                        lambda mi, sc, integ, spp, seed, split=False:
                        (np.zeros((1, 1, 3), np.float32), wall_of(spp), 0.0))
    monkeypatch.setattr(cmp, "TIME_TOLERANCE", tolerance)
    r = object.__new__(cmp._Renderer)
    r.mi, r.sc, r.name, r.params = None, None, "fake", {}
    r.base, r.progressive, r.split = object(), False, False
    _, spp, wall, _, _ = r.render("time", 2.0, 0, 1 << 24)
    assert (abs(wall / 2.0 - 1.0) <= TOLERANCE) == ok, (spp, wall)
