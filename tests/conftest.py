"""Test setup: import the checkout as package `voice2face` and keep Blender's user files in a temp dir."""
import hashlib
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-test-blender-"))

# one link folder per checkout, so two clones never import each other's code
_link_dir = Path(tempfile.gettempdir()) / f"v2f-test-pkg-{hashlib.sha1(str(ROOT).encode()).hexdigest()[:10]}"
_link_dir.mkdir(exist_ok=True)
_link = _link_dir / "voice2face"
if not _link.exists():
    _link.symlink_to(ROOT)
if "voice2face" not in sys.modules:
    sys.path.insert(0, str(_link_dir))
