"""Make this checkout importable as package `voice2face`, the name Blender gives the extension.

The ./dev environment does it for everything it runs (a .pth file links the checkout). Two callers can
not rely on that: a real Blender's Python (`blender --background --python scripts/batch.py`), and the
test suite, which must test *this* checkout whatever the environment links. They call `import_checkout`.
"""
from __future__ import annotations

import hashlib
import importlib.util
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def import_checkout() -> None:
    """Put a `voice2face` link to this checkout first on sys.path, unless `voice2face` is already it."""
    spec = importlib.util.find_spec("voice2face") if "voice2face" not in sys.modules else sys.modules["voice2face"].__spec__
    if spec is not None and spec.origin and Path(spec.origin).resolve().parent == ROOT:
        return
    for name in [m for m in sys.modules if m == "voice2face" or m.startswith("voice2face.")]:
        del sys.modules[name]
    link_dir = Path(tempfile.gettempdir()) / f"v2f-pkg-{hashlib.sha1(str(ROOT).encode()).hexdigest()[:10]}"
    link_dir.mkdir(exist_ok=True)
    try:
        (link_dir / "voice2face").symlink_to(ROOT)
    except FileExistsError:  # made by an earlier run (or a parallel worker) of this checkout
        pass
    sys.path.insert(0, str(link_dir))
