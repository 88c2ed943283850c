"""The procedural performance corpus: speech with phone timings -> rig curves.

    python -m voice2face.core.corpus.build --out DIR --minutes M [--engines festival,espeak]
                                     [--real queen:200,fillets:45] [--augment-share 0.6] [--seed S] [--jobs 2]

TTS engines (gold; flite is never used: its voices are the held-out test set):
- festival: kal_diphone, ked_diphone (pitch via int_lr_params, rate via Duration_Stretch), the
  female cmu_us_slt_arctic_hts (rate via the HTS engine's "-r", pitch by a sox pitch shift), and
  where installed the Italian lp/pc and Finnish suo/hy diphone voices (SAMPA phones mapped through
  espeak's table); exact phone end times from `utt.save.segs`; one festival process per batch.
- espeak: espeak-ng through libespeak-ng's C API (core/espeak.py) in English, German, Spanish,
  French, Dutch, Italian and Portuguese with voice variants, rate, pitch and pitch range; exact
  phone starts from its phoneme events, stop closures moved onto the stops, padded with silence.
Real speech (`--real`, always silver: automatic labels, mesh only, not degraded): core/queen.py
(acted English, subtitles force-aligned) and core/fillets.py (acted Dutch, DTW to espeak).

English sentences come from a small vocabulary rich in lip and tongue consonants, other languages
from small word lists. Half the TTS lines get a vocal-tract warp (`voice_warp`: resampled, phone
times scaled with it). The performance (`performance.perform` in the line's Style: neutral
speakers always neutral, the others a fresh Style per line; the clean audio's loudness) is
computed from the clean audio; then a share of utterances gets recording conditions
(`augment.augment`: EQ, band-limit, reverb, noise, gain; timings unchanged), and that is the wav
written (the npz's `augment` holds its parameters as json, "{}" when clean). A TTS speaker is a
(voice, variant, pitch, rate) setting, a real one an actor or character. Whole speakers are held
out for validation. Resumable: finished utterances (wav + npz) are skipped; files are written
atomically.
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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import soundfile as sf

from ..head.channels import FACE_CHANNELS, FPS, TONGUE_CHANNELS
from ..runtime.files import write_atomic
from ..runtime.phones import NEUTRAL_PHONE, normalize, unknown_phones
from . import augment as aug
from . import espeak
from .coarticulation import Segment, Style, degrade_silver, frame_loudness, perform
from .real_clip import RealClip

SR = 16000
ENGINES = ("festival", "espeak")
VOICES = ("kal_diphone", "ked_diphone", "cmu_us_slt_arctic_hts")  # festival, English
# festival voices of other languages: their phone names are SAMPA, mapped like espeak's mnemonics
FOREIGN_VOICES = {"lp_diphone": "it", "pc_diphone": "it", "suo_fi_lj_diphone": "fi", "hy_fi_mv_diphone": "fi"}
HTS_VOICES = frozenset({"cmu_us_slt_arctic_hts"})
SPEAKERS_PER_VOICE = 8
NEUTRAL_SLOTS = (0, 3, 6)  # per voice: these speakers speak with the neutral style
VAL_SLOTS = (6, 7)  # per voice: held out (one neutral, one styled)
# espeak-ng: (voice, speakers); the last slot of each voice is a held-out neutral speaker, and
# voices with 6 speakers also hold out slot 4 (styled); slot 0 is the voice's default setting
ESPEAK_VOICES = (("en", 6), ("en-us", 6), ("de", 4), ("es", 4), ("fr", 4), ("nl", 4), ("it", 4), ("pt", 4),
                 *((voice, 3) for voice in espeak.PSEUDO_VOICES))
SILVER_SHARE = 0.1  # share of TTS training utterances degraded to the silver tier (real speech is the rest)
AUGMENT_SHARE = 0.6  # share of utterances (train and val) with augmented recording conditions
WARP_SHARE, WARP_RANGE = 0.5, (0.86, 1.16)  # share of utterances with a vocal-tract warp, and its factors
BATCH = 24  # utterances per synthesis process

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
    """One (voice, variant, pitch, rate) setting; a neutral speaker always speaks in the neutral
    Style, the others in a fresh random Style per utterance (`utterance_style`)."""

    name: str
    voice: str  # festival voice, or espeak voice name with its variant ("de+m3")
    f0_mean: float  # festival diphone voices
    f0_std: float
    stretch: float  # festival Duration_Stretch / 1 over the HTS "-r" (>1 is slower)
    neutral: bool
    split: str  # "train" or "val"
    engine: str = "festival"
    lang: str = "en"
    semitones: float = 0.0  # HTS voice: sox pitch shift after synthesis
    rate: int = 175  # espeak words per minute
    pitch: int = 50  # espeak base pitch 0-99
    prange: int = 50  # espeak pitch range 0-99


def _festival_speakers(seed: int) -> list[tuple[int, Speaker]]:
    out = []
    for v, voice in enumerate(VOICES + tuple(v for v in FOREIGN_VOICES if festival_has(v))):
        for k in range(SPEAKERS_PER_VOICE):
            rng = np.random.default_rng([seed, v, k])
            default = k == 0
            neutral = k in NEUTRAL_SLOTS
            hts = voice in HTS_VOICES
            f0_mean = 105.0 if default else float(rng.uniform(80, 170))
            f0_std = 14.0 if default else float(rng.uniform(8, 30))
            stretch = 1.0 if default else float(rng.uniform(0.8, 1.3))
            out.append((k, Speaker(
                name=f"{voice.split('_')[0] if not hts else voice.split('_')[2]}{k}",  # lp3, suo2, slt0
                voice=voice,
                f0_mean=0.0 if hts else f0_mean,
                f0_std=0.0 if hts else f0_std,
                stretch=stretch,
                neutral=neutral,
                split="val" if k in VAL_SLOTS else "train",
                lang=FOREIGN_VOICES.get(voice, "en"),
                semitones=0.0 if default or not hts else float(rng.uniform(-4.0, 3.0)),
            )))
    return out


def _espeak_speakers(seed: int) -> list[tuple[int, Speaker]]:
    out = []
    for v, (voice, n) in enumerate(ESPEAK_VOICES):
        val = {n - 1} | ({n - 2} if n >= 6 else set())
        neutral_slots = {0, n - 1} | ({2} if n >= 6 else set())
        for k in range(n):
            rng = np.random.default_rng([seed, 7_000 + v, k])
            default = k == 0
            neutral = k in neutral_slots
            variant = espeak.VARIANTS[int(rng.integers(len(espeak.VARIANTS)))]
            out.append((k, Speaker(
                name=f"espeak_{voice.replace('-', '')}{k}",
                voice=voice if default else f"{voice}+{variant}",
                f0_mean=0.0, f0_std=0.0, stretch=1.0,
                neutral=neutral,
                split="val" if k in val else "train",
                engine="espeak",
                lang=espeak.lang_of(voice),
                **(dict(rate=175, pitch=50, prange=50) if default else espeak_prosody(rng)),
            )))
    return out


def espeak_prosody(rng: np.random.Generator) -> dict[str, int]:
    """A non-default espeak-ng speaker's rate (words per minute), base pitch and pitch range."""
    return dict(rate=int(rng.integers(130, 231)), pitch=int(rng.integers(25, 81)), prange=int(rng.integers(20, 91)))


