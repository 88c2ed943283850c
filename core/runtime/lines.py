"""Generate a line: the one use case behind Generate Lip Sync, a batch line and the benches.

Speech in, the template rig's channels out (FACE_CHANNELS then TONGUE_CHANNELS, at the model's FPS) as
the chosen style delivers them: the network's curves with their lip seals (`inference.rig_curves`), the
style's rig correction with the seals re-applied (`StyleChoice.face_output`), then its intensity. Callers
only gather the audio and the style and retime/key or write the result.
"""
from __future__ import annotations

import numpy as np

from ..head.channels import FACE_CHANNELS, TONGUE_CHANNELS
from .inference import OnWindow, Voice2FaceModel, rig_curves
from .lip_seals import DEFAULT_LIP_SEALS
from .style import StyleChoice, apply_intensity

LINE_CHANNELS: tuple[str, ...] = FACE_CHANNELS + TONGUE_CHANNELS


def line_curves(model: Voice2FaceModel, samples: np.ndarray, style: StyleChoice, lip_seals: str = DEFAULT_LIP_SEALS,
                transcript: str | None = None, timings: dict | None = None,
                on_window: OnWindow | None = None) -> np.ndarray:
    """16 kHz mono speech -> (n_frames, len(LINE_CHANNELS)) rig values at FPS, frame t at t / FPS s.

    `lip_seals` ("none" or "english_words") and `transcript` choose whose /p b m/ seal the lips
    (`lip_seals.seal_weights`); `timings`, if given, accumulates CPU seconds per stage; `on_window` hears
    each speech-encoder window (`inference.rig_curves`)."""
    curves = rig_curves(model, samples, style.z, timings=timings, lip_seals=lip_seals, transcript=transcript,
                        on_window=on_window)
    return apply_intensity(np.concatenate([style.face_output(curves), curves.tongue], 1), style.intensity)
