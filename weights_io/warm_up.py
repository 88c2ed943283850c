"""Load the model and its speech encoder in the background, before or beside the first click's work.

Why: a fresh Blender's first Generate otherwise waits for torch's import, the weights, then the encoder
and its first window, one after the other (`bench/first_result.py`). The sidebar panel starts this when
it is first drawn, so a click finds everything loaded or waits only for what is left (`cached_bundle` and
`load_encoder` hold locks, so nothing loads twice); Generate starts it too, so that on a click made the
moment Blender opens the encoder (which needs no torch) loads on the second core while the click imports
torch, and waits for it (`wait`) before it ends. Not imported by anything heavy: the panel imports this
module on every draw.
"""
from __future__ import annotations

import json
import threading
from pathlib import Path

from . import BUNDLED, MANIFEST

_started: set[str] = set()
_running: list[threading.Thread] = []
_lock = threading.Lock()


def warm_up(folder: str = "") -> None:
    """Start loading the bundle in `folder` ("": the bundled one) and the speech encoder its manifest
    names, each on a thread of its own, once per folder and process; returns at once."""
    with _lock:
        if folder in _started:
            return
        _started.add(folder)
        for target in (_load_encoder, _load_bundle):
            thread = threading.Thread(target=target, args=(folder,), name="voice2face-warm-up", daemon=True)
            _running.append(thread)
            thread.start()


def wait() -> None:
    """Return once every warm-up thread started so far has ended.

    Why: Blender supports Python threads only where they end before the operator or script that started
    them returns (its API docs, "Troubleshooting Errors & Crashes"). A warm-up still loading the encoder
    after a refused click crashed the next operator of the test suite (a segmentation fault), so every
    operator that starts one waits for it before it ends; a click needs what it loads anyway."""
    with _lock:
        threads = list(_running)
        _running.clear()
    for thread in threads:
        thread.join()


def _load_encoder(folder: str) -> None:
    import numpy as np

    from ..core.runtime import speech_encoder
    try:
        front_end = json.loads((Path(folder or BUNDLED) / MANIFEST).read_text())["face_cvae"]["front_end"]
        if front_end in speech_encoder.ENCODERS:  # its first window sets up what every later one reuses
            speech_encoder.encode(np.zeros(speech_encoder.SAMPLE_RATE, np.float32), front_end)
    except Exception:  # noqa: BLE001 - a bad bundle is reported by the click that needs it, with its reason
        return


def _load_bundle(folder: str) -> None:
    from .bundle import cached_bundle
    try:
        cached_bundle(folder or BUNDLED)
    except Exception:  # noqa: BLE001 - as above
        return
