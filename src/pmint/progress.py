"""Progress bars for pmint's long operations, with tqdm: an ETA on a terminal, silent in
logs and CI (stderr not a TTY, or ``$CI`` / ``$PMINT_NO_PROGRESS`` set)."""
from __future__ import annotations

import os
import sys

__all__ = ["enabled", "bar"]


def enabled(stream=None) -> bool:
    """Whether bars are drawn: `stream` (default stderr) is a terminal and neither ``$CI``
    nor ``$PMINT_NO_PROGRESS`` is set; ``$PMINT_PROGRESS=1`` forces them on."""
    if os.environ.get("PMINT_PROGRESS") == "1":
        return True
    if os.environ.get("CI") or os.environ.get("PMINT_NO_PROGRESS"):
        return False
    stream = sys.stderr if stream is None else stream
    return bool(getattr(stream, "isatty", lambda: False)())


def bar(total=None, desc: str = "", unit: str = "it", **kw):
    """A ``tqdm`` bar (``total`` None: a counter without ETA), disabled by :func:`enabled`.
    Update with ``.update(n)``, ``.set_postfix_str(...)``; use as a context manager."""
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled(), dynamic_ncols=True,
                leave=True, file=sys.stderr, **kw)
