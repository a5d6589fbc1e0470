"""pmint's bundled scenes and their references, inside a checkout or an installed wheel.

    import pmint.scenes
    pmint.scenes.names()                   # ['caustic-area', 'caustic-point', 'cornell-box', ...]
    path = pmint.scenes.path("cornell-box")           # .../scenes/cornell-box.xml
    scene = mi.load_file(str(path), res="64")

The repository's ``scenes/`` and ``reference_renders/`` are the source of truth; the wheel
carries copies of both under ``pmint/data/`` (``[tool.hatch.build.targets.wheel.force-include]``
in pyproject.toml), so the same names work after a plain ``pip install``.
``$PMINT_REFERENCE_DIR`` overrides the reference folder, as for :mod:`pmint.metrics`.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

__all__ = ["names", "path", "resolve", "scenes_dir", "references_dir", "reference",
           "dependencies", "check_dependencies", "checkout_root"]

_HERE = Path(__file__).resolve().parent


def checkout_root() -> Path | None:
    """The repository root when pmint runs from its source tree (an editable install), else
    None (an installed wheel)."""
    root = _HERE.parent.parent
    if (root / "scenes").is_dir() and (root / "pyproject.toml").is_file():
        return root
    return None


def scenes_dir() -> Path:
    """The folder of bundled scenes: the wheel's ``pmint/data/scenes``, else the checkout's."""
    data = _HERE / "data" / "scenes"
    if data.is_dir():
        return data
    root = checkout_root()
    if root is None:
        raise FileNotFoundError(f"pmint's bundled scenes are missing: neither {data} nor a "
                                f"checkout's scenes/ exists (a broken installation?)")
    return root / "scenes"


def references_dir() -> Path:
    """The folder of bundled references: $PMINT_REFERENCE_DIR, the wheel's
    ``pmint/data/reference_renders``, else the checkout's ``reference_renders/``."""
    env = os.environ.get("PMINT_REFERENCE_DIR")
    if env:
        return Path(env)
    data = _HERE / "data" / "reference_renders"
    if data.is_dir():
        return data
    root = checkout_root()
    if root is None:
        raise FileNotFoundError(f"pmint's bundled references are missing: neither {data} nor "
                                f"a checkout's reference_renders/ exists")
    return root / "reference_renders"


def names() -> list[str]:
    """Names of the bundled scenes (file stems of ``scenes/*.xml``), sorted."""
    return sorted(p.stem for p in scenes_dir().glob("*.xml"))


def path(name: str) -> Path:
    """The XML file of bundled scene `name` ('cornell-box' or 'cornell-box.xml');
    FileNotFoundError listing the bundled names if there is none."""
    stem = name[:-4] if name.endswith(".xml") else name
    p = scenes_dir() / f"{stem}.xml"
    if not p.is_file() or "/" in stem or os.sep in stem:
        raise FileNotFoundError(f"no bundled scene {name!r}; bundled scenes: "
                                f"{', '.join(names())}")
    return p


def resolve(scene) -> Path:
    """A scene file: `scene` itself if that file exists, else the bundled scene of that
    name. FileNotFoundError names what was looked for and lists the bundled scenes."""
    p = Path(scene)
    if p.is_file():
        return p
    if p.exists():
        raise FileNotFoundError(f"scene {str(scene)!r} is not a file")
    if len(p.parts) == 1:
        try:
            return path(p.name)
        except FileNotFoundError:
            pass
    raise FileNotFoundError(f"no scene file {str(scene)!r} and no bundled scene of that name; "
                            f"bundled scenes: {', '.join(names())}")


def reference(scene) -> Path | None:
    """The sidecar JSON of the bundled reference of `scene` (a name or a scene file whose
    stem is a bundled name), or None when there is none."""
    stem = Path(scene).stem
    js = references_dir() / f"{stem}.json"
    return js if js.is_file() else None


def dependencies(scene_file) -> list[Path]:
    """Files a scene names (``<string name="filename" value=...>``: meshes, textures),
    resolved against the scene's folder; values with ``$parameters`` are skipped."""
    scene_file = Path(scene_file)
    root = ET.parse(scene_file).getroot()
    out = []
    for el in root.iter("string"):
        value = el.get("value") or ""
        if el.get("name") == "filename" and "$" not in value:
            out.append((scene_file.parent / value).resolve())
    return out


def check_dependencies(scene_file) -> None:
    """FileNotFoundError naming every missing mesh or texture file of a scene (Mitsuba's
    own message names only the first, deep in a loader traceback)."""
    missing = [p for p in dependencies(scene_file) if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{scene_file}: missing file(s) the scene refers to: "
                                + ", ".join(str(p) for p in missing))
