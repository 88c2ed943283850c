"""Retiming: rig curves at the model's frame rate sampled at any audio times (strips, batch keys)."""
from __future__ import annotations

import numpy as np

from ..head.channels import FPS


def curves_at_times(curves: np.ndarray, times: np.ndarray, fps: float = FPS) -> np.ndarray:
    """(n, C) curves at `fps` sampled linearly at `times` (seconds), held at both ends."""
    pos = np.clip(np.asarray(times, np.float64) * fps, 0, len(curves) - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, len(curves) - 1)
    w = (pos - lo)[:, None]
    return ((1 - w) * curves[lo] + w * curves[hi]).astype(np.float32)
