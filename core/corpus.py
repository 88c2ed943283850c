"""The procedural performance corpus: TTS speech with exact phone timings -> rig curves.

    python -m voice2face.core.corpus --out DIR --minutes M [--engine festival] [--seed S] [--jobs 2]

Sentences are generated from a small vocabulary rich in lip and tongue consonants, synthesized by
festival (one process per batch of utterances, `--jobs` processes in parallel) with exact phone
end times from `utt.save.segs`, and turned into face/tongue curves by `performance.perform` with a
per-speaker Style. A speaker is a (voice, pitch, rate) setting. Whole speakers are held out for
validation. Resumable: finished utterances (wav + npz) are skipped; files are written atomically.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from . import phonemes as ph
from .channels import FACE_CHANNELS, FPS, TONGUE_CHANNELS
from .performance import Segment, Style, degrade_silver, frame_loudness, perform

SR = 16000
VOICES = ("kal_diphone", "ked_diphone")
SPEAKERS_PER_VOICE = 8
NEUTRAL_SLOTS = (0, 3, 6)  # per voice: these speakers speak with the neutral style
VAL_SLOTS = (6, 7)  # per voice: held out (one neutral, one styled)
SILVER_SHARE = 0.2  # share of training utterances degraded to the silver tier
BATCH = 24  # utterances per festival process

# ---------------------------------------------------------------------------- sentences
_DET = "the a my your his her our this that some every one two five seven".split()
_ADJ = ("big small blue purple brown happy sleepy bright soft smooth thick thin cheap deep sweet fresh quick old "
        "young cold warm busy funny simple pretty heavy tiny famous careful polite loud quiet free brave calm neat "
        "sharp moody rough tough wet full empty open square round golden silver modern mighty muddy fluffy").split()
_NOUN = ("boy girl baby mother father brother bishop pilot farmer teacher doctor monkey puppy bear fox wolf moose "
         "goose bee sheep fish bird tree book map cup pipe boat ship box ball apple peach potato pumpkin bread "
         "butter soup moon sun sea beach river valley forest mountain village city kitchen window door bottle "
         "table chair phone camera movie music poem story voice photo machine rope stove oven coffee tea cheese "
         "juice pizza orange violin piano feather thumb mouth tooth path theater thunder office market museum zoo "
         "shoe boot hat glove coat umbrella spoon knife fork plate basket pebble pocket key lamp computer bicycle "
         "bus taxi truck van rabbit turtle kitten mouse cow pig horse puzzle vase lobby pool rubber").split()
_NAME = "Bob Pam Mike Emma Tom Sue Vivian Peter Phoebe Theo Beth Kate Zoe Max Mabel Victor Fiona Judy Otto Lou".split()
_SUBJ = "he she we they I you nobody everybody".split()
# (base, past) transitive verbs
_TRANS = [tuple(p.split("/")) for p in (
    "see/saw buy/bought bring/brought find/found move/moved push/pushed pull/pulled paint/painted open/opened "
    "close/closed pick/picked keep/kept take/took make/made fix/fixed wash/washed cook/cooked bake/baked "
    "throw/threw catch/caught feed/fed follow/followed visit/visited love/loved like/liked want/wanted "
    "need/needed use/used build/built break/broke drop/dropped grab/grabbed help/helped carry/carried "
    "watch/watched touch/touched pass/passed ship/shipped mop/mopped wipe/wiped tap/tapped pack/packed "
    "stop/stopped book/booked play/played sell/sold move/moved fetch/fetched sketch/sketched").split()]
_INTRANS = "slept smiled spoke waved laughed paused jumped swam sang waited arrived vanished moved".split()
_ADV = ("quickly slowly happily softly quietly often today tomorrow yesterday always sometimes twice smoothly "
        "boldly politely suddenly").split()
_OPENER = "maybe perhaps today yesterday luckily sadly obviously of_course by_the_way".split()
_PREP = ("with by from near behind beside above under over past through beyond without inside upon toward into "
         "about on in at for").split()
_CONJ = "and but so because while then".split()


def _pick(rng: np.random.Generator, words: list[str]) -> str:
    return words[int(rng.integers(len(words)))].replace("_", " ")


def _noun_phrase(rng: np.random.Generator) -> list[str]:
    if rng.random() < 0.2:
        return [_pick(rng, _NAME)]
    adj = [_pick(rng, _ADJ)] if rng.random() < 0.5 else []
    return [_pick(rng, _DET), *adj, _pick(rng, _NOUN)]


def _clause(rng: np.random.Generator) -> list[str]:
    subj = [_pick(rng, _SUBJ)] if rng.random() < 0.3 else _noun_phrase(rng)
    if rng.random() < 0.25:
        words = subj + [_pick(rng, _INTRANS)] + ([_pick(rng, _ADV)] if rng.random() < 0.5 else [])
    else:
        words = subj + [_TRANS[int(rng.integers(len(_TRANS)))][1]] + _noun_phrase(rng)
    if rng.random() < 0.4:
        words += [_pick(rng, _PREP)] + _noun_phrase(rng)
    return words


def _sentence_words(rng: np.random.Generator) -> list[str]:
    kind = rng.random()
    if kind < 0.15:
        base = _TRANS[int(rng.integers(len(_TRANS)))][0]
        return ["did"] + _noun_phrase(rng) + [base] + _noun_phrase(rng) + ["?"]
    if kind < 0.25:
        return ["please", _TRANS[int(rng.integers(len(_TRANS)))][0]] + _noun_phrase(rng) + ["."]
    words = [_pick(rng, _OPENER), ","] if kind < 0.4 else []
    words += _clause(rng)
    if rng.random() < 0.3:
        words += [",", _pick(rng, _CONJ)] + _clause(rng)
    return words + ["."]


def make_sentence(rng: np.random.Generator) -> str:
    """A grammatical-ish English sentence of 4-12 words (commas give pauses)."""
    while True:
        words = _sentence_words(rng)
        n = sum(w not in ",.?" for w in words)
        if 4 <= n <= 12:
            text = " ".join(words).replace(" ,", ",").replace(" .", ".").replace(" ?", "?")
            return text[0].upper() + text[1:]


# ---------------------------------------------------------------------------- speakers
@dataclass(frozen=True)
class Speaker:
    """One (voice, pitch, rate) setting with its articulation style."""

    name: str
    voice: str
    f0_mean: float
    f0_std: float
    stretch: float  # festival Duration_Stretch (>1 is slower)
    style: Style
    neutral: bool
    split: str  # "train" or "val"


def make_speakers(seed: int) -> list[Speaker]:
    """The corpus's speakers, deterministic per seed; slot 0 of each voice is its default setting."""
    out = []
    for v, voice in enumerate(VOICES):
        for k in range(SPEAKERS_PER_VOICE):
            rng = np.random.default_rng([seed, v, k])
            default = k == 0
            neutral = k in NEUTRAL_SLOTS
            out.append(Speaker(
                name=f"{voice.split('_')[0]}{k}",
                voice=voice,
                f0_mean=105.0 if default else float(rng.uniform(80, 170)),
                f0_std=14.0 if default else float(rng.uniform(8, 30)),
                stretch=1.0 if default else float(rng.uniform(0.8, 1.3)),
                style=Style.neutral() if neutral else Style.random(rng),
                neutral=neutral,
                split="val" if k in VAL_SLOTS else "train",
            ))
    return out


