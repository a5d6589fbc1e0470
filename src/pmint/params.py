"""Reading integrator parameters from Mitsuba ``Properties``: one name, one default, one check.

``props.get(key, default)`` does no type conversion (an XML ``<integer>`` arrives
as int, a dict ``1`` stays int, ``<float>`` as float), so every accessor here
converts, checks the range and raises ``ValueError`` naming the parameter and
the integrator. Every key an integrator accepts must be read, or Mitsuba warns
about unreferenced properties; :meth:`Params.finish` rejects unknown keys.
"""
from __future__ import annotations

import math


class Params:
    def __init__(self, props, plugin: str):
        self.props = props
        self.plugin = plugin
        self.read: set[str] = set()

    def _raw(self, key, default):
        self.read.add(key)
        if key in self.props:
            return self.props.get(key)
        return default

    def error(self, key, msg):
        return ValueError(f"{self.plugin}: parameter '{key}' {msg}")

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
        """Reject keys this integrator does not know (typos would otherwise be ignored)."""
        unknown = [k for k in self.props.keys() if k not in self.read]
        if unknown:
            raise ValueError(f"{self.plugin}: unknown parameter(s) {', '.join(map(repr, unknown))}; "
                             f"known: {', '.join(sorted(self.read))}")