def make_speakers(seed: int, engines: tuple[str, ...] = ENGINES) -> list[Speaker]:
    """The corpus's speakers, deterministic per seed; slot 0 of each voice is its default setting.
    Ordered slot by slot across voices and engines, so any prefix of the round-robin mixes them."""
    bad = set(engines) - set(ENGINES)
    if bad or not engines:
        raise ValueError(f"unknown engines {sorted(bad)} (choose from {ENGINES}; flite is kept out of training)")
    slotted: list[tuple[int, Speaker]] = []
    if "festival" in engines:
        slotted += _festival_speakers(seed)
    if "espeak" in engines:
        slotted += _espeak_speakers(seed)
    return [sp for _, (_, sp) in sorted(enumerate(slotted), key=lambda e: (e[1][0], e[0]))]


# ---------------------------------------------------------------------------- festival
@dataclass(frozen=True)
class Job:
    """One planned utterance."""

    uid: str
    speaker: Speaker
    text: str
    silver: bool
    augment: bool = False  # recording-condition augmentation (core/augment.py)
    warp: float = 1.0  # vocal-tract warp (`voice_warp`): spectrum scaled by it, duration by 1 / it


def utterance_style(job: Job) -> Style:
    """The Style this utterance is performed in. Styled speakers draw a new one for every line, so
    that style cannot be told from the voice: the audio does not predict it, and the face cVAE
    must carry it in z (paper 3.1.2, the latent as speech style)."""
    if job.speaker.neutral:
        return Style.neutral()
    return Style.random(np.random.default_rng(zlib.crc32(("style" + job.uid).encode())))


