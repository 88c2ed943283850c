"""Phones -> coarticulated rig curves, augmentation, espeak-ng timings, and the corpus builder."""
import ctypes.util
import json
import math
import shutil

import numpy as np
import pytest
import soundfile as sf
from voice2face.core.corpus import augment as ag
from voice2face.core.corpus import build as corpus
from voice2face.core.corpus import coarticulation as pf
from voice2face.core.corpus import espeak
from voice2face.core.corpus import visemes as ph
from voice2face.core.head.channels import FACE_CHANNELS, TONGUE_CHANNELS
from voice2face.core.runtime import phones
from voice2face.core.training import metrics

JAW = FACE_CHANNELS.index("jawOpen")
CLOSE = FACE_CHANNELS.index("mouthClose")
TIP = TONGUE_CHANNELS.index("tongueTipUp")

# deliberately frame-misaligned, with 30 ms bilabials and a long inner pause
SEGS = [(0.0, 0.4, "pau"), (0.4, 0.43, "b"), (0.43, 0.6, "aa"), (0.6, 0.66, "m"), (0.66, 0.8, "ae"),
        (0.8, 0.83, "p"), (0.83, 0.9, "iy"), (0.9, 0.95, "t"), (0.95, 1.1, "uw"), (1.1, 1.13, "m"),
        (1.13, 1.9, "pau"), (1.9, 1.95, "d"), (1.95, 2.1, "ow"), (2.1, 2.135, "b"), (2.135, 2.2, "f"),
        (2.2, 2.35, "ay"), (2.35, 2.9, "pau")]
N = math.ceil(2.9 * 30)
STYLES = [pf.Style.neutral()] + [pf.Style.random(np.random.default_rng(i)) for i in range(6)]


def _near(n: int, start: float, end: float) -> list[int]:
    """Frames whose time lies in the segment or within half a frame of it."""
    return [i for i in range(n) if start - 1 / 60 <= i / 30 <= end + 1 / 60]


def _sealed(face: np.ndarray, start: float, end: float) -> bool:
    """The template head's lips touch (the closure metric's test) in a frame of the segment."""
    gap = metrics.lip_gap(face[_near(len(face), start, end)])
    return bool((gap < metrics.CLOSED_GAP_M).any())


@pytest.mark.parametrize("style", STYLES)
def test_bilabials_seal_the_lips(style):
    loud = np.random.default_rng(0).normal(-20, 6, N)  # wild loudness must not break a seal
    face, _ = pf.perform(SEGS, N, style, loud)
    for s, e, p in SEGS:
        if p in phones.BILABIALS:
            assert _sealed(face, s, e), (p, s, style)


def test_shapes_range_and_rest():
    face, tongue = pf.perform(SEGS, N)
    assert face.shape == (N, len(FACE_CHANNELS)) and tongue.shape == (N, len(TONGUE_CHANNELS))
    assert face.dtype == np.float32 and face.min() >= 0 and face.max() <= 1 and tongue.max() <= 1
    t = np.arange(N) / 30
    for s, e, p in SEGS:
        if p == "pau":  # 0.3 s into a pause (and 0.3 s before the next phone) the face rests
            rest = (t >= (s + 0.3 if s > 0 else 0)) & (t <= (e - 0.3 if e < SEGS[-1][1] else e))
            assert rest.any() and np.abs(face[rest]).max() < 1e-3 and np.abs(tongue[rest]).max() < 1e-3
    assert face[t < 0.2].max() < 1e-3  # leading pause is the rest pose
    assert face[(t > 0.45) & (t < 0.55), JAW].max() > 0.3  # the /aa/ opens the jaw


def test_tongue_tip_peaks_in_alveolars():
    _, tongue = pf.perform(SEGS, N)
    peak = int(np.argmax(tongue[:, TIP]))
    assert any(p in ("t", "d") and peak in _near(N, s, e) for s, e, p in SEGS)


