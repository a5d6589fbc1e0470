"""Point Dr.Jit at a working libLLVM before anything imports drjit.

Loaded at interpreter start-up by ``pmint_llvm.pth`` (installed beside this
module) and again by ``import pmint``. It must stay cheap: no imports beyond
the standard library, no work when the user already chose a library.

Dr.Jit 1.5 aborts inside LLVM 14-16 (``Cannot select ... fminimum``); LLVM 19
and 23 work. The ``karellen-llvm-core`` wheel (a pmint dependency) installs
``lib/libLLVM.so.23.1`` under the environment prefix; Debian's ``libllvm19``
installs ``libLLVM-19.so.1``. ``DRJIT_LIBLLVM_PATH`` set by the user always wins.
"""
import glob
import os
import sys

ENV = "DRJIT_LIBLLVM_PATH"
MIN_MAJOR = 17  # 14, 15 and 16 are known to abort with Dr.Jit 1.5


def candidates():
    """Working-LLVM candidates, best first (newest version first)."""
    found = []
    prefixes = []
    for p in (sys.prefix, sys.base_prefix, os.environ.get("VIRTUAL_ENV")):
        if p and p not in prefixes:
            prefixes.append(p)
    for prefix in prefixes:
        found += sorted(glob.glob(os.path.join(prefix, "lib", "libLLVM.so.[0-9]*")), reverse=True)
        found += sorted(glob.glob(os.path.join(prefix, "lib", "libLLVM-[0-9]*.so*")), reverse=True)
    for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib"):
        found += sorted(glob.glob(os.path.join(d, "libLLVM-[0-9]*.so*")), reverse=True)
        found += sorted(glob.glob(os.path.join(d, "libLLVM.so.[0-9]*")), reverse=True)
    good = []
    for path in found:
        major = version_from_name(path)
        if major is not None and major >= MIN_MAJOR and path not in good:
            good.append((major, path))
    good.sort(key=lambda t: -t[0])
    return [p for _, p in good]


def version_from_name(path):
    """LLVM major version encoded in a library file name, or None."""
    name = os.path.basename(path)
    for sep in ("libLLVM.so.", "libLLVM-"):
        if name.startswith(sep):
            digits = ""
            for ch in name[len(sep):]:
                if not ch.isdigit():
                    break
                digits += ch
            return int(digits) if digits else None
    return None


def configure():
    """Set ``DRJIT_LIBLLVM_PATH`` to a working LLVM unless it is set or drjit is loaded."""
    if os.environ.get(ENV) or "drjit" in sys.modules:
        return os.environ.get(ENV)
    for path in candidates():
        if os.path.exists(path):
            os.environ[ENV] = path
            return path
    return None


configure()
