"""Joined lines: a training speaker's lines back to back, with a pause between, as one utterance.

Why: every corpus line was one sentence, so the model never heard a long pause inside a window, and it
moves in the pauses of real dialogue (rest 0.93 on held-out TTS lines with a 0.7 s pause inside); and the
speech encoder hears a line better with speech around it than with silence (docs/experiments.md,
2026-12-23). A joined line is 2-3 lines of one training speaker, each as the corpus wrote it (voice warp
and recording conditions included), separated by pauses of faint noise, performed anew from the joined
phones in the first line's style so the face rests in the pause; silver lines become silver as their
source's do (`build.as_silver`). Held-out speakers are never joined: the validation split, and the sets
drawn from it, stay as they were. Deterministic in the seed; resumes like the rest of the corpus
(written files are skipped).
"""
from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import soundfile as sf

from ..runtime.files import write_atomic
from .build import SR, as_silver, n_frames_for
from .coarticulation import Style, frame_loudness, perform

SHARE = 0.3            # share of the training lines that also go into a joined line
MAX_S = 9.3            # a joined line fits one speech-encoder window (speech_encoder.max_piece)
PAUSE_S = (0.3, 1.2)   # pause between the lines
NOISE_DB = (-90, -50)  # level of the pause's noise, dBFS


def plan(entries: list[dict], seed: int, share: float = SHARE) -> list[list[dict]]:
    """Groups of 2-3 consecutive training lines of one speaker, at most MAX_S with pauses; about `share`
    of the lines are in one."""
    rng = np.random.default_rng([seed, zlib.crc32(b"joined")])
    by_speaker: dict[str, list[dict]] = {}
    for e in sorted(entries, key=lambda e: e["id"]):
        if e["split"] == "train" and not e.get("joined"):
            by_speaker.setdefault(e["speaker"], []).append(e)
    groups = []
    for speaker in sorted(by_speaker):
        lines = by_speaker[speaker]
        i = 0
        while i < len(lines):
            want = int(rng.integers(2, 4))
            group = [lines[i]]
            while (len(group) < want and i + len(group) < len(lines)
                   and sum(e["duration_s"] + PAUSE_S[1] for e in group) + lines[i + len(group)]["duration_s"] <= MAX_S):
                group.append(lines[i + len(group)])
            i += len(group)
            if len(group) > 1 and rng.random() < share:
                groups.append(group)
    return groups


def joined_id(group: list[dict]) -> str:
    return "join-" + "-".join(e["id"] for e in group)


def write_joined(utt_dir: Path, group: list[dict]) -> dict:
    """Write one joined line (<id>.wav then <id>.npz, as `build.write_utterance` does); its index entry."""
    uid = joined_id(group)
    rng = np.random.default_rng(zlib.crc32(uid.encode()))
    pieces, segs, texts, t = [], [], [], 0.0
    for k, e in enumerate(group):
        x, _ = sf.read(utt_dir / f"{e['id']}.wav", dtype="float32")
        with np.load(utt_dir / f"{e['id']}.npz", allow_pickle=False) as z:
            if k == 0:
                first = {name: z[name] for name in z.files}
            segs += [(float(a) + t, float(b) + t, str(p)) for a, b, p in zip(z["phones_start"], z["phones_end"], z["phones"])]
            texts.append(str(z["text"]))
        pieces.append(x)
        t += len(x) / SR
        if k < len(group) - 1:
            n = int(rng.uniform(*PAUSE_S) * SR)
            pieces.append((rng.normal(size=n) * 10 ** (rng.uniform(*NOISE_DB) / 20)).astype(np.float32))
            segs.append((t, t + n / SR, "pau"))
            t += n / SR
    audio = np.concatenate(pieces)
    n = n_frames_for(len(audio))
    face, tongue = perform(segs, n, Style(**json.loads(str(first["style"]))), frame_loudness(audio, n))
    if str(first["quality"]) == "silver":
        face, tongue = as_silver(face, tongue, str(first["engine"]), rng)
    write_atomic(utt_dir / f"{uid}.wav", lambda f: sf.write(f, audio, SR, format="WAV", subtype="PCM_16"))
    arrays = {k: first[k] for k in ("speaker", "quality", "has_tongue", "style", "engine", "voice", "lang", "warp")}
    arrays.update(
        phones_start=np.array([s for s, _, _ in segs], np.float64), phones_end=np.array([e for _, e, _ in segs], np.float64),
        phones=np.array([p for _, _, p in segs], dtype=str), face=face.astype(np.float32), tongue=tongue.astype(np.float32),
        text=np.array(" | ".join(texts)),
        duration_s=np.array(len(audio) / SR), augment=np.array(json.dumps({"joined": [e["id"] for e in group]})))
    write_atomic(utt_dir / f"{uid}.npz", lambda f: np.savez(f, **arrays))
    return entry(group, uid, len(audio))


def entry(group: list[dict], uid: str, n_samples: int) -> dict:
    e = group[0]
    return dict(id=uid, speaker=e["speaker"], duration_s=round(n_samples / SR, 4), n_frames=n_frames_for(n_samples),
                quality=e["quality"], has_tongue=e["has_tongue"], split=e["split"], engine=e["engine"], lang=e["lang"],
                augmented=any(g["augmented"] for g in group), joined=len(group))


def add_joined(out: Path, entries: list[dict], seed: int, share: float = SHARE) -> list[dict]:
    """The joined lines of the corpus at `out` (written where missing), as index entries."""
    utt_dir = out / "utt"
    made = []
    for group in plan(entries, seed, share):
        uid = joined_id(group)
        wav = utt_dir / f"{uid}.wav"
        if wav.exists() and (utt_dir / f"{uid}.npz").exists():
            made.append(entry(group, uid, sf.info(wav).frames))
        else:
            made.append(write_joined(utt_dir, group))
    print(f"[corpus] joined: {len(made)} lines of 2-3 training lines, "
          f"{sum(e['duration_s'] for e in made) / 60:.1f} min", flush=True)
    return made