def plan(idx: int, speakers: list[Speaker], seed: int, augment_share: float = AUGMENT_SHARE) -> Job:
    """Utterance number idx: speaker round-robin, text, tier and augmentation from its own seeded generator."""
    sp = speakers[idx % len(speakers)]
    rng = np.random.default_rng([seed, 1_000_003, idx])
    text = make_sentence(rng) if sp.lang == "en" else espeak.make_text(sp.lang, rng)
    silver = sp.split == "train" and rng.random() < SILVER_SHARE
    augmented = rng.random() < augment_share
    warp = float(rng.uniform(*WARP_RANGE)) if rng.random() < WARP_SHARE else 1.0
    return Job(f"{sp.name}-{idx:06d}", sp, text, silver, augmented, warp)


def voice_warp(audio: np.ndarray, segs: list[Segment], factor: float) -> tuple[np.ndarray, list[Segment]]:
    """The utterance as a speaker with a vocal tract `factor` times shorter would say it: every
    frequency (pitch and formants) scaled by factor, durations and phone times by 1 / factor.
    A handful of synthesizers is a handful of vocal tracts; this is the cheap way to more."""
    if factor == 1.0:
        return audio, segs
    import librosa
    out = librosa.resample(np.asarray(audio, np.float32), orig_sr=SR, target_sr=int(round(SR / factor)))
    scale = len(out) / len(audio)  # 1 / factor, as the resampler rounded the length
    return out.astype(np.float32), [(s * scale, e * scale, p) for s, e, p in segs]


def _scheme(jobs: list[Job], tmp: Path) -> str:
    """A festival script that synthesizes every job, saving wav and phone end times."""
    lines = []
    for j in sorted(jobs, key=lambda j: j.speaker.name):
        s = j.speaker
        if s.voice in HTS_VOICES:  # HTS makes its own f0; its speed is the engine's "-r" (>1 faster)
            lines += [f"(voice_{s.voice})",
                      f"(set! hts_engine_params (append {s.voice}::hts_engine_params '((\"-r\" {1 / s.stretch:.3f}))))"]
        else:
            lines += [
                f"(voice_{s.voice})",
                f"(set! int_lr_params '((target_f0_mean {s.f0_mean:.1f}) (target_f0_std {s.f0_std:.1f})"
                " (model_f0_mean 170) (model_f0_std 34)))",
            ]
        lines += [
            f"(Parameter.set 'Duration_Stretch {1.0 if s.voice in HTS_VOICES else s.stretch:.3f})",
            f'(set! u (SynthText "{j.text}"))',
            f'(utt.save.wave u "{tmp / (j.uid + ".wav")}" \'riff)',
            f'(utt.save.segs u "{tmp / (j.uid + ".segs")}")',
        ]
    return "\n".join(lines) + "\n"


def festival_has(voice: str) -> bool:
    """Whether festival's voice folder holds `voice` (the foreign ones are optional packages)."""
    return any(Path("/usr/share/festival/voices").glob(f"*/{voice}"))


def read_segs(path: Path, lang: str = "en") -> list[Segment]:
    """festival `utt.save.segs` (phone END times) -> [(start_s, end_s, phone)]; a foreign voice's
    SAMPA names go through espeak's table (an affricate "ts" splits its time in two)."""
    segs: list[Segment] = []
    start = 0.0
    for line in path.read_text(encoding="latin-1").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] != "#":
            end = float(parts[0])
            if set(parts[2]) <= {"#"}:  # "#", "##": pauses
                segs.append((start, end, "pau"))
            elif lang == "en":
                segs.append((start, end, normalize(parts[2])))
            else:
                phones = espeak.to_phones(parts[2].rstrip("0123456789"), lang)
                cuts = np.linspace(start, end, len(phones) + 1)
                segs += [(float(a), float(b), p) for a, b, p in zip(cuts[:-1], cuts[1:], phones)]
            start = end
    return segs


