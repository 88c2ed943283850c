"""The template rig's channels: the one list every part (rig function, corpus, models, keying) uses.

Face channels follow the ARKit blendshape names so that a user's ARKit head is keyed by name.
`jawOpen` is the exception in kind: on the template it drives the `jaw` bone (rotation about
the bone's X axis, value 1 = JAW_MAX_ANGLE radians); on a head without that bone it keys a
`jawOpen` shape key. All values are in [0, 1].
"""
from __future__ import annotations

JAW_CHANNEL = "jawOpen"
JAW_BONE = "jaw"
JAW_MAX_ANGLE = 0.35  # radians (about 20 degrees): a wide-open speaking jaw

FACE_CHANNELS: tuple[str, ...] = (
    JAW_CHANNEL,
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthLeft",
    "mouthRight",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "cheekPuff",
)
FACE_SHAPE_KEYS: tuple[str, ...] = tuple(c for c in FACE_CHANNELS if c != JAW_CHANNEL)

TONGUE_CHANNELS: tuple[str, ...] = (
    "tongueOut",
    "tongueTipUp",
    "tongueBodyUp",
    "tongueBackUp",
    "tongueWide",
)

JAW = FACE_CHANNELS.index(JAW_CHANNEL)  # column indices the seals and the corpus address
CLOSE = FACE_CHANNELS.index("mouthClose")
PRESS = [FACE_CHANNELS.index("mouthPressLeft"), FACE_CHANNELS.index("mouthPressRight")]

FPS = 30.0  # the model's frame rate; output is retimed to the scene's
