"""Model bundles and latent presets: format, validation, the bundled files."""
from pathlib import Path

BUNDLED = Path(__file__).resolve().parent / "bundled"  # the model the extension ships
MANIFEST = "manifest.json"  # a bundle's everything-but-tensors (bundle.py); readable without torch