# ---------------------------------------------------------------------------- festival
@dataclass(frozen=True)
class Job:
    """One planned utterance."""

    uid: str
    speaker: Speaker
    text: str
    silver: bool


def plan(idx: int, speakers: list[Speaker], seed: int) -> Job:
    """Utterance number idx: speaker round-robin, text and tier from its own seeded generator."""
    sp = speakers[idx % len(speakers)]
    rng = np.random.default_rng([seed, 1_000_003, idx])
    text = make_sentence(rng)
    silver = sp.split == "train" and rng.random() < SILVER_SHARE
    return Job(f"{sp.name}-{idx:06d}", sp, text, silver)


def _scheme(jobs: list[Job], tmp: Path) -> str:
    """A festival script that synthesizes every job, saving wav and phone end times."""
    lines = []
    for j in sorted(jobs, key=lambda j: j.speaker.name):
        s = j.speaker
        lines += [
            f"(voice_{s.voice})",
            f"(set! int_lr_params '((target_f0_mean {s.f0_mean:.1f}) (target_f0_std {s.f0_std:.1f})"
            " (model_f0_mean 170) (model_f0_std 34)))",
            f"(Parameter.set 'Duration_Stretch {s.stretch:.3f})",
            f'(set! u (SynthText "{j.text}"))',
            f'(utt.save.wave u "{tmp / (j.uid + ".wav")}" \'riff)',
            f'(utt.save.segs u "{tmp / (j.uid + ".segs")}")',
        ]
    return "\n".join(lines) + "\n"


