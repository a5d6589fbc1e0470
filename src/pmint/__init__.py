"""pmint: photon density estimation (photon mapping, SPPM/PPM, VCM/BDPT) for Mitsuba 3.

Importing pmint registers its integrators with Mitsuba for the current variant
and again after every later ``mi.set_variant``::

    import pmint            # before or after mitsuba; before is best (sets up LLVM)
    import mitsuba as mi
    mi.set_variant('llvm_ad_rgb')
    scene = mi.load_file('scenes/cornell-box-spheres.xml')   # <integrator type="photonmapper">
    image = mi.render(scene, spp=16)
"""
from __future__ import annotations

from . import llvm as _llvm

_llvm.configure()  # must precede the first drjit import in this process

import mitsuba as _mi  # noqa: E402

from .llvm import LLVMError  # noqa: E402,F401
from .variants import UnsupportedVariantError  # noqa: E402,F401
from . import registry as _registry  # noqa: E402

__version__ = "0.1.0"

#: Names of the integrator plugins pmint registers.
INTEGRATORS = _registry.NAMES

_registry.register_all()
_mi.detail.add_variant_callback(_registry.on_variant_change)
