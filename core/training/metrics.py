"""The measurements every change is judged by (DESIGN.md "How we measure", paper 4.2.1)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..head import channels, rig
from ..head.template_head import active_vertices, template_head
from ..runtime.phones import BILABIALS, is_silence

CLOSED_GAP_M = 0.001  # lips closer than 1 mm count as closed
REST_TOLERANCE = 0.05  # every rig value within this of 0 counts as the rest pose


def lip_gap(face_rig: np.ndarray) -> np.ndarray:
    """Distance (m) between the upper and lower lip centre vertices for each frame of rig values."""
    head = template_head()
    verts = rig.face_vertices(face_rig)
    upper = verts[:, head.vertex_groups["lip_upper_center"]].mean(1)
    lower = verts[:, head.vertex_groups["lip_lower_center"]].mean(1)
    return np.linalg.norm(upper - lower, axis=1)


def lip_slots() -> tuple[np.ndarray, np.ndarray]:
    """Positions of the upper and lower lip-centre vertices within the active vertices, the rows of
    a model's mesh offsets."""
    head, act = template_head(), active_vertices()
    slots = []
    for g in ("lip_upper_center", "lip_lower_center"):
        idx = head.vertex_groups[g]
        pos = np.searchsorted(act, idx)
        if not np.array_equal(act[np.minimum(pos, len(act) - 1)], idx):
            raise RuntimeError(f"vertex group {g} is not among the moving vertices")
        slots.append(pos)
    return slots[0], slots[1]


def mesh_lip_gap(offsets_m: np.ndarray) -> np.ndarray:
    """`lip_gap` of meshes given as active-vertex offsets (N, 3 * active) in metres."""
    up, lo = lip_slots()
    pos = template_head().face_basis[active_vertices()][None] + offsets_m.reshape(len(offsets_m), -1, 3)
    return np.linalg.norm(pos[:, up].mean(1) - pos[:, lo].mean(1), axis=1)


def phone_frames(phones: list[tuple[float, float, str]], n_frames: int, names: frozenset[str]) -> np.ndarray:
    """Per 30 fps frame: whether it lies inside a segment of one of `names` (segments in seconds)."""
    t = np.arange(n_frames) / channels.FPS
    inside = np.zeros(n_frames, bool)
    for start, end, phone in phones:
        if phone in names:
            inside |= (t >= start) & (t < end)
    return inside


def frame_labels(phones: list[tuple[float, float, str]], n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Per 30 fps frame: (is speech, is inside a /p b m/ segment), from phone segments in seconds."""
    t = np.arange(n_frames) / channels.FPS
    speech = np.zeros(n_frames, bool)
    for start, end, phone in phones:
        if not is_silence(phone):
            speech |= (t >= start) & (t < end)
    return speech, phone_frames(phones, n_frames, BILABIALS)


@dataclass
class ClosureScores:
    precision: float
    recall: float
    f1: float
    event_recall: float
    n_frames: int
    n_events: int
    tp: int = 0  # counts behind the ratios, so sets of clips can be pooled
    fp: int = 0
    fn: int = 0
    n_hits: int = 0


def closure_scores(gap: np.ndarray, phones: list[tuple[float, float, str]]) -> ClosureScores:
    """Frame-level closure precision/recall/F1 over speech frames, and /p b m/ event recall.

    An event is a bilabial segment; it is recalled when some frame inside it (or, for segments
    shorter than a frame, the nearest frame) is closed.
    """
    closed = gap < CLOSED_GAP_M
    speech, positive = frame_labels(phones, len(gap))
    tp = int((closed & positive & speech).sum())
    fp = int((closed & ~positive & speech).sum())
    fn = int((~closed & positive & speech).sum())
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    events = [(s, e) for s, e, p in phones if p in BILABIALS]
    t = np.arange(len(gap)) / channels.FPS
    hits = 0
    for s, e in events:
        # the same frame membership as frame_labels (t >= start, t < end): ceil(s * FPS) drifts
        # a frame on float round-off (ceil(0.1 * 30) == 4, though frame 3 is at t = 0.1)
        frames = np.flatnonzero((t >= s) & (t < e))
        if not len(frames):
            frames = [int(round((s + e) / 2 * channels.FPS))]
        hits += any(0 <= f < len(gap) and closed[f] for f in frames)
    return ClosureScores(precision, recall, f1, hits / len(events) if events else 0.0, int(speech.sum()), len(events),
                         tp, fp, fn, hits)


def pause_frames(phones: list[tuple[float, float, str]], n_frames: int, min_pause_s: float = 0.3) -> np.ndarray:
    """Per frame: inside a pause longer than `min_pause_s`, away from its edges (where rest is due)."""
    t = np.arange(n_frames) / channels.FPS
    pause = np.zeros(n_frames, bool)
    for start, end, phone in phones:
        if is_silence(phone) and end - start >= min_pause_s:
            pause |= (t >= start + 0.15) & (t < end - 0.1)
    return pause


def rest_share(face_rig: np.ndarray, phones: list[tuple[float, float, str]], min_pause_s: float = 0.3) -> float:
    """Share of frames inside pauses longer than `min_pause_s` (away from their edges) at rest."""
    pause = pause_frames(phones, len(face_rig), min_pause_s)
    if not pause.any():
        return float("nan")
    return float((np.abs(face_rig[pause]).max(1) < REST_TOLERANCE).mean())


def lip_jitter(face_rig: np.ndarray) -> float:
    """RMS second difference (acceleration per frame^2) of the lip centre vertices, in metres."""
    head = template_head()
    verts = rig.face_vertices(face_rig)
    lips = verts[:, np.concatenate([head.vertex_groups["lip_upper_center"], head.vertex_groups["lip_lower_center"]])]
    acc = lips[2:] - 2 * lips[1:-1] + lips[:-2]
    return float(np.sqrt(np.mean(acc ** 2))) if len(acc) else 0.0
