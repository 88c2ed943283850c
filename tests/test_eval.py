"""The evaluation's plumbing: closure scoring, the TTS ground truth, the pocketsphinx alignment."""
import importlib
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from voice2face.bench import eval_sets
from voice2face.core.corpus import acted_english as queen
from voice2face.core.corpus import build as corpus
from voice2face.core.head import channels
from voice2face.core.runtime.phones import BILABIALS
from voice2face.core.training import metrics

FPS = channels.FPS
needs_pocketsphinx = pytest.mark.skipif(importlib.util.find_spec("pocketsphinx") is None,
                                        reason="pocketsphinx not installed")
OPEN, CLOSED = 0.01, 0.0  # lip gaps in metres


def _phones():
    """pau, a vowel, /m/ 0.2-0.4 s (frames 6-11), a vowel, a 25 ms /b/ between frames 18 and 19, pau."""
    return [(0.0, 0.1, "pau"), (0.1, 0.2, "aa"), (0.2, 0.4, "m"), (0.4, 0.605, "aa"),
            (0.605, 0.63, "b"), (0.63, 0.8, "iy"), (0.8, 1.0, "pau")]


def _gap_from_labels(phones, n, closed_in):
    _, positive = metrics.frame_labels(phones, n)
    return np.where(positive if closed_in else np.zeros(n, bool), CLOSED, OPEN)


def test_perfect_closure_track_scores_one():
    phones, n = _phones(), 30
    gap = _gap_from_labels(phones, n, True)
    sc = metrics.closure_scores(gap, phones)
    assert (sc.precision, sc.recall, sc.f1) == (1.0, 1.0, 1.0)
    assert sc.n_events == 2
    # the short /b/ holds no frame time (none of k/30 lies in [0.605, 0.63)): the frame nearest its
    # centre (19, inside the /iy/) stands in for the event, but it is no positive frame
    assert sc.event_recall == 0.5
    gap[round(0.6175 * FPS)] = CLOSED
    sc = metrics.closure_scores(gap, phones)
    assert sc.event_recall == 1.0 and sc.n_hits == 2
    assert sc.precision < 1.0 and sc.fp == 1  # that frame lies in the /iy/: a false positive
    assert (sc.tp, sc.fn) == (6, 0)


def test_always_open_scores_zero_and_always_closed_has_low_precision():
    phones, n = _phones(), 30
    sc = metrics.closure_scores(np.full(n, OPEN), phones)
    assert (sc.precision, sc.recall, sc.f1, sc.event_recall) == (0.0, 0.0, 0.0, 0.0)
    sc = metrics.closure_scores(np.full(n, CLOSED), phones)
    speech, positive = metrics.frame_labels(phones, n)
    assert sc.recall == 1.0 and sc.event_recall == 1.0
    assert sc.precision == pytest.approx(positive.sum() / speech.sum())
    assert sc.fp == speech.sum() - positive.sum()  # silence frames are never counted


def test_event_recall_counts_each_short_segment():
    # five 40 ms bilabials, each with its own vowel; close only inside the 1st, 3rd and 5th
    phones, t = [(0.0, 0.2, "pau")], 0.2
    for p in "pbmpb":
        phones += [(t, t + 0.04, p), (t + 0.04, t + 0.2, "ah")]
        t += 0.2
    phones.append((t, t + 0.2, "pau"))
    n = int(np.ceil((t + 0.2) * FPS))
    gap = np.full(n, OPEN)
    times = np.arange(n) / FPS
    for k in (0, 2, 4):
        s, e, _ = phones[1 + 2 * k]
        gap[(times >= s) & (times < e)] = CLOSED
    sc = metrics.closure_scores(gap, phones)
    assert sc.n_events == 5
    assert sc.event_recall == pytest.approx(3 / 5)


