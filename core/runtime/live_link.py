"""Live Link Face CSV: ARKit curves in the layout Epic's Live Link Face iOS app records, for Unreal
(LiveLinkFaceImporter), Maya and MotionBuilder importers. bpy-free.

Layout, as Live Link Face writes it (the header of its recordings, reproduced by the importers and
tools that read them; checked in tests/test_export.py against that published header):
- columns: `Timecode`, `BlendShapeCount`, the 52 ARKit blendshapes in the app's order (EyeBlinkLeft …
  TongueOut: note JawRight before JawLeft and MouthRight before MouthLeft), then HeadYaw, HeadPitch,
  HeadRoll, LeftEyeYaw, LeftEyePitch, LeftEyeRoll, RightEyeYaw, RightEyePitch, RightEyeRoll;
  `BlendShapeCount` is 61 (52 + 9) on every row;
- `Timecode` is `HH:MM:SS:FF.mmm`: whole frames then the fraction of a frame in thousandths, counted
  at a timecode rate of 30 or 60 (the app's capture rates). Epic's importer reads the fourth field as
  fractional frames and infers the rate as 60 when a frame number above 30 appears, else 30
  (LiveLinkFaceImporterFactory.cpp, InferFrameRate). So rows at any scene rate (24, 25, 29.97 …) carry
  exact times: the timecode counts at 30 for scenes up to 30 fps, at 60 above;
- one row per scene frame; values 0..1; channels the model does not make (eyes, brows, head and
  eye rotations) are 0.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

# the 52 blendshapes in Live Link Face's column order
BLENDSHAPES: tuple[str, ...] = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel",
    "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft", "MouthPressRight",
    "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)
ROTATIONS: tuple[str, ...] = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
                              "RightEyeYaw", "RightEyePitch", "RightEyeRoll")
VALUES: tuple[str, ...] = BLENDSHAPES + ROTATIONS
HEADER: tuple[str, ...] = ("Timecode", "BlendShapeCount") + VALUES


def arkit_name(column: str) -> str:
    """Live Link Face's column name -> the ARKit / template channel name ('JawOpen' -> 'jawOpen')."""
    return column[0].lower() + column[1:]


def timecode_rate(fps: float) -> int:
    """The timecode rate the rows are counted at: Live Link Face's 30, or 60 for scenes above 30 fps."""
    return 60 if fps > 30.0 + 1e-6 else 30


def timecode(seconds: float, rate: int) -> str:
    """`HH:MM:SS:FF.mmm` at `rate` frames per second (the fraction of a frame in thousandths)."""
    total = round(seconds * rate * 1000)  # integer thousandths of a frame: no float drift over hours
    frames_k = total % (rate * 1000)
    whole_s = total // (rate * 1000)
    h, rem = divmod(whole_s, 3600)
    m, s = divmod(rem, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{frames_k // 1000:02d}.{frames_k % 1000:03d}"


def parse_timecode(text: str, rate: int) -> float:
    """Seconds of a `HH:MM:SS:FF.mmm` timecode (as Epic's importer reads it)."""
    h, m, s, f = text.split(":")
    return int(h) * 3600 + int(m) * 60 + int(s) + float(f) / rate


def rows(values: Mapping[str, np.ndarray], n_frames: int, fps: float, start_seconds: float = 0.0) -> list[list[str]]:
    """The CSV rows (header first) of `values` {channel name (ARKit camelCase): (n_frames,)} at `fps`.

    Frame i is at start_seconds + i / fps. Columns not in `values` are 0; values are clipped to 0..1."""
    if n_frames < 1:
        raise ValueError("A Live Link Face CSV needs at least one frame")
    if not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"Frame rate {fps} must be a positive number")
    table = np.zeros((n_frames, len(VALUES)), np.float64)
    for j, col in enumerate(BLENDSHAPES):
        v = values.get(arkit_name(col))
        if v is not None:
            v = np.asarray(v, np.float64)
            if v.shape != (n_frames,):
                raise ValueError(f"Channel {arkit_name(col)} has {v.shape} values for {n_frames} frames")
            table[:, j] = np.clip(v, 0.0, 1.0)
    rate = timecode_rate(fps)
    out = [list(HEADER)]
    for i in range(n_frames):
        out.append([timecode(start_seconds + i / fps, rate), str(len(VALUES))] + [f"{x:.6f}" for x in table[i]])
    return out


def write_csv(path: str | Path, values: Mapping[str, np.ndarray], n_frames: int, fps: float,
              start_seconds: float = 0.0) -> Path:
    """Write the Live Link Face CSV; returns its path."""
    path = Path(path)
    with path.open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows(values, n_frames, fps, start_seconds))
    return path


def curves_csv(path: str | Path, curves: np.ndarray, channels: Sequence[str], fps: float) -> Path:
    """A curve file's (n_frames, n_channels) values with their channel names -> Live Link Face CSV."""
    curves = np.asarray(curves)
    return write_csv(path, dict(zip(channels, curves.T)), curves.shape[0], fps)