def _to_sr(audio: np.ndarray, sr: int) -> np.ndarray:
    if sr == SR:
        return audio
    import librosa
    return librosa.resample(audio, orig_sr=sr, target_sr=SR)


def _pitch_shift(wav: Path, semitones: float) -> None:
    """sox's pitch shift in place (duration kept; length fixed up by the caller)."""
    shifted = wav.with_name(wav.stem + ".pitch.wav")
    subprocess.run(["sox", str(wav), str(shifted), "pitch", f"{100 * semitones:.0f}"], check=True,
                   capture_output=True, timeout=120)
    os.replace(shifted, wav)


MIN_LEAD_S = 0.22  # a leading pause at least this long (the HTS voice's shrinks when it speaks fast)


def ensure_lead(audio: np.ndarray, segs: list[Segment], min_lead_s: float = MIN_LEAD_S
                ) -> tuple[np.ndarray, list[Segment]]:
    """Prepend silence so the utterance opens with a pause of at least min_lead_s (the rest pose)."""
    lead = segs[0][1] - segs[0][0] if segs and segs[0][2] == "pau" else 0.0
    n = int(round(max(0.0, min_lead_s - lead) * SR))
    if n == 0:
        return audio, segs
    shift = n / SR
    moved = [(s + shift, e + shift, p) for s, e, p in segs]
    if segs and segs[0][2] == "pau":
        moved[0] = (0.0, moved[0][1], "pau")
    else:
        moved.insert(0, (0.0, shift, "pau"))
    return np.concatenate([np.zeros(n, np.float32), np.asarray(audio, np.float32)]), moved


def synthesize_festival(jobs: list[Job], tmp: Path) -> dict[str, tuple[np.ndarray, list[Segment]]]:
    """Run one festival process over the jobs; returns the ones that came out: uid -> (16 kHz audio, segments)."""
    tmp.mkdir(parents=True, exist_ok=True)
    script = tmp / "batch.scm"
    script.write_text(_scheme(jobs, tmp), encoding="latin-1", errors="replace")  # festival reads bytes as latin-1
    run = subprocess.run(["festival", "-b", str(script)], capture_output=True, text=True, timeout=600)
    out = {}
    for j in jobs:
        wav, segs = tmp / f"{j.uid}.wav", tmp / f"{j.uid}.segs"
        if wav.exists() and segs.exists():
            n_orig = sf.info(wav).frames
            if j.speaker.semitones and shutil.which("sox"):
                _pitch_shift(wav, j.speaker.semitones)
            audio, sr = sf.read(wav, dtype="float32")
            audio = np.pad(audio, (0, max(0, n_orig - len(audio))))[:n_orig]
            out[j.uid] = ensure_lead(_to_sr(audio, sr), read_segs(segs, j.speaker.lang))
    shutil.rmtree(tmp, ignore_errors=True)
    if not out:
        raise RuntimeError(f"festival synthesized none of {len(jobs)} utterances: {run.stderr[-2000:]}")
    return out


# ---------------------------------------------------------------------------- espeak-ng
def espeak_pad(job: Job, audio: np.ndarray, sr: int, events: list[tuple[int, str]]
               ) -> tuple[np.ndarray, list[tuple[int, str]]]:
    """espeak audio and events -> 16 kHz audio padded with a leading and a trailing pause (lengths
    drawn per utterance) and the events in its samples, ending in a pause."""
    rng = np.random.default_rng(zlib.crc32(("pad" + job.uid).encode()))
    a = _to_sr(audio, sr)
    lead, tail = int(rng.uniform(0.3, 0.45) * SR), int(rng.uniform(0.1, 0.25) * SR)
    padded = np.concatenate([np.zeros(lead, np.float32), a.astype(np.float32), np.zeros(tail, np.float32)])
    ev = [(lead + int(round(s * SR / sr)), m) for s, m in events]
    if not espeak.to_phones(events[-1][1], job.speaker.lang) == ("pau",):
        ev.append((lead + len(a), "_"))  # the speech ends where espeak's audio ends
    return padded, ev