def test_curves_are_smooth():
    for style in STYLES:
        face, tongue = pf.perform(SEGS, N, style)
        d2 = np.abs(np.diff(np.concatenate([face, tongue], 1), 2, axis=0))
        assert d2.mean() < 0.03
        assert d2[:, JAW].max() < 0.4  # the jaw never snaps back and forth
        # no jitter: the jaw changes direction only a few times per phone
        turns = np.sum(np.diff(np.sign(np.round(np.diff(face[:, JAW]), 3))) != 0)
        assert turns < 2 * len(SEGS)


def test_loudness_scales_jaw_mildly():
    t = np.arange(N) / 30
    quiet, _ = pf.perform(SEGS, N, loudness_db=np.where((t > 0.35) & (t < 0.7), -30.0, -20.0))
    base, _ = pf.perform(SEGS, N)
    vowel = slice(int(0.45 * 30), int(0.58 * 30))
    ratio = quiet[vowel, JAW].max() / base[vowel, JAW].max()
    assert 0.7 < ratio < 0.95  # 10 dB under the speech median: less jaw, but at most -25 %


def test_frame_loudness_follows_level():
    sr, n = 16000, 30
    x = np.sin(np.arange(sr) * 2 * np.pi * 200 / sr) * np.linspace(0.01, 1, sr)
    db = pf.frame_loudness(x, n)
    assert db.shape == (n,) and np.all(np.diff(db[1:-1]) > 0)


def test_unknown_phone_is_neutral_not_fatal():
    face, _ = pf.perform([(0, 0.2, "pau"), (0.2, 0.4, "qx"), (0.4, 0.8, "pau")], 24)
    assert phones.unknown_phones["qx"] >= 1 and face[9, JAW] > 0.1


def test_phone_table_is_valid():
    for name, spec in ph.PHONES.items():
        assert set(spec.tongue) <= set(TONGUE_CHANNELS), name
        assert all(0 <= v <= 1 for v in [*spec.face.values(), *spec.tongue.values()]), name
    for p in phones.BILABIALS:
        f = ph.PHONES[p].face
        assert f["mouthClose"] == 1 and 0.05 <= f["jawOpen"] <= 0.15 and 0.3 <= f["mouthPressLeft"] <= 0.5
    assert phones.is_silence("pau") and phones.is_silence("h#") and not phones.is_silence("p")


def test_degrade_silver_lags_and_undershoots():
    face, _ = pf.perform(SEGS, N)
    silver = pf.degrade_silver(face, np.random.default_rng(1))
    assert silver.shape == face.shape and silver.max() <= 1 and silver.min() >= 0
    bilabial = [i for s, e, p in SEGS if p in phones.BILABIALS for i in _near(N, s, e)]
    assert metrics.lip_gap(silver[bilabial]).min() > metrics.lip_gap(face[bilabial]).min()  # closures undershoot
    assert np.argmax(silver[:, JAW]) > np.argmax(face[:, JAW])


# ------------------------------------------------------------------ corpus (needs festival)
needs_festival = pytest.mark.skipif(shutil.which("festival") is None, reason="festival not on PATH")


def test_sentences_are_deterministic():
    a = [corpus.make_sentence(np.random.default_rng(3)) for _ in range(2)]
    assert a[0] == a[1] and 4 <= len(a[0].split()) <= 12