def test_event_frames_match_frame_labels_at_float_boundaries():
    # 0.1 * 30 = 3.0000000000000004: the segment [0.1, 0.2) holds frames 3, 4, 5 (t = 0.1 is frame 3)
    phones = [(0.0, 0.1, "aa"), (0.1, 0.2, "p"), (0.2, 0.4, "aa")]
    gap = np.full(12, OPEN)
    gap[3] = CLOSED
    sc = metrics.closure_scores(gap, phones)
    assert sc.event_recall == 1.0 and sc.tp == 1


def test_psdur_parsing():
    segs = eval_sets.parse_psdur("pau:0.193 b:0.224 aa:0.435 pau:0.5 \n")
    assert segs == [(0.0, 0.193, "pau"), (0.193, 0.224, "b"), (0.224, 0.435, "aa"), (0.435, 0.5, "pau")]


@pytest.mark.skipif(not shutil.which("flite"), reason="flite not installed")
def test_ground_truth_of_a_flite_sentence_closes_the_lips():
    with tempfile.TemporaryDirectory() as tmp:
        samples, phones = eval_sets.synthesize_line("Bob made a map, but maybe Pam moved it. | Please pass the plums.",
                                                    "slt", Path(tmp), seed=0)
    item = eval_sets.EvalItem("t", samples, phones, "tts", "flite-slt")
    assert abs(phones[-1][1] - item.duration_s) < 1e-6
    assert all(abs(a[1] - b[0]) < 1e-9 for a, b in zip(phones, phones[1:]))  # contiguous
    assert sum(p in "pbm" for _, _, p in phones) >= 10
    face, _ = eval_sets.ground_truth(item)
    assert face.shape == (item.n_frames, len(channels.FACE_CHANNELS))
    sc = metrics.closure_scores(metrics.lip_gap(face), phones)
    assert sc.event_recall == 1.0, sc
    assert sc.f1 >= 0.9, sc
    assert metrics.rest_share(face, phones) >= 0.9  # the 0.7 s pause between the parts rests


@needs_pocketsphinx
@pytest.mark.skipif(not (eval_sets.PS_DATA / "goforward.raw").is_file(), reason="pocketsphinx-testdata missing")
def test_pocketsphinx_alignment_of_goforward():
    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    phones, words = eval_sets.align_pocketsphinx(samples, "go forward ten meters")
    spoken = [(s, e, w) for s, e, w in words if w != "<sil>"]
    assert [w for _, _, w in spoken] == ["go", "forward", "ten", "meters"]
    dur = len(samples) / 16000
    assert all(0 <= s < e <= dur + 1e-6 for s, e, _ in spoken)
    assert all(a[1] <= b[0] + 1e-6 for a, b in zip(spoken, spoken[1:]))  # in order, no overlap
    assert 0.2 < spoken[0][0] < 0.8 and 1.6 < spoken[-1][1] < 2.6  # speech sits inside 2.8 s of audio
    assert all(0.1 < e - s < 0.8 for s, e, _ in spoken)
    # phones cover the clip without gaps, in project names, with the /m/ of "meters" at its start
    assert phones[0][0] == 0.0 and abs(phones[-1][1] - dur) < 1e-6
    assert all(abs(a[1] - b[0]) < 1e-6 for a, b in zip(phones, phones[1:]))
    assert [p for _, _, p in phones if p != "pau"] == "g ow f ao r w er d t eh n m iy t er z".split()
    m = next(s for s, _, p in phones if p == "m")
    assert abs(m - spoken[-1][0]) < 1e-6
    # the pauses are quiet (away from their edges: the final /z/ rings on ~0.1 s past the aligner's
    # end of "meters") and the words are not
    energy = lambda s, e: float(np.mean(samples[int(s * 16000):int(e * 16000)] ** 2))
    sil = [energy(s + 0.15, e - 0.1) for s, e, p in phones if p == "pau" and e - s > 0.3]
    assert len(sil) >= 2
    speech = energy(spoken[0][0], spoken[-1][1])
    assert max(sil) < 0.05 * speech  # >13 dB below the words


@needs_pocketsphinx
@pytest.mark.skipif(not queen.QUEEN_1C.is_file(),
                    reason=f"{queen.QUEEN_1C} missing (apt-get install flight-of-the-amazon-queen)")
