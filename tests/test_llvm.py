"""A broken LLVM gives a clear error, never an abort inside LLVM; a working one is found."""
import glob
import os
import subprocess
import sys

import pytest

BROKEN = sorted(glob.glob("/usr/lib/x86_64-linux-gnu/libLLVM-1[456].so*") +
                glob.glob("/usr/lib/aarch64-linux-gnu/libLLVM-1[456].so*"))

SCRIPT = """
import pmint, mitsuba as mi
try:
    mi.set_variant('llvm_ad_rgb')
    d = mi.cornell_box()
    d['sensor']['film']['width'] = d['sensor']['film']['height'] = 8
    d['integrator'] = {'type': 'photonmapper', 'global_photons': 1000, 'final_gather': False}
    mi.render(mi.load_dict(d), spp=1)
except pmint.LLVMError as e:
    print('LLVMERROR', e)
    raise SystemExit(7)
print('RENDERED')
"""


def run(env_extra):
    env = dict(os.environ)
    env.pop("DRJIT_LIBLLVM_PATH", None)
    env.update(env_extra)
    return subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.skipif(not BROKEN, reason="no LLVM 14-16 on this machine to force")
def test_broken_llvm_gives_clear_error():
    r = run({"DRJIT_LIBLLVM_PATH": BROKEN[-1]})   # 15 or 16: Dr.Jit itself refuses 14
    out = r.stdout + r.stderr
    assert r.returncode == 7, out       # not a SIGABRT (-6) from inside LLVM
    assert "LLVMERROR" in out
    assert "LLVM 1" in out and "DRJIT_LIBLLVM_PATH" in out and "karellen-llvm-core" in out


def test_missing_llvm_gives_clear_error():
    r = run({"DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM.so"})
    out = r.stdout + r.stderr
    assert r.returncode != 0 and r.returncode > 0, out
    assert "LLVM" in out and "DRJIT_LIBLLVM_PATH" in out


def test_default_setup_finds_working_llvm():
    """With no DRJIT_LIBLLVM_PATH at all, a fresh process renders (the .pth / import hook)."""
    r = run({})
    assert "RENDERED" in r.stdout, r.stdout + r.stderr


def test_user_choice_is_respected():
    import _pmint_llvm
    good = _pmint_llvm.candidates()
    if not good:
        pytest.skip("no working LLVM candidate")
    code = "import os, pmint; print(os.environ['DRJIT_LIBLLVM_PATH'])"
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=good[-1])
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.stdout.strip() == good[-1]


def test_candidates_are_new_enough():
    import _pmint_llvm
    for path in _pmint_llvm.candidates():
        assert _pmint_llvm.version_from_name(path) >= _pmint_llvm.MIN_MAJOR
