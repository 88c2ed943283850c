"""Phones -> coarticulated rig curves, and the festival corpus builder."""
import json
import math
import shutil

import numpy as np
import pytest
import soundfile as sf

from voice2face.core import corpus, performance as pf, phonemes as ph
from voice2face.core.channels import FACE_CHANNELS, TONGUE_CHANNELS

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
    return any(face[i, CLOSE] >= 0.9 and face[i, JAW] <= 0.2 for i in _near(len(face), start, end))


@pytest.mark.parametrize("style", STYLES)
def test_bilabials_seal_the_lips(style):
    loud = np.random.default_rng(0).normal(-20, 6, N)  # wild loudness must not break a seal
    face, _ = pf.perform(SEGS, N, style, loud)
    for s, e, p in SEGS:
        if p in ph.BILABIALS:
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
    assert ph.unknown_phones["qx"] >= 1 and face[9, JAW] > 0.1


def test_phone_table_is_valid():
    for name, spec in ph.PHONES.items():
        assert set(spec.tongue) <= set(TONGUE_CHANNELS), name
        assert all(0 <= v <= 1 for v in [*spec.face.values(), *spec.tongue.values()]), name
    for p in ph.BILABIALS:
        f = ph.PHONES[p].face
        assert f["mouthClose"] == 1 and 0.05 <= f["jawOpen"] <= 0.15 and 0.3 <= f["mouthPressLeft"] <= 0.5
    assert ph.is_silence("pau") and ph.is_silence("h#") and not ph.is_silence("p")


def test_degrade_silver_lags_and_undershoots():
    face, _ = pf.perform(SEGS, N)
    silver = pf.degrade_silver(face, np.random.default_rng(1))
    assert silver.shape == face.shape and silver.max() <= 1 and silver.min() >= 0
    assert silver[:, CLOSE].max() < 0.9
    assert np.argmax(silver[:, JAW]) > np.argmax(face[:, JAW])


# ------------------------------------------------------------------ corpus (needs festival)
needs_festival = pytest.mark.skipif(shutil.which("festival") is None, reason="festival not on PATH")


def test_sentences_are_deterministic():
    a = [corpus.make_sentence(np.random.default_rng(3)) for _ in range(2)]
    assert a[0] == a[1] and 4 <= len(a[0].split()) <= 12


@needs_festival
def test_tiny_corpus(tmp_path):
    index = corpus.build(tmp_path, minutes=0.15, seed=0)
    utts = index["utterances"]
    assert len(utts) >= 3 and (tmp_path / "index.json").exists()
    assert json.loads((tmp_path / "index.json").read_text())["utterances"] == utts
    for u in utts:
        wav, npz = tmp_path / "utt" / f"{u['id']}.wav", tmp_path / "utt" / f"{u['id']}.npz"
        audio, sr = sf.read(wav)
        d = np.load(npz)
        n = math.ceil(len(audio) / sr * 30)
        assert sr == 16000 and d["face"].shape == (n, len(FACE_CHANNELS)) and u["n_frames"] == n
        assert d["tongue"].shape == (n, len(TONGUE_CHANNELS))
        assert str(d["quality"]) in ("gold", "silver") and str(d["speaker"]) == u["speaker"]
        pf.Style(**json.loads(str(d["style"])))
        assert d["phones"][0] == "pau" and np.abs(d["face"][0]).max() < 1e-2  # leading pause rests
        if str(d["quality"]) == "gold":
            for s, e, p in zip(d["phones_start"], d["phones_end"], d["phones"]):
                if p in ph.BILABIALS:
                    assert _sealed(d["face"], s, e), (u["id"], p, s)
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "utt").iterdir()}
    again = corpus.build(tmp_path, minutes=0.15, seed=0)
    assert again["utterances"] == utts
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "utt").iterdir()} == mtimes
