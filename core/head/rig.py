"""THE rig function of the template head: channel values -> vertex positions (bpy-free).

It reproduces what Blender's evaluated mesh shows for the built head: shape keys are blended
first, then the Armature modifier skins the jaw (rotation about the jaw bone's local X axis
through its head, weighted per vertex). Corpus, models and tests all go through these functions.
"""
from __future__ import annotations

import numpy as np

from .channels import (
    FACE_CHANNELS,
    FACE_SHAPE_KEYS,
    JAW_CHANNEL,
    JAW_MAX_ANGLE,
    TONGUE_CHANNELS,
)
from .template_head import active_vertices, template_head

_JAW = FACE_CHANNELS.index(JAW_CHANNEL)
_SHAPES = np.array([FACE_CHANNELS.index(k) for k in FACE_SHAPE_KEYS])
_CHUNK = 512  # frames per block: bounds temporaries for long clips


def _frames(values: np.ndarray, width: int) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    v = v[None] if v.ndim == 1 else v
    if v.ndim != 2 or v.shape[1] != width:
        raise ValueError(f"expected (N, {width}) or ({width},) channel values, got {np.shape(values)}")
    return v


def _blend_and_skin(basis, deltas, weights, shape_values, jaw_open, dtype) -> np.ndarray:
    """basis + shape_values @ deltas, then linear-blend skinning of the jaw, in frame blocks.

    The jaw turns about world X (the jaw bone's local X) through its pivot; positive opens.
    """
    n, (v, _) = len(shape_values), basis.shape
    pivot = template_head().jaw_pivot
    moving = np.nonzero(weights > 0.0)[0]
    w = weights[moving].astype(dtype)
    flat_deltas = deltas.reshape(len(deltas), -1).astype(dtype)
    out = np.empty((n, v, 3), dtype=dtype)
    for lo in range(0, n, _CHUNK):
        hi = min(lo + _CHUNK, n)
        mixed = (basis.astype(dtype).reshape(-1) + shape_values[lo:hi].astype(dtype) @ flat_deltas).reshape(hi - lo, v, 3)
        ang = (jaw_open[lo:hi] * JAW_MAX_ANGLE).astype(dtype)[:, None]
        c, s = np.cos(ang), np.sin(ang)
        ry = mixed[:, moving, 1] - dtype(pivot[1])
        rz = mixed[:, moving, 2] - dtype(pivot[2])
        mixed[:, moving, 1] += w * (c * ry - s * rz - ry)
        mixed[:, moving, 2] += w * (s * ry + c * rz - rz)
        out[lo:hi] = mixed
    return out


def face_vertices(values: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(N, V, 3) head vertices for (N, len(FACE_CHANNELS)) or (len(FACE_CHANNELS),) values."""
    h = template_head()
    v = _frames(values, len(FACE_CHANNELS))
    return _blend_and_skin(h.face_basis, h.face_deltas, h.jaw_weights, v[:, _SHAPES], v[:, _JAW], dtype)


def face_offsets(values: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(N, 3*A) displacement of the active vertices from rest: what the models learn and predict."""
    h = template_head()
    act = active_vertices()
    v = _frames(values, len(FACE_CHANNELS))
    moved = _blend_and_skin(h.face_basis[act], h.face_deltas[:, act], h.jaw_weights[act], v[:, _SHAPES], v[:, _JAW], dtype)
    return (moved - h.face_basis[act].astype(dtype)).reshape(len(v), -1)


def tongue_local_vertices(tongue_values: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(N, T, 3) tongue with its own shapes but without the jaw: the tongue's learned frame."""
    h = template_head()
    t = _frames(tongue_values, len(TONGUE_CHANNELS))
    return _blend_and_skin(h.tongue_basis, h.tongue_deltas, np.zeros(len(h.tongue_basis)), t, np.zeros(len(t)), dtype)


def tongue_vertices(face_values: np.ndarray, tongue_values: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(N, T, 3) tongue as Blender shows it: its shapes, then carried fully by the jaw."""
    h = template_head()
    f = _frames(face_values, len(FACE_CHANNELS))
    t = _frames(tongue_values, len(TONGUE_CHANNELS))
    if len(f) != len(t):
        raise ValueError(f"face and tongue frame counts differ: {len(f)} vs {len(t)}")
    return _blend_and_skin(h.tongue_basis, h.tongue_deltas, np.ones(len(h.tongue_basis)), t, f[:, _JAW], dtype)
