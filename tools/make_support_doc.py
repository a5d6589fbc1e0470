"""Regenerate docs/support.md from the support table (``pmint.support``).

    python tools/make_support_doc.py          # writes docs/support.md
    python -m pmint.support --markdown        # the same text on stdout
"""
import pathlib

import pmint  # noqa: F401  (before mitsuba: LLVM set-up)
from pmint import support

if __name__ == "__main__":
    out = pathlib.Path(__file__).resolve().parent.parent / "docs" / "support.md"
    out.write_text(support.markdown())
    print(f"wrote {out} ({len(support.table())} lines)")
