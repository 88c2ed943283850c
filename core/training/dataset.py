"""A procedural corpus loaded for training: speech inputs and mesh/rig targets per utterance."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..head import rig
from ..runtime import audio, features
from ..runtime.models import GOLD
from ..runtime.phones import BILABIALS

QUALITY = {"gold": 0, "silver": 1}
assert QUALITY["gold"] == GOLD


@dataclass
class Utterance:
    uid: str
    speaker: str
    quality: int                  # GOLD or silver
    feats: np.ndarray             # (n_bins, 39) padded bin features, utterance-normalized
    windows: np.ndarray           # (n_frames + 2, 64) bin indices of each frame's window
    face_rig: np.ndarray          # (n_frames, P) rig curves (for silver: degraded, mesh use only)
    tongue_rig: np.ndarray | None  # (n_frames, Pt), None where the utterance has no tongue
    bilabial_times: np.ndarray     # centres (s) of the utterance's /p b m/ segments
    face: np.ndarray | None = None    # (n_frames, D) normalized face offsets, set by `load_corpus`
    tongue: np.ndarray | None = None  # (n_frames, Dt) normalized tongue offsets

    @property
    def n_frames(self) -> int:
        return len(self.face_rig)


@dataclass
class Corpus:
    train: list[Utterance]
    val: list[Utterance]
    neutral_val: list[Utterance]  # validation speakers with the neutral style (for the neutral preset)
    stats: features.FeatureStats
    face_scale: float
    tongue_scale: float


def load_utterance(npz_path: Path) -> Utterance:
    data = np.load(npz_path, allow_pickle=False)
    samples = audio.load_audio(npz_path.with_suffix(".wav"))
    feats, offset = features.padded_bin_features(samples)
    n = features.frame_count(len(samples))
    face_rig = data["face"].astype(np.float32)
    if len(face_rig) != n:
        raise ValueError(f"{npz_path}: {len(face_rig)} face frames but the audio has {n}")
    has_tongue = bool(data["has_tongue"]) if "has_tongue" in data else True
    return Utterance(
        uid=npz_path.stem, speaker=str(data["speaker"]), quality=QUALITY[str(data["quality"])],
        feats=features.normalize_utterance(feats).astype(np.float32),
        windows=features.window_indices(n, offset),
        face_rig=face_rig, tongue_rig=data["tongue"].astype(np.float32) if has_tongue else None,
        bilabial_times=np.array([(s + e) / 2 for s, e, p in zip(data["phones_start"], data["phones_end"],
                                                                 data["phones"]) if p in BILABIALS]),
    )


def load_corpus(folder: str | Path, limit: int | None = None) -> Corpus:
    """Load every utterance of a corpus folder, split by the index's held-out speakers."""
    folder = Path(folder)
    index = json.loads((folder / "index.json").read_text())
    val_speakers = set(index["split"]["val"])
    neutral = set(index["split"].get("val_neutral", []))
    paths = [folder / "utt" / f"{e['id']}.npz" for e in index["utterances"]][:limit]
    utts = [load_utterance(p) for p in paths]
    train = [u for u in utts if u.speaker not in val_speakers]
    val = [u for u in utts if u.speaker in val_speakers]
    if not train:
        raise ValueError(f"{folder}: no training utterances (all {len(utts)} are held out)")
    stats = features.FeatureStats.fit([u.feats for u in train])
    for u in utts:
        u.feats = stats.apply(u.feats).astype(np.float32)
    for u in utts:  # offsets in metres first, computed once; normalized in place below
        u.face = rig.face_offsets(u.face_rig)
        u.tongue = _tongue_offsets(u.tongue_rig) if u.tongue_rig is not None else None
    face_scale = float(np.sqrt(np.mean([np.mean(u.face ** 2) for u in train])))
    tongue_scale = float(np.sqrt(np.mean([np.mean(u.tongue ** 2) for u in train if u.tongue is not None])))
    for u in utts:
        u.face /= face_scale
        if u.tongue is not None:
            u.tongue /= tongue_scale
    return Corpus(train, val, [u for u in val if u.speaker in neutral], stats, face_scale, tongue_scale)


def _tongue_offsets(tongue_rig: np.ndarray) -> np.ndarray:
    """Tongue offsets from rest in the jaw's frame: what the tongue cVAE learns (the jaw is the face's)."""
    rest = rig.tongue_local_vertices(np.zeros_like(tongue_rig[:1]))
    return (rig.tongue_local_vertices(tongue_rig) - rest).reshape(len(tongue_rig), -1)
