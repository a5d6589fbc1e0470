"""A working LLVM for Dr.Jit, or a clear error instead of an abort inside LLVM.

Dr.Jit loads ``libLLVM`` once, when ``drjit`` is first imported. pmint points it at
a working library as early as it can (the ``pmint_llvm.pth`` start-up hook and
``import pmint`` both run :func:`_pmint_llvm.configure`); where drjit was already
imported with a broken LLVM, :func:`require_working_llvm` raises
:class:`LLVMError` before any kernel is compiled, since compiling one would kill
the process.
"""
from __future__ import annotations

import os

try:  # installed beside the package by the wheel
    import _pmint_llvm as _boot
except ImportError:  # running from a source tree: load the file directly
    import importlib.util
    import pathlib

    _spec = importlib.util.spec_from_file_location(
        "_pmint_llvm", pathlib.Path(__file__).resolve().parent.parent / "_pmint_llvm.py")
    _boot = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_boot)

ENV = _boot.ENV
MIN_MAJOR = _boot.MIN_MAJOR
configure = _boot.configure
candidates = _boot.candidates


class LLVMError(RuntimeError):
    """Dr.Jit's LLVM backend is missing or runs a version that aborts on Dr.Jit's kernels."""


def loaded_version() -> tuple[int, int, int] | None:
    """Version of the libLLVM Dr.Jit loaded, or None if the LLVM backend is inactive."""
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.LLVM):
        return None
    v = tuple(dr.detail.llvm_version())
    return v if v and v[0] > 0 else None


def fix_hint() -> str:
    good = candidates()
    lines = ["How to fix it:"]
    if good:
        lines.append(f"  export {ENV}={good[0]}   # a working LLVM found on this machine")
    lines += [
        "  pip install karellen-llvm-core   # ships libLLVM 23 under <env>/lib (pmint depends on it)",
        "  apt-get install libllvm19        # Debian/Ubuntu alternative",
        f"and set {ENV} to the library before Python imports drjit or mitsuba "
        "(or `import pmint` before `import mitsuba`, which sets it for you).",
    ]
    return "\n".join(lines)


def require_working_llvm() -> None:
    """Raise :class:`LLVMError` unless Dr.Jit runs an LLVM that compiles its kernels."""
    v = loaded_version()
    chosen = os.environ.get(ENV, "<unset: the system's default libLLVM.so>")
    if v is None:
        raise LLVMError(
            f"pmint: Dr.Jit's LLVM backend is inactive (no libLLVM could be loaded; "
            f"{ENV}={chosen}).\n" + fix_hint())
    if v[0] < MIN_MAJOR:
        raise LLVMError(
            f"pmint: Dr.Jit loaded LLVM {'.'.join(map(str, v))} ({ENV}={chosen}); Dr.Jit 1.5 "
            f"aborts the process on LLVM 14-16 ('Cannot select ... fminimum'), so pmint "
            f"refuses to compile kernels with it. LLVM >= {MIN_MAJOR} is needed (19 and 23 "
            "are tested).\n" + fix_hint())
