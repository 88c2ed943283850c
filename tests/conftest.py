"""Test setup: import the checkout as package `voice2face` and keep Blender's user files in a temp dir."""
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-test-blender-"))

_link_dir = Path(tempfile.gettempdir()) / "v2f-test-pkg"
_link_dir.mkdir(exist_ok=True)
_link = _link_dir / "voice2face"
if not _link.exists():
    _link.symlink_to(ROOT)
if "voice2face" not in sys.modules:
    sys.path.insert(0, str(_link_dir))
