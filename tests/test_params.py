"""Mitsuba 0.5/0.6 parameter names (pmint.params.LEGACY): complete old-style scene files load
and render, scheduling-only names give one INFO line each, typos are still rejected."""
from __future__ import annotations

import logging

import mitsuba as mi
import numpy as np
import pytest

from pmint import params as P

# A Mitsuba 0.5 scene file as published: version 0.5.0 (Mitsuba 3 upgrades its camelCase
# names to snake_case itself: maxPasses -> max_passes), an sppm block of 0.5 names.
SCENE_05 = """<?xml version="1.0" encoding="utf-8"?>
<scene version="0.5.0">
  <integrator type="{type}">
{params}
  </integrator>
  <sensor type="perspective">
    <float name="fov" value="40"/>
    <transform name="toWorld">
      <lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/>
    </transform>
    <sampler type="independent">
      <integer name="sampleCount" value="2"/>
    </sampler>
    <film type="hdrfilm">
      <integer name="width" value="8"/>
      <integer name="height" value="8"/>
      <rfilter type="box"/>
    </film>
  </sensor>
  <bsdf type="diffuse" id="white">
    <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
  </bsdf>
  <shape type="sphere">
    <float name="radius" value="0.6"/>
    <bsdf type="dielectric"/>
  </shape>
  <shape type="rectangle">
    <transform name="toWorld">
      <scale value="3"/>
      <translate z="-1"/>
    </transform>
    <ref id="white"/>
  </shape>
  <shape type="rectangle">
    <transform name="toWorld">
      <scale value="0.5"/>
      <rotate x="1" angle="180"/>
      <translate z="2"/>
    </transform>
    <emitter type="area">
      <rgb name="radiance" value="10, 10, 10"/>
    </emitter>
  </shape>
</scene>
"""

SPPM_05 = """
    <integer name="maxDepth" value="6"/>
    <integer name="photonCount" value="5000"/>
    <float name="initialRadius" value="0.05"/>
    <float name="alpha" value="0.7"/>
    <integer name="maxPasses" value="3"/>
    <boolean name="strictNormals" value="true"/>
    <integer name="granularity" value="100"/>"""

PHOTONMAPPER_06 = """
    <integer name="directSamples" value="2"/>
    <integer name="glossySamples" value="4"/>
    <integer name="maxDepth" value="6"/>
    <integer name="rrDepth" value="3"/>
    <integer name="globalPhotons" value="3000"/>
    <integer name="causticPhotons" value="3000"/>
    <float name="globalLookupRadius" value="0.06"/>
    <float name="causticLookupRadius" value="0.02"/>
    <integer name="lookupSize" value="60"/>
    <integer name="granularity" value="0"/>
    <boolean name="hideEmitters" value="false"/>"""

BDPT_06 = """
    <integer name="maxDepth" value="5"/>
    <boolean name="lightImage" value="true"/>
    <boolean name="sampleDirect" value="true"/>
    <integer name="rrDepth" value="4"/>"""


def _load(tmp_path, version, type_, block):
    """version 0.x: the whole file as Mitsuba 0.5/0.6 wrote it; 3.0.0: a Mitsuba 3 scene with
    the old integrator block pasted in (the camelCase names reach the plugin)."""
    text = SCENE_05.format(type=type_, params=block).replace("0.5.0", version)
    if version.startswith("3"):
        text = text.replace('"toWorld"', '"to_world"').replace('"sampleCount"', '"sample_count"')
    f = tmp_path / f"{type_}.xml"
    f.write_text(text)
    return mi.load_file(str(f))


@pytest.mark.parametrize("version", ["0.5.0", "3.0.0"])
def test_sppm_05_scene(tmp_path, caplog, version):
    """0.5.0: Mitsuba 3 hands the integrator snake_case names; 3.0.0: the camelCase ones."""
    with caplog.at_level(logging.INFO, logger="pmint"):
        scene = _load(tmp_path, version, "sppm", SPPM_05)
    integ = scene.integrator()
    assert (integ.max_depth, integ.photon_count, integ.iterations) == (6, 5000, 3)
    assert integ.initial_radius == pytest.approx(0.05) and integ.alpha == pytest.approx(0.7)
    lines = [r.getMessage() for r in caplog.records if "Mitsuba 0.6 parameter" in r.getMessage()]
    assert len(lines) == 2, lines          # granularity, strictNormals: one line each
    assert any("granularity" in m and "ignored" in m for m in lines)
    assert any("strict" in m and "geometric normal" in m for m in lines)
    img = np.array(mi.render(scene))
    assert img.shape == (8, 8, 3) and np.isfinite(img).all() and img.max() > 0
    assert integ.stats["iterations"] == 3