def test_queen_set_is_the_held_out_characters_covered_by_phones():
    items = eval_sets.load("queen")  # cached under data/eval; building it first aligns ~14 min of audio
    characters = set(queen.speakers().values())
    held = {s for s in characters if corpus.real_speaker_held_out("queen", s, eval_sets.QUEEN_SEED)}
    assert held and held < characters
    assert {it.speaker for it in items} == held  # every held-out character, no trained-on one
    assert all(it.set == "queen" and it.timing == "aligned" and not it.words for it in items)
    for it in items:
        assert it.samples.dtype == np.float32 and it.samples.ndim == 1
        assert it.phones[0][0] == 0.0 and abs(it.phones[-1][1] - it.duration_s) < 1e-6, it.id
        assert all(abs(a[1] - b[0]) < 1e-6 and a[0] < a[1] for a, b in zip(it.phones, it.phones[1:])), it.id
        assert any(p != "pau" for _, _, p in it.phones), it.id
    assert sum(p in BILABIALS for it in items for _, _, p in it.phones) > len(items)
    # the cached audio is the game's line as every sound is read (16 kHz), its text the subtitle
    first = items[0]
    name = first.id.removeprefix("queen-").upper() + ".SB"
    entry = next(e for e in queen.read_table() if e.name == name)
    assert np.array_equal(first.samples, queen.decode_sb(queen.read_entry(queen.QUEEN_1C, entry)))
    assert first.text == queen.subtitles()[name]


def test_joined_lines_keep_each_clips_phones_at_its_place_in_the_line():
    from voice2face.bench.eval_lipsync import joined
    clips = [eval_sets.EvalItem(f"c{i}", np.full(16000 * (i + 1), i, np.float32), [(0.0, 0.5, "pau"), (0.5, 0.7, "m")],
                                "tts", "kal" if i < 3 else "slt", f"line {i}") for i in range(4)]
    lines = joined(clips, 2.5)
    assert [(it.id, it.speaker, it.duration_s) for it in lines] == [("c0+1", "kal", 3.0), ("c2+0", "kal", 3.0),
                                                                    ("c3+0", "slt", 4.0)]
    first = lines[0]
    assert first.phones == [(0.0, 0.5, "pau"), (0.5, 0.7, "m"), (1.0, 1.5, "pau"), (1.5, 1.7, "m")]
    assert first.samples[16000] == 1 and first.text == "line 0 line 1"


def test_voices_settings_are_new_variants_of_the_languages_voice():
    from voice2face.core.corpus import espeak
    taken = set(espeak.VARIANTS[:45])
    settings = eval_sets.voice_settings("de", "de", taken)
    assert settings == eval_sets.voice_settings("de", "de", taken)  # the same set on every build
    variants = [s.voice.removeprefix("de+") for s in settings]
    assert len(set(variants)) == len(settings) == eval_sets.VOICES_PER_LANGUAGE
    assert not set(variants) & taken and set(variants) <= set(espeak.VARIANTS)
    assert all(s.engine == "espeak" and s.lang == "de" and s.split == "val" and s.neutral for s in settings)
    other = eval_sets.voice_settings("eo", "eo", taken)  # drawn per language
    assert [(s.pitch, s.rate, s.prange) for s in other] != [(s.pitch, s.rate, s.prange) for s in settings]


def test_rates_settings_keep_the_speakers_voice_and_change_only_its_rate():
    entry = dict(voice="de+anika", lang="de", rate=214, pitch=68, prange=87, engine="espeak", split="val")
    settings = eval_sets.rate_settings(entry)
    assert [s.rate for s in settings] == list(eval_sets.RATES)
    assert {(s.voice, s.lang, s.pitch, s.prange, s.engine, s.split) for s in settings} == {("de+anika", "de", 68, 87,
                                                                                            "espeak", "val")}
    assert len({s.name for s in settings}) == len(settings)
