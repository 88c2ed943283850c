"""Re-heard lines: every clean training line once more, through a recording-condition chain.

Why: the model closes the lips less on degraded audio (held-out langs lines: F1 0.84 clean, 0.74-0.76
with RT60 over 0.3 s, a high shelf cut over 6 dB or noise under 25 dB SNR; docs/experiments.md,
2026-12-24), and each line was heard in one condition only. A re-heard line is a clean line's audio
through `augment.augment` (its own seed), with the line's labels and curves unchanged, so the face
cVAE hears the same performance clean and degraded. Lines already augmented (their clean audio is not
kept), joined lines and held-out speakers are left alone: the validation split and the sets drawn from
it stay as they were. Deterministic; resumes like the rest of the corpus (written files are skipped).
"""
from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import soundfile as sf

from ..runtime.files import write_atomic
from . import augment as aug
from .build import SR


def sources(entries: list[dict]) -> list[dict]:
    """The lines that get a re-heard copy: clean, not joined, of training speakers."""
    return [e for e in sorted(entries, key=lambda e: e["id"])
            if e["split"] == "train" and not e.get("augmented") and not e.get("joined") and not e.get("reheard")]


def reheard_id(e: dict) -> str:
    return "reheard-" + e["id"]


def write_reheard(utt_dir: Path, e: dict) -> dict:
    """Write one re-heard line (<id>.wav then <id>.npz, as `build.write_utterance` does); its index entry."""
    uid = reheard_id(e)
    x, _ = sf.read(utt_dir / f"{e['id']}.wav", dtype="float32")
    audio, params = aug.augment(x, SR, [zlib.crc32(uid.encode()), 3])
    with np.load(utt_dir / f"{e['id']}.npz", allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    arrays["augment"] = np.array(json.dumps({**params, "reheard": e["id"]}, sort_keys=True))
    write_atomic(utt_dir / f"{uid}.wav", lambda f: sf.write(f, audio, SR, format="WAV", subtype="PCM_16"))
    write_atomic(utt_dir / f"{uid}.npz", lambda f: np.savez(f, **arrays))
    return entry(e)


def entry(e: dict) -> dict:
    return {**e, "id": reheard_id(e), "augmented": True, "reheard": True}


def add_reheard(out: Path, entries: list[dict]) -> list[dict]:
    """The re-heard lines of the corpus at `out` (written where missing), as index entries."""
    utt_dir = out / "utt"
    made = []
    for e in sources(entries):
        uid = reheard_id(e)
        if (utt_dir / f"{uid}.wav").exists() and (utt_dir / f"{uid}.npz").exists():
            made.append(entry(e))
        else:
            made.append(write_reheard(utt_dir, e))
    print(f"[corpus] re-heard: {len(made)} clean training lines through a recording condition, "
          f"{sum(e['duration_s'] for e in made) / 60:.1f} min", flush=True)
    return made
