"""Reading integrator parameters from Mitsuba ``Properties``: one name, one default, one check.

``props.get(key, default)`` does no type conversion (an XML ``<integer>`` arrives
as int, a dict ``1`` stays int, ``<float>`` as float), so every accessor here
converts, checks the range and raises ``ValueError`` naming the parameter and
the integrator. Every key an integrator accepts must be read, or Mitsuba warns
about unreferenced properties; :meth:`Params.finish` rejects unknown keys.

Old scenes. ``Params(props, plugin, legacy=True)`` also accepts the parameter names
that Mitsuba 0.5/0.6 documented for that plugin (:data:`LEGACY`): a name with a
meaning here is read as its new name (``maxPasses`` as ``iterations``), a
scheduling-only one (``granularity``) is accepted with one INFO line, and a value
that asks for something pmint does not do is an error naming the old parameter.
Mitsuba 3 itself renames the properties of a ``<scene version="0.x">`` file to
snake_case (``maxPasses`` -> ``max_passes``), so both spellings are looked up.
Anything else is still an unknown parameter.
"""
from __future__ import annotations

import difflib
import logging
import math
import re
from dataclasses import dataclass

log = logging.getLogger("pmint")


@dataclass(frozen=True)
class Ignored:
    """A Mitsuba 0.6 parameter accepted without effect; ``why`` goes into the INFO line."""
    why: str


@dataclass(frozen=True)
class Always:
    """A Mitsuba 0.6 boolean whose only value here is ``value`` (pmint always does it):
    that value is accepted with an INFO line, the other one is an error."""
    value: bool
    why: str


_SCHEDULING = Ignored("work-unit scheduling of Mitsuba 0.6's parallel scheduler; "
                      "Dr.Jit vectorizes each pass instead")
_CANCEL = Ignored("Mitsuba 0.6 cancelled photon gathering that stored too few photons; "
                  "pmint traces the photon count it is given")
_SIDES = Always(True, "pmint's estimators always test which side of the surface a photon "
                      "arrived from with the geometric normal (strictNormals=true)")

_COMMON = {
    "maxDepth": "max_depth", "rrDepth": "rr_depth", "hideEmitters": "hide_emitters",
    "strictNormals": _SIDES, "granularity": _SCHEDULING,
    "autoCancel": _CANCEL, "autoCancelGathering": _CANCEL,
    "gatherLocally": Ignored("pmint renders on one machine per process"),
    "blockSize": Ignored("image-block size of Mitsuba 0.6's scheduler; Dr.Jit renders "
                         "the whole image in one kernel"),
}
_PROGRESSIVE = {**_COMMON, "photonCount": "photon_count", "initialRadius": "initial_radius",
                "alpha": "alpha", "maxPasses": "iterations"}

#: plugin -> {Mitsuba 0.5/0.6 name: new name | Ignored | Always}. The 0.6 documentation's
#: parameters of photonmapper, sppm, ppm and bdpt, and those the 0.6 sources read.
LEGACY: dict[str, dict] = {
    "photonmapper": {
        **_COMMON,
        "directSamples": "direct_samples", "glossySamples": "glossy_samples",
        "maxSpecularDepth": "max_specular_depth",
        "globalPhotons": "global_photons", "causticPhotons": "caustic_photons",
        "volumePhotons": "volume_photons",
        "globalLookupRadius": "global_lookup_radius", "lookupRadius": "global_lookup_radius",
        "causticLookupRadius": "caustic_lookup_radius",
        "lookupSize": "lookup_size", "globalLookupSize": "lookup_size",
        "causticLookupSize": "caustic_lookup_size", "volumeLookupSize": "volume_lookup_size",
    },
    "sppm": _PROGRESSIVE,
    "ppm": _PROGRESSIVE,
    "bdpt": {
        **_COMMON,
        "lightImage": Always(True, "bdpt always includes light tracing (paths with one eye "
                                   "vertex, splatted to the image)"),
        "sampleDirect": Always(True, "bdpt always samples emitters directly (next event "
                                     "estimation at every eye vertex)"),
    },
}
LEGACY["vcm"] = LEGACY["bdpt"]


def snake_case(name: str) -> str:
    """``maxPasses`` -> ``max_passes``, as Mitsuba 3 upgrades a version 0.x scene file."""
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name).lower()


