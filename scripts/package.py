"""Validate and build the extension zip with Blender's own extension CLI.

    ./dev package [--out dist]

Prints the path of the zip; exits non-zero when the manifest is invalid or the build fails.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def extension_cli() -> Path:
    """blender_ext.py of the installed bpy (it runs under plain Python)."""
    import bpy
    return Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def build(out: Path) -> Path:
    cli = extension_cli()
    out.mkdir(parents=True, exist_ok=True)
    for args in (["validate", str(ROOT)],
                 ["build", "--source-dir", str(ROOT), "--output-dir", str(out)]):
        proc = subprocess.run([sys.executable, str(cli), *args], capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"blender_ext.py {args[0]} failed:\n{proc.stdout}{proc.stderr}")
    zips = sorted(out.glob("voice2face-*.zip"), key=lambda p: p.stat().st_mtime)
    if not zips:
        raise SystemExit(f"blender_ext.py build wrote no zip into {out}")
    return zips[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "dist")
    args = ap.parse_args()
    print(build(args.out))


if __name__ == "__main__":
    main()
