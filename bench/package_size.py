"""Size of each extension zip and what dominates it (build them first: python scripts/package.py).

    python bench/package_size.py [--dist dist]

Per zip: total size, the wheels' share, the bundled model, code; the largest members.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dist", type=Path, default=ROOT / "dist")
    ap.add_argument("--top", type=int, default=8)
    args = ap.parse_args()
    spec = importlib.util.spec_from_file_location("v2f_package", ROOT / "scripts" / "package.py")
    package = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = package
    spec.loader.exec_module(package)
    zips = sorted(args.dist.glob("voice2face-*.zip"))
    if not zips:
        raise SystemExit(f"no voice2face-*.zip in {args.dist}: run python scripts/package.py first")
    for z in zips:
        print(package.describe(z, args.top))


if __name__ == "__main__":
    main()