def espeak_segments(job: Job, audio: np.ndarray, sr: int, events: list[tuple[int, str]]
                    ) -> tuple[np.ndarray, list[Segment]]:
    """espeak audio + phoneme events -> padded 16 kHz audio (`espeak_pad`) and its segments, with the
    stop closures moved onto the stops."""
    padded, ev = espeak_pad(job, audio, sr, events)
    segs = espeak.segments_from_events(ev, len(padded), SR, job.speaker.lang)
    return padded, espeak.move_stop_closures(padded, SR, segs)


def synthesize_espeak(jobs: list[Job], tmp: Path) -> dict[str, tuple[np.ndarray, list[Segment]]]:
    """Run one espeak-ng worker process (core/espeak.py) over the jobs: uid -> (16 kHz audio, segments)."""
    tmp.mkdir(parents=True, exist_ok=True)
    spec = tmp / "jobs.json"
    spec.write_text(json.dumps([dict(uid=j.uid, text=j.text, voice=j.speaker.voice, rate=j.speaker.rate,
                                     pitch=j.speaker.pitch, range=j.speaker.prange) for j in jobs]))
    module = espeak.__name__
    root = Path(espeak.__file__).parents[len(module.split(".")) - 1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
    run = subprocess.run([sys.executable, "-m", module, str(spec), str(tmp)], capture_output=True, text=True,
                         timeout=600, env=env)
    out = {}
    for j in jobs:
        wav, meta = tmp / f"{j.uid}.wav", tmp / f"{j.uid}.json"
        if wav.exists() and meta.exists():
            audio, sr = sf.read(wav, dtype="float32")
            events = [(int(s), str(m)) for s, m in json.loads(meta.read_text())["events"]]
            out[j.uid] = espeak_segments(j, audio, sr, events)
    shutil.rmtree(tmp, ignore_errors=True)
    if not out:
        raise RuntimeError(f"espeak-ng synthesized none of {len(jobs)} utterances: {run.stderr[-2000:]}")
    return out


def synthesize(jobs: list[Job], tmp: Path) -> dict[str, tuple[np.ndarray, list[Segment]]]:
    """Synthesize a batch, each engine's jobs in one process of that engine."""
    out = {}
    for engine, fn in (("festival", synthesize_festival), ("espeak", synthesize_espeak)):
        mine = [j for j in jobs if j.speaker.engine == engine]
        if mine:
            out.update(fn(mine, tmp / engine))
    return out


# ---------------------------------------------------------------------------- writing
def n_frames_for(n_samples: int) -> int:
    """ceil(duration * 30), at least 1: the frame count every curve of an utterance has."""
    return max(1, -(-n_samples * int(FPS) // SR))


def write_utterance(utt_dir: Path, job: Job, audio: np.ndarray, segs: list[Segment]) -> dict:
    """Compute the performance and write <uid>.wav then <uid>.npz (the npz marks it done)."""
    audio, segs = voice_warp(audio, segs, job.warp)
    n = n_frames_for(len(audio))
    sp = job.speaker
    style = utterance_style(job)
    face, tongue = perform(segs, n, style, frame_loudness(audio, n))  # the clean delivery
    rng = np.random.default_rng(zlib.crc32(job.uid.encode()))
    if job.silver:
        face, tongue = as_silver(face, tongue, sp.engine, rng)
    params: dict = {}
    if job.augment:
        audio, params = aug.augment(audio, SR, [zlib.crc32(job.uid.encode()), 2])
    write_atomic(utt_dir / f"{job.uid}.wav", lambda f: sf.write(f, audio, SR, format="WAV", subtype="PCM_16"))
    arrays = dict(
        phones_start=np.array([s for s, _, _ in segs], np.float64),
        phones_end=np.array([e for _, e, _ in segs], np.float64),
        phones=np.array([p for _, _, p in segs], dtype=str),
        face=face.astype(np.float32), tongue=tongue.astype(np.float32),
        speaker=np.array(sp.name), quality=np.array("silver" if job.silver else "gold"),
        has_tongue=np.array(not job.silver), style=np.array(style.to_json()),
        text=np.array(job.text), duration_s=np.array(len(audio) / SR),
        augment=np.array(json.dumps(params, sort_keys=True)), warp=np.array(job.warp), engine=np.array(sp.engine),
        voice=np.array(sp.voice), lang=np.array(sp.lang),
    )
    write_atomic(utt_dir / f"{job.uid}.npz", lambda f: np.savez(f, **arrays))
    return _entry(job, len(audio))


def finished_entry(utt_dir: Path, job: Job) -> dict | None:
    """The index entry of a job already on disk (its wav and npz both written), else None: resuming."""
    wav = utt_dir / f"{job.uid}.wav"
    if wav.exists() and (utt_dir / f"{job.uid}.npz").exists():
        return _entry(job, sf.info(wav).frames)
    return None


def _entry(job: Job, n_samples: int) -> dict:
    return dict(id=job.uid, speaker=job.speaker.name, duration_s=round(n_samples / SR, 4),
                n_frames=n_frames_for(n_samples), quality="silver" if job.silver else "gold",
                has_tongue=not job.silver, split=job.speaker.split, engine=job.speaker.engine,
                lang=job.speaker.lang, augmented=job.augment)


def summarize(speakers: list[Speaker], entries: list[dict]) -> dict:
    """Per engine: speakers (train/val), languages, minutes gold/silver/augmented."""
    by_name = {s.name: s for s in speakers}
    out: dict = {}
    for e in entries:
        sp = by_name[e["speaker"]]
        key = f"{sp.engine}:{sp.voice.split('+')[0]}" if sp.engine == "festival" else sp.engine
        d = out.setdefault(key, dict(speakers=set(), val_speakers=set(), langs=set(), gold_min=0.0,
                                     silver_min=0.0, augmented_min=0.0, val_min=0.0, utterances=0))
        d["speakers"].add(sp.name)
        d["langs"].add(sp.lang)
        if sp.split == "val":
            d["val_speakers"].add(sp.name)
            d["val_min"] += e["duration_s"] / 60
        d[f"{e['quality']}_min"] += e["duration_s"] / 60
        d["augmented_min"] += e["duration_s"] / 60 if e.get("augmented") else 0.0
        d["utterances"] += 1
    return {k: {f: (sorted(v) if isinstance(v, set) else round(v, 2) if isinstance(v, float) else v)
                for f, v in d.items()} for k, d in sorted(out.items())}


def write_index(out: Path, speakers: list[Speaker], entries: list[dict], seed: int,
                engines: tuple[str, ...] = ENGINES, augment_share: float = AUGMENT_SHARE) -> dict:
    """index.json: utterances, speakers (with style and split), the speaker split and a summary."""
    used = {e["speaker"] for e in entries}
    index = dict(
        fps=FPS, sample_rate=SR, seed=seed, engine="+".join(engines), engines=list(engines),
        augment_share=augment_share,
        face_channels=list(FACE_CHANNELS), tongue_channels=list(TONGUE_CHANNELS),
        total_minutes=round(sum(e["duration_s"] for e in entries) / 60, 3),
        summary=summarize(speakers, entries),
        speakers={s.name: dict(voice=s.voice, engine=s.engine, lang=s.lang, f0_mean=s.f0_mean, f0_std=s.f0_std,
                               stretch=s.stretch, semitones=s.semitones, rate=s.rate, pitch=s.pitch,
                               prange=s.prange, neutral=s.neutral, split=s.split)
                  for s in speakers if s.name in used},
        split=dict(train=[s.name for s in speakers if s.split == "train" and s.name in used],
                   val=[s.name for s in speakers if s.split == "val" and s.name in used],
                   val_neutral=[s.name for s in speakers if s.split == "val" and s.neutral and s.name in used]),
        utterances=entries,
    )
    write_atomic(out / "index.json", lambda f: f.write(json.dumps(index, indent=1).encode()))
    return index


LANGS_PER_LANGUAGE = 24  # gold validation lines per language in the langs development set
LANGS_SEED = 7


def langs_lines(index: dict) -> list[dict]:
    """The index entries the langs development set is made of (bench/eval_sets.py): up to
    LANGS_PER_LANGUAGE gold validation lines per language, drawn with LANGS_SEED, by language.
    Kept beside the split because training must know them too: the neutral preset is fit on
    validation lines (`preset_lines`), and a preset fit on a dev set's lines flatters its figures."""
    by_lang: dict[str, list[dict]] = {}
    for e in index["utterances"]:
        if e["quality"] == "gold" and e["split"] == "val":
            by_lang.setdefault(e["lang"], []).append(e)
    rng = np.random.default_rng(LANGS_SEED)
    return [e for _, entries in sorted(by_lang.items()) for e in rng.permutation(entries)[:LANGS_PER_LANGUAGE]]


def preset_lines(index: dict) -> set[str]:
    """Ids of the lines the neutral preset is fit on: the neutral validation speakers' lines that no
    development set holds (the voices and rates sets speak the langs set's text again)."""
    neutral = set(index["split"].get("val_neutral", []))
    dev = {e["id"] for e in langs_lines(index)}
    return {e["id"] for e in index["utterances"] if e["speaker"] in neutral and e["id"] not in dev}


# ---------------------------------------------------------------------------- build
def build(out: Path, minutes: float, seed: int = 0, jobs: int = 2,
          engines: tuple[str, ...] | list[str] = ENGINES, augment_share: float = AUGMENT_SHARE,
          real: dict[str, float] | None = None) -> dict:
    """Build (or resume) a corpus of at least `minutes` of TTS audio under `out`, plus the real
    speech of `real` ({source: minutes}, silver); returns the index.
    The same (seed, engines, augment_share, real) resume the same utterances."""
    engines = tuple(engines)
    if "festival" in engines and shutil.which("festival") is None:
        raise RuntimeError("festival is not on PATH")
    if "espeak" in engines:
        import ctypes.util
        if ctypes.util.find_library("espeak-ng") is None:
            raise RuntimeError("libespeak-ng is not installed")
    out = Path(out)
    utt_dir = out / "utt"
    utt_dir.mkdir(parents=True, exist_ok=True)
    speakers = make_speakers(seed, engines)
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
            job = plan(idx, speakers, seed, augment_share)
            idx += 1
            if (done := finished_entry(utt_dir, job)) is not None:
                entries.append(done)
                done_s += done["duration_s"]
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
                    print(f"[corpus] {job.speaker.engine} produced nothing for {job.uid}: {job.text!r}", flush=True)
                    continue
                entry = write_utterance(utt_dir, job, *results[job.uid])
                entries.append(entry)
                done_s += entry["duration_s"]
                new_s += entry["duration_s"]
            elapsed = time.time() - t0
            left = max(target_s - done_s, 0) * elapsed / new_s if new_s else float("nan")
            print(f"[corpus] {done_s / 60:.1f}/{minutes:.1f} min, {len(entries)} utts, "
                  f"{elapsed:.0f} s elapsed, ~{left:.0f} s left", flush=True)
    real_speakers, real_entries = add_real_speech(out, real or {}, seed, augment_share)
    from .joined import add_joined  # it builds on this module's lines
    entries += real_entries
    entries += add_joined(out, entries, seed)
    entries.sort(key=lambda e: e["id"])
    return write_index(out, speakers + real_speakers, entries, seed, engines, augment_share)


# ---------------------------------------------------------------------------- real speech
REAL_SOURCES = {"queen": "acted_english", "fillets": "acted_dutch"}  # source -> its labeller module
REAL_VAL_SHARE = 0.15  # share of real speakers held out whole
REAL_NEUTRAL_SHARE = 0.3  # share of real lines performed in the neutral style


def as_silver(face: np.ndarray, tongue: np.ndarray, engine: str, rng: np.random.Generator
              ) -> tuple[np.ndarray, np.ndarray]:
    """A silver line's curves: no tongue, and for TTS the video solver's degradation. TTS silver stands
    in for video-solved capture; real speech is silver for its automatic labels (mesh only), and a
    solver's lag and undershoot on top of them would teach the model to close the lips late and short
    exactly on the speech that sounds real."""
    return (face if engine in REAL_SOURCES else degrade_silver(face, rng)), np.zeros_like(tongue)


def real_speaker_held_out(source: str, voice: str, seed: int) -> bool:
    """Whether the corpus of `seed` holds real voice `voice` of `source` out whole (split "val"): a pure
    function of the names, so evaluation sets can pick the same voices without building a corpus."""
    return zlib.crc32(f"{seed}:{source}_{voice}".encode()) % 1000 < REAL_VAL_SHARE * 1000


def real_speaker(source: str, clip: RealClip, seed: int) -> Speaker:
    """The corpus speaker of a real line; its split is a pure function of the voice's name."""
    held = real_speaker_held_out(source, clip.speaker, seed)
    return Speaker(name=f"{source}_{clip.speaker}", voice=clip.speaker, f0_mean=0.0, f0_std=0.0, stretch=1.0,
                   neutral=False, split="val" if held else "train", engine=source, lang=clip.lang)


def real_job(clip: RealClip, speaker: Speaker, augment_share: float) -> Job:
    """A real line as a corpus job: always silver (automatic labels, mesh only); its style
    is drawn per line like a styled TTS speaker's, or neutral for a share of lines."""
    rng = np.random.default_rng(zlib.crc32(("real" + clip.uid).encode()))
    neutral = rng.random() < REAL_NEUTRAL_SHARE
    return Job(clip.uid, replace(speaker, neutral=neutral), clip.text, silver=True,
               augment=bool(rng.random() < augment_share))


def labeller(source: str):
    """The module that finds and labels a real-speech source's lines (`labelled_clips`)."""
    import importlib
    return importlib.import_module(f".{REAL_SOURCES[source]}", __package__)


def add_real_speech(out: Path, minutes: dict[str, float], seed: int, augment_share: float
                    ) -> tuple[list[Speaker], list[dict]]:
    """Label (cached under out/labels/SOURCE) and write the real lines of each source."""
    speakers: dict[str, Speaker] = {}
    entries: list[dict] = []
    utt_dir = out / "utt"
    utt_dir.mkdir(parents=True, exist_ok=True)
    for source, mins in minutes.items():
        if source not in REAL_SOURCES:
            raise ValueError(f"unknown real-speech source {source!r} (choose from {', '.join(REAL_SOURCES)})")
        clips = labeller(source).labelled_clips(out / "labels" / source, mins, log=lambda m: print(f"[corpus] {m}", flush=True))
        for clip in clips:
            sp = speakers.setdefault(clip.speaker, real_speaker(source, clip, seed))
            job = real_job(clip, sp, augment_share)
            done = finished_entry(utt_dir, job)
            entries.append(done if done is not None else write_utterance(utt_dir, job, clip.samples, list(clip.segments)))
        print(f"[corpus] {source}: {len(clips)} real lines, {sum(len(c.samples) for c in clips) / SR / 60:.1f} min, "
              f"{sum(s.engine == source for s in speakers.values())} speakers", flush=True)
    return list(speakers.values()), entries


def parse_real(spec: str) -> dict[str, float]:
    """"queen:80,fillets:40" -> {"queen": 80.0, "fillets": 40.0}."""
    out = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        source, _, mins = part.partition(":")
        out[source] = float(mins)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--minutes", type=float, required=True)
    ap.add_argument("--engines", default=",".join(ENGINES),
                    help=f"comma-separated, from {','.join(ENGINES)} (flite is held out for testing)")
    ap.add_argument("--augment-share", type=float, default=AUGMENT_SHARE,
                    help="share of utterances with augmented recording conditions (0 = all clean)")
    ap.add_argument("--real", default="", type=parse_real,
                    help="real speech (silver) as SOURCE:MINUTES,..., from " + ",".join(REAL_SOURCES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="parallel synthesis processes")
    a = ap.parse_args(argv)
    engines = tuple(e.strip() for e in a.engines.split(",") if e.strip())
    index = build(a.out, a.minutes, a.seed, a.jobs, engines, a.augment_share, a.real)
    print(f"[corpus] done: {len(index['utterances'])} utterances, {index['total_minutes']:.1f} min, "
          f"train {index['split']['train']}, val {index['split']['val']} (neutral {index['split']['val_neutral']})")
    print(json.dumps(index["summary"], indent=1))
    if unknown_phones:
        print(f"[corpus] unknown phones mapped to {NEUTRAL_PHONE}: {dict(unknown_phones)}", file=sys.stderr)


if __name__ == "__main__":
    main()
