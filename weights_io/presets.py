"""Style latent presets: the named z vectors a generation uses."""
from __future__ import annotations

import numpy as np

from .bundle import BUNDLED, cached_bundle


def available_presets(bundle_dir: str = "") -> list[str]:
    """Preset names of a bundle, [] when it cannot be loaded (the UI must still draw)."""
    try:
        return sorted(cached_bundle(bundle_dir or BUNDLED).presets)
    except (ValueError, OSError, ImportError):
        return []


def preset_latent(bundle_dir: str, name: str) -> np.ndarray:
    model = cached_bundle(bundle_dir or BUNDLED)
    if name not in model.presets:
        raise LookupError(f"Style preset '{name}' is not in the model (it has: {', '.join(sorted(model.presets))})")
    return model.presets[name]