def _check_corpus(root, index, engines=None):
    """Every utterance: frames match the wav, leading pause rests, gold bilabials seal, augment recorded."""
    utts = index["utterances"]
    assert len(utts) >= 3 and (root / "index.json").exists()
    assert json.loads((root / "index.json").read_text())["utterances"] == utts
    for u in utts:
        wav, npz = root / "utt" / f"{u['id']}.wav", root / "utt" / f"{u['id']}.npz"
        audio, sr = sf.read(wav)
        d = np.load(npz)
        n = math.ceil(len(audio) / sr * 30)
        assert sr == 16000 and d["face"].shape == (n, len(FACE_CHANNELS)) and u["n_frames"] == n
        assert d["tongue"].shape == (n, len(TONGUE_CHANNELS))
        assert str(d["quality"]) in ("gold", "silver") and str(d["speaker"]) == u["speaker"]
        assert engines is None or str(d["engine"]) in engines
        pf.Style(**json.loads(str(d["style"])))
        # the leading pause rests (silver carries the video solver's noise)
        assert d["phones"][0] == "pau" and np.abs(d["face"][0]).max() < (1e-2 if u["quality"] == "gold" else 0.1)
        assert np.all(np.diff(d["phones_start"]) > 0) and np.allclose(d["phones_start"][1:], d["phones_end"][:-1])
        assert d["phones_end"][-1] <= len(audio) / sr + 1e-6
        params = json.loads(str(d["augment"]))
        assert bool(params) == u["augmented"]
        if "noise" in params:
            assert ag.SNR_DB[0] <= params["noise"]["snr_db"] <= ag.SNR_DB[1]
        if str(d["quality"]) == "gold":
            for s, e, p in zip(d["phones_start"], d["phones_end"], d["phones"]):
                if p in phones.BILABIALS:
                    assert _sealed(d["face"], s, e), (u["id"], p, s)
    return utts


@needs_festival
def test_tiny_corpus(tmp_path):
    index = corpus.build(tmp_path, minutes=0.15, seed=0)
    utts = _check_corpus(tmp_path, index)
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "utt").iterdir()}
    again = corpus.build(tmp_path, minutes=0.15, seed=0)
    assert again["utterances"] == utts
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "utt").iterdir()} == mtimes


@needs_festival
def test_tiny_festival_corpus_has_the_hts_voice(tmp_path):
    index = corpus.build(tmp_path, minutes=0.15, seed=0, engines=("festival",))
    _check_corpus(tmp_path, index, engines={"festival"})
    voices = {index["speakers"][u["speaker"]]["voice"] for u in index["utterances"]}
    assert "cmu_us_slt_arctic_hts" in voices and not phones.unknown_phones.get("", 0)


