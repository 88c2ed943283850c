"""A procedural corpus loaded for training: speech inputs and mesh/rig targets per utterance."""
from __future__ import annotations

import json
import multiprocessing
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..corpus import build as corpus_build
from ..head import rig
from ..runtime import audio, features, speech_encoder
from ..runtime.files import write_atomic
from ..runtime.inference import raw_speech_inputs
from ..runtime.models import GOLD, CVAEConfig
from ..runtime.phones import BILABIALS, LABIODENTALS
from . import metrics

QUALITY = {"gold": 0, "silver": 1}
assert QUALITY["gold"] == GOLD


@dataclass
class Utterance:
    uid: str
    speaker: str
    quality: int                  # GOLD or silver
    feats: np.ndarray             # (n_bins, n_features) padded front-end features (raw_speech_inputs)
    windows: np.ndarray           # (n_frames + 2, window_bins) bin indices of each frame's window
    face_rig: np.ndarray          # (n_frames, P) rig curves (for silver: degraded, mesh use only)
    tongue_rig: np.ndarray | None  # (n_frames, Pt), None where the utterance has no tongue
    bilabial_times: np.ndarray     # centres (s) of the utterance's /p b m/ segments
    labiodental: np.ndarray | None = None  # (n_frames,) bool: frame inside an /f v/ segment (None: none known)
    face: np.ndarray | None = None    # (n_frames, D) normalized face offsets where stored; else see `offsets`
    tongue: np.ndarray | None = None  # (n_frames, Dt) normalized tongue offsets, set by `load_corpus`
    face_scale: float = 1.0           # divides the face offsets computed from face_rig (`load_corpus` sets it)

    @property
    def n_frames(self) -> int:
        return len(self.face_rig)

    def has(self, target: str) -> bool:
        """Whether the utterance has `target` ("face" or "tongue") offsets to learn."""
        return target == "face" or self.tongue is not None

    def offsets(self, target: str, t0: int = 0, n: int | None = None) -> np.ndarray:
        """Normalized `target` offsets of frames t0 .. t0 + n (to the end without n). Face offsets not
        stored are computed from the rig curves when asked: stored, a 431 min corpus's took 13 GB
        (4,281 values a frame), most of what training held, and an 18-frame chunk costs about 1 ms."""
        end = None if n is None else t0 + n
        if target == "tongue":
            return self.tongue[t0:end]
        if self.face is not None:
            return self.face[t0:end]
        return rig.face_offsets(self.face_rig[t0:end]) / self.face_scale


@dataclass
class Corpus:
    train: list[Utterance]
    val: list[Utterance]
    neutral_val: list[Utterance]  # neutral validation lines no dev set holds (for the neutral preset)
    stats: features.FeatureStats
    face_scale: float
    tongue_scale: float


def encoded_path(npz_path: Path, encoder: str) -> Path:
    """Where the corpus caches an utterance's speech-encoder frames (float16)."""
    return npz_path.parent.parent / "encoded" / encoder / f"{npz_path.stem}.npy"


def cached_encoding(npz_path: Path, cfg: CVAEConfig) -> np.ndarray | None:
    """The utterance's cached encoder frames for the cVAE's front end (float32), None if not cached or not an encoder."""
    if cfg.front_end == "mfcc_ssc":
        return None
    cached = encoded_path(npz_path, cfg.front_end)
    return np.load(cached).astype(np.float32) if cached.exists() else None


def _one_thread() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"


def _encode_one(args: tuple[str, str]) -> None:
    npz_path, encoder = Path(args[0]), args[1]
    out = encoded_path(npz_path, encoder)
    frames = speech_encoder.encode(audio.load_audio(npz_path.with_suffix(".wav")), encoder).astype(np.float16)
    write_atomic(out, lambda f: np.save(f, frames))


