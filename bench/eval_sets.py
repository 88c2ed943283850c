"""The evaluation sets the lip-sync numbers are reported on (DESIGN.md "How we measure", "Data").

    python bench/eval_sets.py [--rebuild] [--spot-check]

Six sets, built once and cached under data/eval (gitignored), loaded as `EvalItem`s:

- ``tts``: held-out synthetic speech. A fixed list of sentences (below; written for this set, not
  drawn from the training corpus' grammar) spoken by every flite voice. flite is never used for
  training, so these are unseen voices and an unseen synthesizer. Phone timings are flite's own
  (`-psdur`), i.e. exact.
- ``real``: real English read speech from Debian's pocketsphinx-testdata, restricted to the
  recordings whose words are known, force-aligned to phones with pocketsphinx's bundled en-us
  acoustic model and CMU dictionary. Timings are an aligner's (10 ms frames), not ground truth.
- ``queen``: real English voice acting from the game Flight of the Amazon Queen (11 kHz, cartoonish
  voices), every usable line of the characters the training corpus holds out whole
  (`corpus.real_speaker_held_out`, corpus seed 0), so none of them is ever trained on. Phones are
  pocketsphinx's forced alignment of the game's subtitles (`core/queen.py`, labels cached under
  data/eval/queen-labels): again an aligner's timings, on audio further from the acoustic model.
- ``langs``: a development set, not a check set: up to corpus.LANGS_PER_LANGUAGE gold lines per language
  (34 languages) from the validation split of the training corpus at CORPUS (build it first: `./dev
  train` builds it before training), drawn by `corpus.langs_lines`, clean and augmented as the corpus
  made them; the neutral preset is fit on other lines. Its speakers are the languages, so the
  F1-by-speaker line reads per language. The validation split is never trained on, but its
  voices and synthesizers are the corpus', so these figures flatter the model: use them to compare
  ways of sealing across languages, not as held-out quality.
- ``voices``: a development set beside langs: the langs set's espeak-ng lines of each language
  spoken again, clean, by VOICES_PER_LANGUAGE new settings of that language's voice (variant,
  pitch, rate and range drawn with VOICES_SEED, no variant a corpus speaker of the voice has).
  langs holds one voice per language, and one voice can sink a language; this set says whether a
  low figure is the language or the voice. Speakers are the languages, as in langs.
- ``rates``: a development set beside langs: the langs set's espeak-ng lines, each spoken again, clean,
  in its own held-out setting (variant, pitch, range) at each of RATES words per minute. Its speakers
  are the rates, so the F1-by-speaker line says how closure holds up as speech gets faster (of the
  voices set's settings, rate is the one that goes with a voice's F1).

Ground-truth face curves are not cached: `ground_truth(item)` recomputes them from the phones with
`performance.perform` (neutral style, the clip's frame loudness), so they follow the current
coarticulation model. bpy-free.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from voice2face.core.corpus import acted_english as queen
from voice2face.core.corpus import build as corpus
from voice2face.core.corpus import coarticulation as performance
from voice2face.core.corpus import espeak
from voice2face.core.runtime import audio, features
from voice2face.core.runtime.aligner import ALIGN_SILPROB, align_pocketsphinx
from voice2face.core.runtime.files import write_atomic
from voice2face.core.runtime.phones import BILABIALS, normalize

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "data" / "eval"
SR = 16000
Segment = tuple[float, float, str]

# --------------------------------------------------------------------------------------- TTS set
FLITE_VOICES = ("kal", "kal16", "awb", "rms", "slt")  # every voice Debian's flite ships (kal is 8 kHz)
LEAD_S, TAIL_S, PAUSE_S = 0.4, 0.5, 0.7  # silence added before, after, and between " | " parts
DITHER = 1e-4  # std of the faint noise in added silence (about -80 dBFS), so it is not digital zero

# Written for this set: everyday sentences, most with several /p b m/ (word-initial, medial, final,
# clusters like "mb", "mp", "pm", and bilabials next to /f v/ as in "up from"), commas for short
# pauses. " | " splits a line into parts synthesized separately and joined by PAUSE_S of silence (flite
# itself pauses only ~0.2 s at a comma or full stop: too short for the rest-in-silence measure).
SENTENCES = (
    "Bob made a map, but maybe Pam moved it.",
    "Please pass me the brown paper bag.",
    "My mother bought apples, plums, and bananas.",
    "The baby grabbed the blue balloon and laughed.",
    "Put the pumpkin pie by the window, please.",
    "Ben painted a picture of a big purple boat.",
    "I remember the time we camped by the lake.",
    "Mom, the bus is coming. | Bring your umbrella.",
    "Maybe we should stop. | It might rain soon.",
    "The plumber fixed the pipe, and then he left.",
    "Bright lamps hung above the empty room.",
    "Pick up the maps, and put them in the box.",
    "Her mobile phone beeped twice, then stopped.",
    "The symphony begins at seven, so please be prompt.",
    "He jumped up from the bench and ran home.",
    "Bubbles popped on the top of the warm bath.",
    "We may need more pepper, and some lemon.",
    "Sam combed his hair, but it was still a mess.",
    "A bumblebee buzzed past my open window.",
    "Paul and Emma played ping pong in the basement.",
    "Wait a moment. | I am not ready yet.",
    "The museum opens at nine, but the shop opens at ten.",
    "Tim kept the puppy in a basket by the bed.",
    "Every member brought a small problem to the meeting.",
    "Please be polite. | People at the bank are busy.",
    "The ship sailed past the marble lighthouse.",
    "Bill, bring the map back to me by Monday.",
    "My brother builds model planes in his spare time.",
    "The campfire smoke drifted up, above the pines.",
    "Pamela bumped her elbow on the cabinet.",
    "We went to the beach, and swam in the sea.",
    "Big drops of rain tapped on the roof.",
    "The map shows a bumpy path up the mountain.",
    "Mix the butter, the sugar, and a bit of milk.",
    "Don't be upset. | It was only a simple mistake.",
    "The band played music until midnight.",
    "Amber and Bob, please open the main gate.",
    "I bought a map, a compass, and a warm blanket.",
    "The bottle broke, and the milk spilled on the carpet.",
    "Pete promised to call me. | Maybe before lunch.",
    "Most people prefer apples to plums.",
    "His boss asked him to submit the report by May.",
    "A mob of birds perched on the lamp post.",
    "The captain stepped up, and spoke to the crowd.",
    "Bumpy roads make my stomach upset.",
    "Please buy more bread, butter, and jam.",
    "Remember to lock the barn. | Bedtime is at nine.",
    "The puppet show was a big hit with the kids.",
    "Lamb stew tastes better with potatoes.",
    "My umbrella blew away in the storm.",
    "Maybe, just maybe, the bus will be on time.",
    "Nobody knew, so we waited. | Then we went home.",
    "The little robot beeped, and blinked its lamps.",
    "Emily plays the trumpet in the school band.",
    "Tom made a simple plan. | It worked.",
    "Bring a pen and paper to the exam.",
    "The sun is up, and the sky is clear.",
    "I think she said yes. | But I'm not sure.",
    "Sit down. | Tell us the whole story.",
    "The kitchen is clean, and the dishes are dry.",
)


@dataclass
class EvalItem:
    id: str
    samples: np.ndarray          # float32 mono 16 kHz
    phones: list[Segment]        # (start_s, end_s, phone) in the project's lower-case names; silence "pau"
    set: str                     # one of SETS
    speaker: str
    text: str = ""
    words: list[Segment] = field(default_factory=list)  # (start_s, end_s, word) where an aligner gave them
    timing: str = "exact"        # "exact" (TTS) or "aligned" (forced alignment)

    @property
    def n_frames(self) -> int:
        return features.frame_count(len(self.samples))

    @property
    def duration_s(self) -> float:
        return len(self.samples) / SR


def ground_truth(item: EvalItem) -> tuple[np.ndarray, np.ndarray]:
    """(face, tongue) rig curves the corpus' performance model gives this clip's phones: neutral
    style, driven by the clip's own frame loudness (as the training corpus' ground truth is)."""
    n = item.n_frames
    return performance.perform(item.phones, n, performance.Style.neutral(),
                               performance.frame_loudness(item.samples, n))


def parse_psdur(stdout: str) -> list[Segment]:
    """flite `-psdur` output ("pau:0.193 b:0.224 ...", phone:end_time) -> segments."""
    segs, start = [], 0.0
    for phone, end in re.findall(r"([A-Za-z#]+):(\d+(?:\.\d+)?)", stdout):
        end = float(end)
        if end > start:
            segs.append((start, end, normalize(phone)))
        start = max(start, end)
    return segs


def synthesize_flite(text: str, voice: str, tmp: Path) -> tuple[np.ndarray, list[Segment]]:
    """One flite utterance: 16 kHz samples and its exact phone segments."""
    wav = tmp / f"{voice}-{hashlib.sha1(text.encode()).hexdigest()[:10]}.wav"
    run = subprocess.run(["flite", "-voice", voice, "-t", text, "-o", str(wav), "-psdur"],
                         capture_output=True, text=True, check=True)
    segs = parse_psdur(run.stdout)
    if not segs:
        raise RuntimeError(f"flite -voice {voice}: no phone timings in its output for {text!r}")
    samples = audio.load_audio(wav)
    # the last phone (pau) ends at the end of the file; keep the timings inside the audio
    dur = len(samples) / SR
    segs = [(s, min(e, dur), p) for s, e, p in segs if s < dur]
    return samples, segs


def _silence(seconds: float, rng: np.random.Generator) -> np.ndarray:
    return (rng.standard_normal(int(round(seconds * SR))) * DITHER).astype(np.float32)


def synthesize_line(line: str, voice: str, tmp: Path, seed: int) -> tuple[np.ndarray, list[Segment]]:
    """A SENTENCES line: its " | " parts synthesized, joined by PAUSE_S and padded by LEAD_S / TAIL_S of
    silence; phone segments shifted to match, with neighbouring pauses merged into one."""
    rng = np.random.default_rng(seed)
    pieces, segs, t = [_silence(LEAD_S, rng)], [(0.0, LEAD_S, "pau")], LEAD_S
    parts = [p.strip() for p in line.split("|")]
    for i, part in enumerate(parts):
        x, ps = synthesize_flite(part, voice, tmp)
        t0 = sum(len(p) for p in pieces) / SR  # exact sample time of this part's start
        pieces.append(x)
        segs += [(s + t0, e + t0, p) for s, e, p in ps]
        gap = PAUSE_S if i < len(parts) - 1 else TAIL_S
        t = (sum(len(p) for p in pieces)) / SR
        pieces.append(_silence(gap, rng))
        segs.append((t, t + len(pieces[-1]) / SR, "pau"))
    merged: list[Segment] = []
    for s, e, p in segs:
        if merged and p == "pau" and merged[-1][2] == "pau":
            merged[-1] = (merged[-1][0], e, "pau")
        elif merged:
            merged.append((merged[-1][1], e, p))  # contiguous by construction; removes float seams
        else:
            merged.append((s, e, p))
    return np.concatenate(pieces), merged


def _build_tts(folder: Path, jobs: int) -> list[dict]:
    if not shutil.which("flite"):
        raise RuntimeError("flite is not installed (apt-get install flite): cannot build the held-out TTS set")
    work = [(v, i, s) for v in FLITE_VOICES for i, s in enumerate(SENTENCES)]
    with tempfile.TemporaryDirectory(prefix="v2f-eval-flite-") as tmp:
        def one(job):
            voice, i, text = job
            samples, segs = synthesize_line(text, voice, Path(tmp), seed=1000 * FLITE_VOICES.index(voice) + i)
            return EvalItem(f"{voice}-{i:02d}", samples, segs, "tts", f"flite-{voice}", text.replace(" | ", " "))
        with ThreadPoolExecutor(max(1, jobs)) as pool:
            items = list(pool.map(one, work))
    return [_save(folder, it) for it in items]


# -------------------------------------------------------------------------------------- real set
PS_DATA = Path("/usr/share/pocketsphinx/test/data")

# (id, file under PS_DATA, speaker, words as spoken, where the words come from)
REAL_CLIPS = (
    ("goforward", "goforward.raw", "ps-goforward", "go forward ten meters", "pocketsphinx alignment test"),
    ("something", "something.raw", "ps-goforward", "go somewhere and do something",
     "pocketsphinx en-us decode, 1-best = 2-best (no shipped transcript)"),
    ("tidigits-dhd-2934z", "tidigits/dhd.2934z.raw", "tidigits-dhd", "two nine three four zero",
     "TIDIGITS file name (z = zero)"),
) + tuple(
    (f"cards-{n}", f"cards/{n}.wav", "cards", text, "cards/cards.transcription")
    for n, text in (("001", "ten of clubs"), ("002", "four queen of clubs"), ("003", "seven of clubs"),
                    ("004", "five five"), ("005", "eight of spades four of clubs seven of hearts"))
) + tuple(
    (f"librivox-{n}", f"librivox/sense_and_sensibility_01_austen_64kb-{n}.wav", "librivox-austen", text,
     "librivox/transcription")
    for n, text in (
        ("0870", "and mister john dashwood had then leisure to consider how much there might be prudently "
                 "in his power to do for them"),
        ("0880", "he was not an ill disposed young man"),
        ("0890", "unless to be rather cold hearted and rather selfish is to be ill disposed"),
        ("0920", "had he married a more a amiable woman he might have been made still more respectable "
                 "than he was"),
        ("0930", "he might even have been made amiable himself"),
    )
)
# Left out: numbers.raw (no transcript shipped; the recognizer's guess "thirty three four or six
# ninety two" is not trustworthy) and tidigits/*.mfc (features only, no audio).


def read_clip(path: Path) -> np.ndarray:
    """A pocketsphinx-testdata recording as float32 16 kHz (.raw: 16-bit LE mono 16 kHz)."""
    if path.suffix == ".raw":
        pcm = np.fromfile(path, dtype="<i2").astype(np.float32) / 32768.0
        return audio.from_samples(pcm, SR, source=str(path))
    return audio.load_audio(path)


def _require_pocketsphinx(name: str) -> None:
    try:
        import pocketsphinx  # noqa: F401
    except ImportError as e:
        raise RuntimeError(f"pocketsphinx is not installed (pip install pocketsphinx): cannot align the {name} set") from e


def _build_real(folder: Path) -> list[dict]:
    _require_pocketsphinx("real")
    if not PS_DATA.is_dir():
        raise RuntimeError(f"{PS_DATA} is missing (apt-get install pocketsphinx-testdata)")
    entries = []
    for cid, rel, speaker, text, _source in REAL_CLIPS:
        samples = read_clip(PS_DATA / rel)
        phones, words = align_pocketsphinx(samples, text)
        entries.append(_save(folder, EvalItem(cid, samples, phones, "real", speaker, text, words, "aligned")))
    return entries


# ------------------------------------------------------------------------------------- queen set
QUEEN_SEED = 0  # the corpus seed whose held-out characters make the set (the corpus' default seed)


def queen_speakers() -> list[str]:
    """The Flight of the Amazon Queen characters the corpus of QUEEN_SEED holds out whole."""
    if not queen.QUEEN_1C.is_file():
        raise RuntimeError(f"{queen.QUEEN_1C} is missing (apt-get install flight-of-the-amazon-queen): "
                           "cannot build the queen set")
    return sorted({s for s in queen.speakers().values() if corpus.real_speaker_held_out("queen", s, QUEEN_SEED)})


def _build_queen(folder: Path, labels: Path) -> list[dict]:
    """Every usable line of the held-out characters, labels cached in `labels` (kept across rebuilds
    of the set: aligning all of them costs about a CPU minute)."""
    held = set(queen_speakers())
    _require_pocketsphinx("queen")
    clips = queen.labelled_clips(labels, float("inf"), keep=held.__contains__)
    return [_save(folder, EvalItem(c.uid, c.samples, list(c.segments), "queen", c.speaker, c.text, [], "aligned"))
            for c in clips]


CORPUS = ROOT / "data" / "train" / "corpus"


def _build_langs(folder: Path) -> list[dict]:
    index = CORPUS / "index.json"
    if not index.is_file():
        raise FileNotFoundError(f"the langs set is drawn from the training corpus, and {index} is missing: "
                                "build the corpus first (./dev train builds it before training)")
    out = []
    for e in corpus.langs_lines(json.loads(index.read_text())):
        with np.load(CORPUS / "utt" / f"{e['id']}.npz", allow_pickle=False) as z:
            phones = [(float(a), float(b), str(p)) for a, b, p in zip(z["phones_start"], z["phones_end"], z["phones"])]
            text = str(z["text"])
        samples = audio.load_audio(CORPUS / "utt" / f"{e['id']}.wav")
        out.append(_save(folder, EvalItem(e["id"], samples, phones, "langs", e["lang"], text)))
    return out


VOICES_PER_LANGUAGE = 3
VOICES_SEED = 99


def voice_settings(lang: str, voice: str, taken: set[str]) -> list[corpus.Speaker]:
    """VOICES_PER_LANGUAGE settings of espeak voice `voice`, none with a variant in `taken`."""
    rng = np.random.default_rng([VOICES_SEED, int(hashlib.sha1(lang.encode()).hexdigest()[:8], 16)])
    free = [v for v in espeak.VARIANTS if v not in taken]
    variants = rng.choice(free, VOICES_PER_LANGUAGE, replace=False)
    return [_held_out(f"{lang}{k}", f"{voice}+{v}", lang, **corpus.espeak_prosody(rng)) for k, v in enumerate(variants)]


def _held_out(name: str, voice: str, lang: str, rate: int, pitch: int, prange: int) -> corpus.Speaker:
    """A neutral held-out espeak-ng speaker of a development set."""
    return corpus.Speaker(name=name, voice=voice, f0_mean=0.0, f0_std=0.0, stretch=1.0, neutral=True, split="val",
                          engine="espeak", lang=lang, rate=rate, pitch=pitch, prange=prange)


RATES = (140, 180, 220)  # espeak-ng words per minute; the corpus draws 130-230


def rate_settings(speaker: dict) -> list[corpus.Speaker]:
    """A corpus espeak-ng speaker (its index entry) at each of RATES, all else kept."""
    return [_held_out(f"{rate}wpm", speaker["voice"], speaker["lang"], rate, speaker["pitch"], speaker["prange"])
            for rate in RATES]


def _espeak_lines(cache: Path, key: Callable[[EvalItem], str]) -> dict[str, list[EvalItem]]:
    """The langs set's espeak-ng lines grouped by `key`, in the set's order."""
    lines: dict[str, list[EvalItem]] = {}
    for it in load("langs", cache):
        if it.id.startswith("espeak_"):
            lines.setdefault(key(it), []).append(it)
    return lines


def _spoken(folder: Path, jobs: list[corpus.Job], name: str, speaker: Callable[[corpus.Job], str]) -> list[dict]:
    """Synthesize the jobs and save each as an item of set `name`, its speaker `speaker(job)`."""
    with tempfile.TemporaryDirectory() as tmp:
        spoken = corpus.synthesize_espeak(jobs, Path(tmp) / "espeak")
    out = []
    for j in jobs:
        if j.uid in spoken:
            samples, segs = spoken[j.uid]
            out.append(_save(folder, EvalItem(j.uid, samples, [(float(a), float(b), str(p)) for a, b, p in segs],
                                              name, speaker(j), j.text)))
    return out


def _build_rates(folder: Path, cache: Path) -> list[dict]:
    speakers = json.loads((CORPUS / "index.json").read_text())["speakers"]
    out = []
    for name, items in sorted(_espeak_lines(cache, lambda it: it.id.rsplit("-", 1)[0]).items()):  # by corpus speaker
        jobs = [corpus.Job(f"{name}-{sp.name}-{i:03d}", sp, it.text, silver=False)
                for sp in rate_settings(speakers[name]) for i, it in enumerate(items)]
        out += _spoken(folder, jobs, "rates", lambda j: j.speaker.name)
    return out


def _build_voices(folder: Path, cache: Path) -> list[dict]:
    speakers = json.loads((CORPUS / "index.json").read_text())["speakers"].values()
    lines = _espeak_lines(cache, lambda it: it.speaker)  # by language
    voice_of = {}  # a language's first espeak-ng voice ("en", not "en-us")
    for voice, _ in corpus.ESPEAK_VOICES:
        voice_of.setdefault(espeak.lang_of(voice), voice)
    out = []
    for lang, voice in voice_of.items():
        if lang not in lines:
            continue
        taken = {s["voice"].split("+")[1] for s in speakers if s["voice"].startswith(voice + "+")}
        jobs = [corpus.Job(f"{sp.name}-{i:03d}", sp, it.text, silver=False)
                for sp in voice_settings(lang, voice, taken) for i, it in enumerate(lines[lang])]
        out += _spoken(folder, jobs, "voices", lambda j: j.speaker.lang)
    return out


# ------------------------------------------------------------------------------------ the cache
SETS = ("tts", "real", "queen", "langs", "voices", "rates")
CHECK_SETS = SETS[:3]  # what the targets are measured on; langs, voices and rates are for development


def _version(name: str) -> str:
    """Changes whenever what a set is built from changes (its list, voices, clips, aligner, this format)."""
    if name == "tts":
        spec = [FLITE_VOICES, SENTENCES, [LEAD_S, TAIL_S, PAUSE_S, DITHER]]
    elif name == "real":
        spec = [REAL_CLIPS, ALIGN_SILPROB]
    elif name == "langs":
        index = CORPUS / "index.json"
        spec = [hashlib.sha1(index.read_bytes()).hexdigest() if index.is_file() else "",
                corpus.LANGS_PER_LANGUAGE, corpus.LANGS_SEED, "text"]
    elif name == "voices":
        spec = [_version("langs"), VOICES_PER_LANGUAGE, VOICES_SEED, espeak.VARIANTS, corpus.ESPEAK_VOICES]
    elif name == "rates":
        spec = [_version("langs"), RATES]
    else:
        spec = [queen.LABELLER, queen_speakers(), [queen.MIN_S, queen.MAX_S, queen.SPEECH_DBFS, queen.MIN_SOUND_S]]
    return hashlib.sha1(json.dumps({"format": 3, name: spec}).encode()).hexdigest()[:16]


def _save(folder: Path, it: EvalItem) -> dict:
    path = folder / f"{it.id}.npz"
    write_atomic(path, lambda f: np.savez(
             f, samples=it.samples.astype(np.float32),
             ph_start=np.array([s for s, _, _ in it.phones]), ph_end=np.array([e for _, e, _ in it.phones]),
             ph_name=np.array([p for _, _, p in it.phones], dtype=str),
             w_start=np.array([s for s, _, _ in it.words], np.float64),
             w_end=np.array([e for _, e, _ in it.words], np.float64),
             w_name=np.array([w for _, _, w in it.words], dtype=str)))
    return dict(id=it.id, set=it.set, speaker=it.speaker, text=it.text, timing=it.timing,
                duration_s=round(it.duration_s, 4))


def _load_item(folder: Path, e: dict) -> EvalItem:
    with np.load(folder / f"{e['id']}.npz", allow_pickle=False) as z:
        phones = [(float(s), float(t), str(p)) for s, t, p in zip(z["ph_start"], z["ph_end"], z["ph_name"])]
        words = [(float(s), float(t), str(w)) for s, t, w in zip(z["w_start"], z["w_end"], z["w_name"])]
        return EvalItem(e["id"], z["samples"].astype(np.float32), phones, e["set"], e["speaker"], e["text"],
                        words, e["timing"])


def build(name: str, cache: Path = CACHE, jobs: int = 2, force: bool = False) -> Path:
    """Build set `name` into cache/<name> unless an up-to-date copy is there; returns the folder."""
    if name not in SETS:
        raise ValueError(f"unknown evaluation set {name!r}; choose from {SETS}")
    folder = Path(cache) / name
    index = folder / "index.json"
    if not force and index.is_file():
        try:
            if json.loads(index.read_text()).get("version") == _version(name):
                return folder
        except (ValueError, OSError):
            pass
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    if name == "tts":
        entries = _build_tts(folder, jobs)
    elif name == "real":
        entries = _build_real(folder)
    elif name == "langs":
        entries = _build_langs(folder)
    elif name == "voices":
        entries = _build_voices(folder, Path(cache))
    elif name == "rates":
        entries = _build_rates(folder, Path(cache))
    else:
        entries = _build_queen(folder, Path(cache) / "queen-labels")
    write_atomic(index, json.dumps({"version": _version(name), "items": entries}, indent=1).encode())
    return folder


def load(name: str, cache: Path = CACHE, jobs: int = 2) -> list[EvalItem]:
    """The items of set `name` (one of SETS), building and caching it first if needed."""
    folder = build(name, cache, jobs)
    entries = json.loads((folder / "index.json").read_text())["items"]
    return [_load_item(folder, e) for e in entries]


def quick_subset(items: list[EvalItem]) -> list[EvalItem]:
    """Every TTS sentence once, the voices taking turns (sentence i by voice i mod 5): a fifth of
    the set, every sentence and voice still in it. Other sets are returned whole."""
    out = []
    for it in items:
        if it.set != "tts":
            out.append(it)
            continue
        voice, idx = it.id.rsplit("-", 1)
        if FLITE_VOICES.index(voice) == int(idx) % len(FLITE_VOICES):
            out.append(it)
    return out


# ---------------------------------------------------------------------------- alignment checks
def boundary_errors(truth: list[Segment], aligned: list[Segment]) -> np.ndarray:
    """|aligned - true| start and end times (s) of the i-th speech phone of each; only meaningful
    when both have as many speech phones (`spot_check` checks; names may differ, e.g. ax/ah)."""
    a = [(s, e) for s, e, p in aligned if p != "pau"]
    t = [(s, e) for s, e, p in truth if p != "pau"]
    n = min(len(a), len(t))
    return np.abs(np.array([x for st in a[:n] for x in st]) - np.array([x for st in t[:n] for x in st]))


def spot_check(n_tts: int = 12, silprob: float = ALIGN_SILPROB) -> None:
    """Print word timings of the real clips, and measure the aligner where the truth is known:
    align flite's own audio to its text with pocketsphinx and compare to flite's exact timings."""
    from voice2face.core.training import metrics

    for it in load("real"):
        if silprob != ALIGN_SILPROB:
            it.phones, it.words = align_pocketsphinx(it.samples, it.text, silprob)
        print(f"{it.id} ({it.duration_s:.2f} s): " + " ".join(f"{w}[{s:.2f}-{e:.2f}]" for s, e, w in it.words))
        print("    /p b m/: " + " ".join(f"{p}[{s:.2f}-{e:.2f}]" for s, e, p in it.phones if p in BILABIALS))
    print(f"\npocketsphinx forced alignment of {n_tts} flite clips vs flite's exact timings:")
    errs, f1s, ev, pauses, found = [], [], [], 0, 0
    items = load("tts")
    for it in [items[(37 * k) % len(items)] for k in range(n_tts)]:  # a spread of voices and sentences
        words = re.sub(r"[^a-z' ]", " ", it.text.lower()).split()
        try:
            aligned, _ = align_pocketsphinx(it.samples, " ".join(words), silprob)
        except RuntimeError as e:
            print(f"  {it.id}: {e}")
            continue
        seq_t = [p for _, _, p in it.phones if p != "pau"]
        seq_a = [p for _, _, p in aligned if p != "pau"]
        # the aligner's /p b m/ frames scored as if they were a perfect closure track against flite's:
        # the ceiling that alignment error alone puts on closure scores of the real set
        _, pos_a = metrics.frame_labels(aligned, it.n_frames)
        sc = metrics.closure_scores(np.where(pos_a, 0.0, 1.0), it.phones)
        f1s.append(sc.f1)
        ev.append(sc.event_recall)
        inner = [(s, e) for s, e, p in it.phones[1:-1] if p == "pau"]
        pauses += len(inner)
        found += sum(any(p == "pau" and min(e, b) - max(s, a) > 0.5 * (b - a) for s, e, p in aligned)
                     for a, b in inner)
        same = len(seq_t) == len(seq_a)
        if same:
            errs.append(boundary_errors(it.phones, aligned))
        names = sum(x != y for x, y in zip(seq_t, seq_a)) if same else -1
        print(f"  {it.id}: {len(seq_a)} vs {len(seq_t)} phones ({names} names differ), "
              f"bilabial frame F1 {sc.f1:.2f}, events {sc.event_recall:.2f}, mid-sentence pauses {len(inner)}")
    if errs:
        e = np.concatenate(errs)
        print(f"  boundary |error| over {len(errs)} clips: median {1000 * np.median(e):.0f} ms, 90th pct "
              f"{1000 * np.percentile(e, 90):.0f} ms, within 20 ms {np.mean(e <= 0.02):.2f}, within 50 ms "
              f"{np.mean(e <= 0.05):.2f}")
    print(f"  bilabial frame F1 of aligned vs exact labels: mean {np.mean(f1s):.2f}; event recall {np.mean(ev):.2f}")
    print(f"  mid-sentence pauses the aligner found (>half covered by its silence): {found}/{pauses}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rebuild", action="store_true", help="rebuild the cached sets")
    ap.add_argument("--spot-check", action="store_true", help="print alignments and the aligner's error on TTS")
    ap.add_argument("--silprob", type=float, default=ALIGN_SILPROB, help="aligner silence prior (spot check)")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    for name in CHECK_SETS:
        folder = build(name, jobs=args.jobs, force=args.rebuild)
        items = load(name)
        print(f"{name}: {len(items)} clips, {sum(i.duration_s for i in items) / 60:.1f} min, "
              f"{sum(p in BILABIALS for i in items for _, _, p in i.phones)} /p b m/, "
              f"{len({i.speaker for i in items})} speakers -> {folder}")
    if args.spot_check:
        spot_check(silprob=args.silprob)


if __name__ == "__main__":
    main()
