"""Load the model and its speech encoder in the background before the first click.

Why: a fresh Blender's first Generate otherwise waits for torch's import, the weights, the encoder and
its first window (about 4 s, `bench/first_result.py`), while the user is still choosing a strip. The
sidebar panel starts this when it is first drawn; the click then finds everything loaded, or waits only
for what is left (`cached_bundle` and `load_encoder` hold locks, so nothing loads twice). Not imported by
anything heavy: the panel imports this module on every draw.
"""
from __future__ import annotations

import threading

_started: set[str] = set()
_lock = threading.Lock()


def warm_up(folder: str = "") -> None:
    """Start loading the bundle in `folder` ("": the bundled one) and its encoder, once per folder and
    process; returns at once."""
    with _lock:
        if folder in _started:
            return
        _started.add(folder)
    threading.Thread(target=_load, args=(folder,), name="voice2face-warm-up", daemon=True).start()


def _load(folder: str) -> None:
    import numpy as np

    from ..core.runtime import speech_encoder
    from .bundle import BUNDLED, cached_bundle
    try:
        model = cached_bundle(folder or BUNDLED)
        if model.face.cfg.front_end != "mfcc_ssc":
            speech_encoder.encode(np.zeros(speech_encoder.SAMPLE_RATE, np.float32), model.face.cfg.front_end)
    except Exception:  # noqa: BLE001 - a bad bundle is reported by the click that needs it, with its reason
        return
