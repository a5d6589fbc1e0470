"""pmint registers with Mitsuba on import and after every variant change; bad input is refused."""
import os
import subprocess
import sys

import mitsuba as mi
import pytest

import pmint


def run(code):
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=300)


def test_import_before_variant_then_render():
    r = run("""
import pmint, mitsuba as mi, numpy as np
mi.set_variant('llvm_ad_rgb')
d = mi.cornell_box(); d['sensor']['film']['width'] = d['sensor']['film']['height'] = 8
d['integrator'] = {'type': 'photonmapper', 'global_photons': 2000, 'final_gather': False}
img = np.array(mi.render(mi.load_dict(d), spp=1))
assert img.shape == (8, 8, 3) and np.isfinite(img).all() and img.mean() > 0
mi.set_variant('llvm_ad_mono')
d['sensor']['film']['pixel_format'] = 'luminance'
img = np.array(mi.render(mi.load_dict(d), spp=1))
assert np.isfinite(img).all() and img.mean() > 0, img.shape
print('OK')
""")
    assert "OK" in r.stdout, r.stdout + r.stderr


def test_import_after_mitsuba():
    r = run("""
import mitsuba as mi
mi.set_variant('llvm_ad_rgb')
import pmint
integ = mi.load_string('<integrator version="3.0.0" type="photonmapper"><integer name="global_photons" value="1000"/></integrator>')
print('OK', integ.global_photons)
""")
    assert "OK 1000" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("variant,word", [("scalar_rgb", "scalar"),
                                          ("llvm_ad_spectral", "spectral"),
                                          ("llvm_ad_mono_polarized", "polarized")])
def test_unsupported_variants_refused(variant, word):
    r = run(f"""
import pmint, mitsuba as mi
mi.set_variant('{variant}')
try:
    mi.load_dict({{'type': 'photonmapper'}})
except Exception as e:
    print('REFUSED', e)
""")
    assert "REFUSED" in r.stdout and word in r.stdout, r.stdout + r.stderr


def test_every_integrator_registered():
    for name in pmint.INTEGRATORS:
        assert mi.load_dict({"type": name}) is not None


@pytest.mark.parametrize("params,word", [
    ({"global_photons": -1}, "global_photons"),
    ({"global_photons": 1.5}, "global_photons"),
    ({"global_lookup_radius": float("nan")}, "global_lookup_radius"),
    ({"global_lookup_radius": 0.0}, "global_lookup_radius"),
    ({"kernel": "gauss"}, "kernel"),
    ({"final_gather": 1}, "final_gather"),
    ({"max_depth": -3}, "max_depth"),
    ({"glossy_sampels": 3}, "glossy_sampels"),
])
def test_bad_parameters_name_the_parameter(params, word):
    with pytest.raises(Exception, match=word):
        mi.load_dict({"type": "photonmapper", **params})


def test_xml_integer_arrives_as_int():
    integ = mi.load_string('<integrator version="3.0.0" type="photonmapper">'
                           '<integer name="lookup_size" value="50"/>'
                           '<float name="caustic_lookup_radius" value="0.02"/>'
                           '<boolean name="hide_emitters" value="true"/>'
                           '<string name="kernel" value="cone"/></integrator>')
    assert integ.lookup_size == 50 and integ.hide_emitters and integ.kernel == "cone"
    assert abs(integ.caustic_lookup_radius - 0.02) < 1e-7