def read_segs(path: Path) -> list[Segment]:
    """festival `utt.save.segs` (phone END times) -> [(start_s, end_s, phone)]."""
    segs: list[Segment] = []
    start = 0.0
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] != "#":
            end = float(parts[0])
            segs.append((start, end, ph.normalize(parts[2])))
            start = end
    return segs


def synthesize(jobs: list[Job], tmp: Path) -> dict[str, tuple[np.ndarray, list[Segment]]]:
    """Run one festival process over the jobs; returns the ones that came out: uid -> (16 kHz audio, segments)."""
    tmp.mkdir(parents=True, exist_ok=True)
    script = tmp / "batch.scm"
    script.write_text(_scheme(jobs, tmp))
    run = subprocess.run(["festival", "-b", str(script)], capture_output=True, text=True, timeout=600)
    out = {}
    for j in jobs:
        wav, segs = tmp / f"{j.uid}.wav", tmp / f"{j.uid}.segs"
        if wav.exists() and segs.exists():
            audio, sr = sf.read(wav, dtype="float32")
            if sr != SR:
                import librosa
                audio = librosa.resample(audio, orig_sr=sr, target_sr=SR)
            out[j.uid] = (audio, read_segs(segs))
    shutil.rmtree(tmp, ignore_errors=True)
    if not out:
        raise RuntimeError(f"festival synthesized none of {len(jobs)} utterances: {run.stderr[-2000:]}")
    return out