class Params:
    def __init__(self, props, plugin: str, legacy: dict | bool | None = None):
        self.props = props
        self.plugin = plugin
        self.read: set[str] = set()
        #: new name -> (old name as given, value): legacy parameters read as their new name
        self.aliased: dict[str, tuple[str, object]] = {}
        self.accepted: set[str] = set()     # legacy keys consumed (ignored or checked)
        if legacy is True:
            legacy = LEGACY.get(plugin, _COMMON)
        table = {}
        self.legacy_names = sorted(legacy or {})
        for old, new in (legacy or {}).items():
            table[old] = (old, new)
            table.setdefault(snake_case(old), (old, new))
        for key in list(props.keys()):
            if key not in table:
                continue
            old, new = table[key]
            if isinstance(new, str) and new == key:
                continue                        # already the new name (maxDepth -> max_depth)
            value = props.get(key)              # marks the property as read for Mitsuba
            self.accepted.add(key)
            if isinstance(new, str):
                if new in props or new in self.aliased:
                    other = new if new in props else self.aliased[new][0]
                    raise ValueError(f"{plugin}: parameter '{key}' (Mitsuba 0.6 name of "
                                     f"'{new}') given together with '{other}'")
                self.aliased[new] = (key, value)
            elif isinstance(new, Always):
                if not isinstance(value, bool):
                    raise ValueError(f"{plugin}: parameter '{key}' must be a boolean, "
                                     f"got {value!r}")
                if value != new.value:
                    raise ValueError(f"{plugin}: parameter '{key}'={str(value).lower()} "
                                     f"(Mitsuba 0.6) is not available: {new.why}")
                log.info("%s: Mitsuba 0.6 parameter '%s' accepted: %s", plugin, key, new.why)
            else:
                log.info("%s: Mitsuba 0.6 parameter '%s' accepted and ignored (%s)",
                         plugin, key, new.why)

    def _raw(self, key, default):
        self.read.add(key)
        if key in self.aliased:
            return self.aliased[key][1]
        if key in self.props:
            return self.props.get(key)
        return default

    def error(self, key, msg):
        old = f" (given as Mitsuba 0.6 '{self.aliased[key][0]}')" if key in self.aliased else ""
        return ValueError(f"{self.plugin}: parameter '{key}'{old} {msg}")

    def int(self, key, default, minimum=None, maximum=None, allow_infinite=False):
        """An integer; ``allow_infinite`` admits -1 meaning 'no limit'."""
        v = self._raw(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (
                isinstance(v, float) and (not math.isfinite(v) or v != int(v))):
            raise self.error(key, f"must be an integer, got {v!r} ({type(v).__name__})")
        v = int(v)
        if allow_infinite and v == -1:
            return -1
        if (minimum is not None and v < minimum) or (maximum is not None and v > maximum):
            rng = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
            extra = " or -1 (unlimited)" if allow_infinite else ""
            raise self.error(key, f"must be {rng}{extra}, got {v}")
        return v

    def float(self, key, default, minimum=None, maximum=None, min_open=False, max_open=False):
        v = self._raw(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.error(key, f"must be a number, got {v!r} ({type(v).__name__})")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(key, f"must be finite, got {v}")
        lo_bad = minimum is not None and (v <= minimum if min_open else v < minimum)
        hi_bad = maximum is not None and (v >= maximum if max_open else v > maximum)
        if lo_bad or hi_bad:
            lo = "" if minimum is None else ("(" if min_open else "[") + f"{minimum}"
            hi = "" if maximum is None else f"{maximum}" + (")" if max_open else "]")
            raise self.error(key, f"must be in {lo or '(-inf'}, {hi or 'inf)'}, got {v}")
        return v

    def bool(self, key, default):
        v = self._raw(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"must be a boolean, got {v!r} ({type(v).__name__})")
        return v

    def choice(self, key, default, choices):
        v = self._raw(key, default)
        if not isinstance(v, str) or v not in choices:
            raise self.error(key, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def finish(self):
        """Reject keys this integrator does not know (typos would otherwise be ignored), and
        legacy names whose new name this integrator does not read."""
        for new, (old, _) in self.aliased.items():
            if new not in self.read:
                raise ValueError(f"{self.plugin}: parameter '{old}' (Mitsuba 0.6; here "
                                 f"'{new}') is not supported by {self.plugin}")
        unknown = [k for k in self.props.keys() if k not in self.read and k not in self.accepted]
        if unknown:
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(k, sorted(self.read) + self.legacy_names, n=1)
                if close:
                    hints.append(f"'{k}': did you mean '{close[0]}'?")
            raise ValueError(f"{self.plugin}: unknown parameter(s) {', '.join(map(repr, unknown))}; "
                             + (" ".join(hints) + " " if hints else "")
                             + f"known: {', '.join(sorted(self.read))}")