# ------------------------------------------------------------------ augmentation
def _speechlike(sr=16000, seconds=2.0, seed=0):
    """Silence, then tone bursts with harmonics (onset at 0.5 s), then silence."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * sr)) / sr
    env = ((t > 0.5) & (t < 0.8)) | ((t > 1.0) & (t < 1.5))
    x = sum(np.sin(2 * np.pi * f * t) / k for k, f in enumerate((150, 300, 450, 900, 2500), 1))
    return (0.3 * x * env + rng.normal(0, 1e-4, len(t))).astype(np.float32)


def test_augment_keeps_length_changes_signal_and_is_deterministic():
    x = _speechlike()
    kinds = set()
    for seed in range(30):
        y, params = ag.augment(x, 16000, [seed, 2])
        assert y.shape == x.shape and y.dtype == np.float32 and np.isfinite(y).all()
        assert np.abs(y).max() <= ag.PEAK + 1e-6
        assert not np.allclose(y, x, atol=1e-3)
        assert "eq" in params or "noise" in params
        assert ag.GAIN_DB[0] <= params["gain_db"] <= ag.GAIN_DB[1]
        if "noise" in params:
            kinds.add(params["noise"]["kind"])
            assert ag.SNR_DB[0] <= params["noise"]["snr_db"] <= ag.SNR_DB[1]
        if "reverb" in params:
            assert ag.RT60_S[0] <= params["reverb"]["rt60_s"] <= ag.RT60_S[1]
        y2, params2 = ag.augment(x, 16000, [seed, 2])
        assert np.array_equal(y, y2) and params == params2
        json.dumps(params)
    assert len(kinds) >= 3


@pytest.mark.parametrize("kind", ag.NOISES)
def test_augment_noise_is_at_the_drawn_snr(kind):
    x = _speechlike()
    for snr in (15.0, 27.0, 40.0):
        y = ag.apply(x, 16000, {"noise": {"kind": kind, "snr_db": snr}}, np.random.default_rng(0))
        assert abs(ag.snr_db(x, y - x, 16000) - snr) < 0.1


def test_augment_keeps_timing():
    """Band-limiting and reverb don't move the speech: silence before the first onset stays quiet and
    the onset stays at 0.5 s."""
    x = _speechlike()
    params = {"bandlimit": {"rate": 8000, "bits": 8}, "reverb": {"rt60_s": 0.5, "wet_db": -2.0}}
    y = ag.apply(x, 16000, params, np.random.default_rng(0))
    e = espeak.frame_energy_db(y, 16000, 0.0025, 0.005)
    onset = np.argmax(e > e.max() - 20) * 0.0025
    assert abs(onset - 0.5) < 0.006 and e[: int(0.48 / 0.0025)].max() < e.max() - 40


# ------------------------------------------------------------------ espeak-ng
needs_espeak = pytest.mark.skipif(ctypes.util.find_library("espeak-ng") is None, reason="no libespeak-ng")


def test_espeak_phone_table():
    assert espeak.to_phones("tS") == ("ch",) and espeak.to_phones("dZ") == ("jh",)
    assert espeak.to_phones("pf", "de") == ("p", "f") and espeak.to_phones("ts", "de") == ("t", "s")
    assert espeak.to_phones("_:") == ("pau",) and espeak.to_phones("_!") == ("pau",)
    assert espeak.to_phones("T") == ("th",) and espeak.to_phones("D") == ("dh",) and espeak.to_phones("S") == ("sh",)
    assert espeak.to_phones("a", "en") == ("ae",) and espeak.to_phones("a", "de") == ("aa",)
    assert espeak.to_phones("E~", "fr") == ("eh",) and espeak.to_phones("i:") == ("iy",)
    assert espeak.to_phones("qq%") == (phones.NEUTRAL_PHONE,)
    for value in espeak.ESPEAK_PHONES.values():
        for p in (value if isinstance(value, tuple) else (value,)):
            assert p in ph.PHONES, p


@needs_espeak
@pytest.mark.parametrize("voice", ["en+m3", "en-us+f2", "de", "it+m5"])
def test_espeak_p_segment_contains_the_closure(voice):
    """espeak-ng marks /p/ at its burst; after the fix the quiet closure before the burst is inside the
    /p/ segment (its first 20 ms are quiet) and the phone before it ends where the closure starts."""
    eng = espeak.Espeak()
    text = {"en": "a happy puppy paid a cheap pipe", "de": "Puppe Lippe Suppe Papa",
            "it": "la pipa del papa, sapone"}[espeak.lang_of(voice)]
    audio, events = eng.synth(text, voice)
    job = corpus.Job("t-000000", corpus.Speaker("t", voice, 0, 0, 1, pf.Style(), True, "train", "espeak",
                                                 espeak.lang_of(voice)), text, False)
    audio16, segs = corpus.espeak_segments(job, audio, eng.sr, events)
    raw = espeak.segments_from_events(corpus.espeak_pad(job, audio, eng.sr, events)[1], len(audio16), 16000,
                                      espeak.lang_of(voice))  # as espeak-ng times them
    e = espeak.frame_energy_db(audio16, 16000, 0.0025, 0.005)
    quiet = np.percentile(e, 95) - 25
    checked = moved = 0
    for i, (s, end, p) in enumerate(segs):
        if p != "p" or segs[i - 1][2] == "pau":
            continue
        k = int(round(s / 0.0025))
        assert e[k: k + 8].max() < quiet, (voice, s)  # the first 20 ms of /p/: closure
        checked += 1
        raw_start = min((rs for rs, _, rp in raw if rp == "p" and 0 <= rs - s < 0.15), key=lambda r: r - s)
        moved += raw_start - s > 0.02
    assert checked >= 2 and moved >= checked - 1


@needs_espeak
def test_tiny_espeak_corpus(tmp_path):
    index = corpus.build(tmp_path, minutes=0.4, seed=0, engines=("espeak",))
    utts = _check_corpus(tmp_path, index, engines={"espeak"})
    langs = {index["speakers"][u["speaker"]]["lang"] for u in utts}
    assert {"en", "de", "es", "fr"} <= langs
    assert any(u["augmented"] for u in utts) and not all(u["augmented"] for u in utts)


def test_speakers_hold_out_a_neutral_speaker_per_engine():
    speakers = corpus.make_speakers(0)
    names = [s.name for s in speakers]
    assert len(set(names)) == len(names)
    for engine in corpus.ENGINES:
        mine = [s for s in speakers if s.engine == engine]
        assert any(s.split == "val" and s.neutral for s in mine)
        assert any(s.split == "train" and s.neutral for s in mine)
    slt = [s for s in speakers if s.voice == "cmu_us_slt_arctic_hts"]
    assert any(s.split == "val" and s.neutral for s in slt)
    assert not any("flite" in s.voice for s in speakers)
    with pytest.raises(ValueError):
        corpus.make_speakers(0, ("flite",))


# ------------------------------------------------------------------ speaker variety
def test_voice_warp_scales_spectrum_and_timings():
    t = np.arange(16000) / 16000
    tone = np.sin(2 * np.pi * 200 * t).astype(np.float32)
    segs = [(0.0, 0.5, "pau"), (0.5, 1.0, "aa")]
    out, moved = corpus.voice_warp(tone, segs, 1.1)
    assert abs(len(out) - 16000 / 1.1) <= 2
    peak_hz = np.argmax(np.abs(np.fft.rfft(out))) * 16000 / len(out)
    assert abs(peak_hz - 220) < 3
    assert np.allclose([t for s, e, _ in moved for t in (s, e)], [0.0, 0.5 / 1.1, 0.5 / 1.1, 1.0 / 1.1], atol=1e-4)
    assert moved[-1][1] <= len(out) / 16000
    assert corpus.voice_warp(tone, segs, 1.0) == (tone, segs)


def test_styled_speakers_change_style_every_line_neutral_ones_never():
    speakers = corpus.make_speakers(0)
    styled = next(s for s in speakers if not s.neutral)
    neutral = next(s for s in speakers if s.neutral)
    jobs = [corpus.Job(f"{styled.name}-{i:06d}", styled, "x", False) for i in range(4)]
    assert len({corpus.utterance_style(j) for j in jobs}) == 4
    assert corpus.utterance_style(jobs[0]) == corpus.utterance_style(jobs[0])  # deterministic
    assert corpus.utterance_style(corpus.Job("n-000001", neutral, "x", False)) == pf.Style.neutral()


def test_foreign_festival_phones_map_to_the_phone_set(tmp_path):
    phones.unknown_phones.clear()
    segs_file = tmp_path / "it.segs"
    segs_file.write_text("#\n0.10 100 #\n0.18 100 b\n0.30 100 a1\n0.42 100 ts\n0.50 100 O1\n0.60 100 ##\n",
                         encoding="latin-1")
    segs = corpus.read_segs(segs_file, "it")
    assert [p for _, _, p in segs] == ["pau", "b", "aa", "t", "s", "ao", "pau"]
    assert segs[3][1] == pytest.approx(0.36) and segs[4] == (pytest.approx(0.36), 0.42, "s")
    assert not phones.unknown_phones


def test_real_speech_lines_are_silver_with_whole_speakers_held_out(tmp_path, monkeypatch):
    from voice2face.core.corpus.real_clip import RealClip

    def fake_clips(cache, minutes, log=print):
        samples = (0.1 * _speechlike(seconds=1.6)).astype(np.float32)
        segs = [(0.0, 0.5, "pau"), (0.5, 0.6, "b"), (0.6, 0.8, "aa"), (0.8, 1.6, "pau")]
        return [RealClip(f"fake-{sp}-{i}", sp, "en", f"fake:{sp}{i}", samples, segs, "ba")
                for sp in ("ann", "bob", "cy", "dee", "eve", "fay", "gus") for i in range(2)]

    monkeypatch.setattr(corpus, "labeller", lambda source: type("L", (), {"labelled_clips": staticmethod(fake_clips)}))
    speakers, entries = corpus.add_real_speech(tmp_path, {"queen": 1.0}, 0, 0.5)
    assert len(entries) == 14 and all(e["quality"] == "silver" and not e["has_tongue"] for e in entries)
    split = {s.name: s.split for s in speakers}
    assert {e["split"] for e in entries if e["speaker"] == "queen_ann"} == {split["queen_ann"]}
    d = np.load(tmp_path / "utt" / "fake-ann-0.npz")
    assert str(d["quality"]) == "silver" and d["face"].shape[0] == 48
    again = corpus.add_real_speech(tmp_path, {"queen": 1.0}, 0, 0.5)[1]
    assert again == entries


def test_joined_lines_are_training_lines_back_to_back_resting_in_the_pause(tmp_path):
    from voice2face.core.corpus import joined
    index = corpus.build(tmp_path, minutes=0.6, seed=0, engines=("espeak",))
    lines = [dict(u, speaker="one", split="train") for u in index["utterances"] if u["duration_s"] < 3.5]
    lines.append(dict(lines[0], id="zz-held-out", split="val"))
    groups = joined.plan(lines, seed=0, share=1.0)
    assert groups and all(1 < len(g) <= 3 and "zz-held-out" not in [e["id"] for e in g] for g in groups)
    made = joined.add_joined(tmp_path, lines, seed=0, share=1.0)
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "utt").iterdir()}
    assert joined.add_joined(tmp_path, lines, seed=0, share=1.0) == made  # resumed: nothing rewritten
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "utt").iterdir()} == mtimes
    for u, group in zip(made, groups):
        assert u["joined"] == len(group) and u["duration_s"] <= joined.MAX_S + 1e-6
        x, _ = sf.read(tmp_path / "utt" / f"{u['id']}.wav", dtype="float32")
        first, _ = sf.read(tmp_path / "utt" / f"{group[0]['id']}.wav", dtype="float32")
        assert np.abs(x[:len(first)] - first).max() < 1e-4  # 16-bit PCM both
        with np.load(tmp_path / "utt" / f"{u['id']}.npz") as z:
            assert len(z["face"]) == u["n_frames"]
            end = len(first) / 16000
            gap = [(a, b) for a, b, p in zip(z["phones_start"], z["phones_end"], z["phones"]) if p == "pau" and a >= end - 1e-6][0]
            assert gap[1] - gap[0] >= joined.PAUSE_S[0] - 1e-6
            mid = int((gap[0] + gap[1]) / 2 * 30)
            assert np.abs(z["face"][mid]).max() < 0.05  # the face rests in the pause


def test_neutral_preset_lines_are_outside_the_langs_set():
    """The neutral preset is fit on held-out lines; those of a dev set would flatter its figures."""
    def entry(i, speaker, lang, quality="gold"):
        return {"id": f"{speaker}-{i:03d}", "speaker": speaker, "lang": lang, "quality": quality,
                "split": "train" if speaker.startswith("train") else "val"}
    utts = ([entry(i, "val_de", "de") for i in range(30)] + [entry(i, "val_en", "en") for i in range(10)]
            + [entry(i, "val_en", "en", "silver") for i in range(10, 15)] + [entry(i, "train_de", "de") for i in range(5)]
            + [entry(i, "styled_de", "de") for i in range(5)])
    index = {"utterances": utts, "split": {"val_neutral": ["val_de", "val_en"]}}
    langs = [e["id"] for e in corpus.langs_lines(index)]
    assert len(langs) == corpus.LANGS_PER_LANGUAGE + 10 and len(set(langs)) == len(langs)
    assert all(e["split"] == "val" and e["quality"] == "gold" for e in corpus.langs_lines(index))
    assert langs == [e["id"] for e in corpus.langs_lines(index)]  # drawn the same way every time
    preset = corpus.preset_lines(index)
    assert not preset & set(langs)
    assert preset == {e["id"] for e in utts if e["speaker"] in ("val_de", "val_en")} - set(langs)
    assert {e["id"] for e in utts if e["quality"] == "silver"} <= preset