def cache_encoded(folder: Path, encoder: str, jobs: int = 2, log=print) -> None:
    """Run the speech encoder over every utterance of the corpus once, `jobs` processes of one thread each.
    Resumable: utterances already cached are skipped (files are written whole or not at all)."""
    from concurrent.futures import ProcessPoolExecutor

    index = json.loads((folder / "index.json").read_text())
    todo = [str(folder / "utt" / f"{e['id']}.npz") for e in index["utterances"]
            if not encoded_path(folder / "utt" / f"{e['id']}.npz", encoder).exists()]
    log(f"{encoder}: {len(index['utterances']) - len(todo)} utterances cached, encoding {len(todo)}")
    if not todo:
        return
    encoded_path(Path(todo[0]), encoder).parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    # spawned, not forked: a process that already ran the encoder or torch holds thread pools a fork
    # copies without their threads, and the child then waits on them forever
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_one_thread) as pool:
        for i, _ in enumerate(pool.map(_encode_one, [(p, encoder) for p in todo], chunksize=8), 1):
            if i % 500 == 0 or i == len(todo):
                log(f"{encoder}: {i}/{len(todo)} encoded, {time.time() - t0:.0f} s")


def load_utterance(npz_path: Path, cfg: CVAEConfig) -> Utterance:
    """One corpus utterance with the speech inputs of the cVAEs' front end (encoder frames from the cache)."""
    data = np.load(npz_path, allow_pickle=False)
    samples = audio.load_audio(npz_path.with_suffix(".wav"))
    feats, windows = raw_speech_inputs(samples, cfg, cached_encoding(npz_path, cfg))
    n = features.frame_count(len(samples))
    face_rig = data["face"].astype(np.float32)
    if len(face_rig) != n:
        raise ValueError(f"{npz_path}: {len(face_rig)} face frames but the audio has {n}")
    has_tongue = bool(data["has_tongue"]) if "has_tongue" in data else True
    segments = list(zip(data["phones_start"], data["phones_end"], data["phones"]))
    return Utterance(
        uid=npz_path.stem, speaker=str(data["speaker"]), quality=QUALITY[str(data["quality"])],
        feats=feats.astype(np.float32), windows=windows,
        face_rig=face_rig, tongue_rig=data["tongue"].astype(np.float32) if has_tongue else None,
        bilabial_times=np.array([(s + e) / 2 for s, e, p in segments if p in BILABIALS]),
        labiodental=metrics.phone_frames(segments, n, LABIODENTALS),
    )


def load_corpus(folder: str | Path, cfg: CVAEConfig, limit: int | None = None) -> Corpus:
    """Load every utterance of a corpus folder for the front end of `cfg`, split by the index's held-out speakers."""
    folder = Path(folder)
    index = json.loads((folder / "index.json").read_text())
    val_speakers = set(index["split"]["val"])
    neutral = corpus_build.preset_lines(index)
    paths = [folder / "utt" / f"{e['id']}.npz" for e in index["utterances"]][:limit]
    utts = [load_utterance(p, cfg) for p in paths]
    train = [u for u in utts if u.speaker not in val_speakers]
    val = [u for u in utts if u.speaker in val_speakers]
    if not train:
        raise ValueError(f"{folder}: no training utterances (all {len(utts)} are held out)")
    stats = features.FeatureStats.fit([u.feats for u in train])
    for u in utts:
        u.feats = stats.apply(u.feats).astype(np.float32)
    for u in utts:  # tongue offsets in metres first, normalized in place below; face offsets on demand
        u.tongue = _tongue_offsets(u.tongue_rig) if u.tongue_rig is not None else None
    face_scale = float(np.sqrt(np.mean([np.mean(rig.face_offsets(u.face_rig) ** 2) for u in train])))
    tongue_scale = float(np.sqrt(np.mean([np.mean(u.tongue ** 2) for u in train if u.tongue is not None])))
    for u in utts:
        u.face_scale = face_scale
        if u.tongue is not None:
            u.tongue /= tongue_scale
    return Corpus(train, val, [u for u in val if u.uid in neutral], stats, face_scale, tongue_scale)


def _tongue_offsets(tongue_rig: np.ndarray) -> np.ndarray:
    """Tongue offsets from rest in the jaw's frame: what the tongue cVAE learns (the jaw is the face's)."""
    rest = rig.tongue_local_vertices(np.zeros_like(tongue_rig[:1]))
    return (rig.tongue_local_vertices(tongue_rig) - rest).reshape(len(tongue_rig), -1)