def test_photonmapper_06_scene(tmp_path):
    integ = _load(tmp_path, "3.0.0", "photonmapper", PHOTONMAPPER_06).integrator()
    assert (integ.direct_samples, integ.glossy_samples, integ.max_depth, integ.rr_depth) == \
        (2, 4, 6, 3)
    assert (integ.global_photons, integ.caustic_photons, integ.lookup_size) == (3000, 3000, 60)
    assert integ.global_lookup_radius == pytest.approx(0.06)
    assert integ.caustic_lookup_radius == pytest.approx(0.02)


def test_photonmapper_06_scene_upgraded_names_render(tmp_path):
    scene = _load(tmp_path, "0.6.0", "photonmapper", PHOTONMAPPER_06)
    img = np.array(mi.render(scene, spp=1))
    assert np.isfinite(img).all() and img.max() > 0


@pytest.mark.parametrize("version", ["0.5.0", "3.0.0"])
def test_bdpt_06_scene(tmp_path, version):
    integ = _load(tmp_path, version, "bdpt", BDPT_06).integrator()
    assert (integ.max_depth, integ.rr_depth, integ.mode) == (5, 4, "bpt")


def test_bdpt_light_image_false_is_an_error_naming_it():
    with pytest.raises(Exception, match="lightImage.*not available.*light tracing"):
        mi.load_dict({"type": "bdpt", "lightImage": False})
    with pytest.raises(Exception, match="sample_direct.*not available"):
        mi.load_dict({"type": "vcm", "sample_direct": False})


def test_typos_still_rejected_with_a_hint():
    with pytest.raises(Exception, match=r"unknown parameter\(s\) 'maxPases'.*did you mean "
                                        r"'maxPasses'"):
        mi.load_dict({"type": "sppm", "maxPases": 3})
    with pytest.raises(Exception, match="unknown parameter.*'photon_cont'.*'photon_count'"):
        mi.load_dict({"type": "ppm", "photon_cont": 3})


def test_old_and_new_name_together_is_an_error():
    with pytest.raises(Exception, match="'maxPasses'.*'iterations'.*together"):
        mi.load_dict({"type": "sppm", "maxPasses": 3, "iterations": 4})


def test_bad_value_names_old_and_new_parameter():
    with pytest.raises(Exception, match=r"'iterations' \(given as Mitsuba 0.6 'maxPasses'\) "
                                        r"must be an integer"):
        mi.load_dict({"type": "sppm", "maxPasses": 0.5})


def test_legacy_name_without_counterpart_is_rejected_by_name():
    """volumePhotons maps to volume_photons; an integrator without it says so (or, once the
    photon mapper has a volume map, takes it)."""
    try:
        integ = mi.load_dict({"type": "photonmapper", "volumePhotons": 100})
    except Exception as e:
        assert "volumePhotons" in str(e) and "volume_photons" in str(e)
    else:
        assert getattr(integ, "volume_photons") == 100


def test_scheduling_only_one_info_line_each(caplog):
    with caplog.at_level(logging.INFO, logger="pmint"):
        mi.load_dict({"type": "ppm", "granularity": 10, "autoCancelGathering": True,
                      "blockSize": 32, "photonCount": 1000})
    lines = [r.getMessage() for r in caplog.records if "Mitsuba 0.6 parameter" in r.getMessage()]
    assert len(lines) == 3 and all("ignored" in m for m in lines)


def test_params_class_directly():
    props = mi.Properties()
    props["maxDepth"] = 7
    props["lookupRadius"] = 0.1
    p = P.Params(props, "photonmapper", legacy=True)
    assert p.int("max_depth", -1) == 7
    assert p.float("global_lookup_radius", 0.05) == pytest.approx(0.1)
    p.finish()
    # Without legacy=..., old names are unknown parameters.
    props = mi.Properties()
    props["maxDepth"] = 7
    p = P.Params(props, "photonmapper")
    p.int("max_depth", -1)
    with pytest.raises(ValueError, match="unknown parameter.*'maxDepth'"):
        p.finish()


def test_snake_case_matches_mitsuba_upgrade():
    assert P.snake_case("maxPasses") == "max_passes"
    assert P.snake_case("autoCancelGathering") == "auto_cancel_gathering"
    assert P.snake_case("rrDepth") == "rr_depth"
    assert P.snake_case("alpha") == "alpha"
