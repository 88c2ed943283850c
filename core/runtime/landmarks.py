"""Where a head's mouth is, from its own shape keys or, failing that, its geometry (bpy-free).

Previews frame the mouth, and a guess from the bounding box frames the chin of a head that comes
with a neck. A head's lip shapes (mouthClose, funnel, pucker, press, roll, smile, or its visemes)
move the lips most and the rest of the face little, so the vertices they move most are the lips.
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

LIP_CHANNELS: tuple[str, ...] = ("mouthClose", "mouthFunnel", "mouthPucker", "mouthRollLower", "mouthRollUpper",
                                 "mouthPressLeft", "mouthPressRight", "mouthSmileLeft", "mouthSmileRight",
                                 "mouthStretchLeft", "mouthStretchRight")


def mouth_from_deltas(basis: np.ndarray, deltas: Iterable[np.ndarray], core: float = 0.5,
                      extent: float = 0.5) -> tuple[np.ndarray, float]:
    """(centre, width) of the mouth: the weighted centroid of the vertices the lip shapes move most.

    basis: (V, 3) rest positions; deltas: (V, 3) offsets of each lip shape. Each shape counts
    with its largest move scaled to 1, so one big shape does not outweigh the others. The centre
    comes from vertices moved at least `core` of the most any vertex moves, the width (left to
    right, along X) from those moved at least `extent` of it. ValueError if nothing moves.
    """
    weight = np.zeros(len(basis))
    for d in deltas:
        move = np.linalg.norm(np.asarray(d, np.float64), axis=1)
        if move.max(initial=0.0) > 0.0:
            weight += move / move.max()
    if weight.max(initial=0.0) <= 0.0:
        raise ValueError("the lip shapes move no vertex")
    top = weight >= core * weight.max()
    centre = (basis[top] * weight[top, None]).sum(0) / weight[top].sum()
    wide = basis[weight >= extent * weight.max()]
    return centre, float(np.ptp(wide[:, 0]))


def mouth_from_geometry(verts: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre, width) guessed from the shape alone, for a head without lip shapes: the nose tip is
    the point furthest forward (-Y) in the head's upper half, the mouth sits below it by a third of
    the nose-to-crown height and a little behind it, and is a quarter of the head's width wide."""
    lo, hi = verts.min(0), verts.max(0)
    upper = verts[verts[:, 2] >= lo[2] + 0.5 * (hi[2] - lo[2])]
    nose = upper[np.argmin(upper[:, 1])]
    drop = (hi[2] - nose[2]) / 3.0
    return np.array([0.5 * (lo[0] + hi[0]), nose[1] + 0.25 * drop, nose[2] - drop]), 0.25 * float(hi[0] - lo[0])