# ---------------------------------------------------------------------------- writing
def n_frames_for(n_samples: int) -> int:
    """ceil(duration * 30), at least 1: the frame count every curve of an utterance has."""
    return max(1, -(-n_samples * int(FPS) // SR))


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def write_utterance(utt_dir: Path, job: Job, audio: np.ndarray, segs: list[Segment]) -> dict:
    """Compute the performance and write <uid>.wav then <uid>.npz (the npz marks it done)."""
    n = n_frames_for(len(audio))
    sp = job.speaker
    face, tongue = perform(segs, n, sp.style, frame_loudness(audio, n))
    rng = np.random.default_rng(zlib.crc32(job.uid.encode()))
    if job.silver:
        face, tongue = degrade_silver(face, rng), np.zeros_like(tongue)
    _write_atomic(utt_dir / f"{job.uid}.wav", lambda f: sf.write(f, audio, SR, format="WAV", subtype="PCM_16"))
    arrays = dict(
        phones_start=np.array([s for s, _, _ in segs], np.float64),
        phones_end=np.array([e for _, e, _ in segs], np.float64),
        phones=np.array([p for _, _, p in segs], dtype=str),
        face=face.astype(np.float32), tongue=tongue.astype(np.float32),
        speaker=np.array(sp.name), quality=np.array("silver" if job.silver else "gold"),
        has_tongue=np.array(not job.silver), style=np.array(sp.style.to_json()),
        text=np.array(job.text), duration_s=np.array(len(audio) / SR),
    )
    _write_atomic(utt_dir / f"{job.uid}.npz", lambda f: np.savez(f, **arrays))
    return _entry(job, len(audio))


def _entry(job: Job, n_samples: int) -> dict:
    return dict(id=job.uid, speaker=job.speaker.name, duration_s=round(n_samples / SR, 4),
                n_frames=n_frames_for(n_samples), quality="silver" if job.silver else "gold",
                has_tongue=not job.silver, split=job.speaker.split)


def write_index(out: Path, speakers: list[Speaker], entries: list[dict], seed: int) -> dict:
    """index.json: utterances, speakers (with style and split) and the speaker split."""
    used = {e["speaker"] for e in entries}
    index = dict(
        fps=FPS, sample_rate=SR, seed=seed, engine="festival",
        face_channels=list(FACE_CHANNELS), tongue_channels=list(TONGUE_CHANNELS),
        total_minutes=round(sum(e["duration_s"] for e in entries) / 60, 3),
        speakers={s.name: dict(voice=s.voice, f0_mean=s.f0_mean, f0_std=s.f0_std, stretch=s.stretch,
                               style=asdict(s.style), neutral=s.neutral, split=s.split)
                  for s in speakers if s.name in used},
        split=dict(train=[s.name for s in speakers if s.split == "train" and s.name in used],
                   val=[s.name for s in speakers if s.split == "val" and s.name in used],
                   val_neutral=[s.name for s in speakers if s.split == "val" and s.neutral and s.name in used]),
        utterances=entries,
    )
    _write_atomic(out / "index.json", lambda f: f.write(json.dumps(index, indent=1).encode()))
    return index


# ---------------------------------------------------------------------------- build
def build(out: Path, minutes: float, seed: int = 0, jobs: int = 2) -> dict:
    """Build (or resume) a corpus of at least `minutes` of audio under `out`; returns the index."""
    if shutil.which("festival") is None:
        raise RuntimeError("festival is not on PATH")
    utt_dir = out / "utt"
    utt_dir.mkdir(parents=True, exist_ok=True)
    speakers = make_speakers(seed)
    target_s = minutes * 60
    entries: list[dict] = []
    done_s = new_s = 0.0
    t0 = time.time()
    idx = 0
    pending: list[tuple[Future, list[Job]]] = []

    def next_batch() -> list[Job]:
        """Planned jobs not yet on disk; finished ones are counted (resume)."""
        nonlocal idx, done_s
        batch: list[Job] = []
        while len(batch) < BATCH and done_s + _avg_s() * (_inflight() + len(batch)) < target_s:
            job = plan(idx, speakers, seed)
            idx += 1
            wav, npz = utt_dir / f"{job.uid}.wav", utt_dir / f"{job.uid}.npz"
            if wav.exists() and npz.exists():
                n = sf.info(wav).frames
                entries.append(_entry(job, n))
                done_s += n / SR
            else:
                batch.append(job)
        return batch

    def _inflight() -> int:
        return sum(len(b) for _, b in pending)

    def _avg_s() -> float:
        return done_s / len(entries) if entries else 3.0

    with ThreadPoolExecutor(jobs) as pool, tempfile.TemporaryDirectory(dir=out) as tmp_root:
        while True:
            while len(pending) < jobs and (batch := next_batch()):
                pending.append((pool.submit(synthesize, batch, Path(tmp_root) / batch[0].uid), batch))
            if not pending:
                break
            fut, batch = pending.pop(0)
            results = fut.result()
            for job in batch:
                if job.uid not in results:
                    print(f"[corpus] festival produced nothing for {job.uid}: {job.text!r}", flush=True)
                    continue
                entry = write_utterance(utt_dir, job, *results[job.uid])
                entries.append(entry)
                done_s += entry["duration_s"]
                new_s += entry["duration_s"]
            elapsed = time.time() - t0
            left = max(target_s - done_s, 0) * elapsed / new_s if new_s else float("nan")
            print(f"[corpus] {done_s / 60:.1f}/{minutes:.1f} min, {len(entries)} utts, "
                  f"{elapsed:.0f} s elapsed, ~{left:.0f} s left", flush=True)
    entries.sort(key=lambda e: e["id"])
    return write_index(out, speakers, entries, seed)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--minutes", type=float, required=True)
    ap.add_argument("--engine", choices=["festival"], default="festival")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="parallel festival processes")
    a = ap.parse_args(argv)
    index = build(a.out, a.minutes, a.seed, a.jobs)
    print(f"[corpus] done: {len(index['utterances'])} utterances, {index['total_minutes']:.1f} min, "
          f"train {index['split']['train']}, val {index['split']['val']} (neutral {index['split']['val_neutral']})")
    if ph.unknown_phones:
        print(f"[corpus] unknown phones mapped to {ph.NEUTRAL_PHONE}: {dict(ph.unknown_phones)}", file=sys.stderr)


if __name__ == "__main__":
    main()
