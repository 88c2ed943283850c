"""Flight of the Amazon Queen's voice acting as silver-tier speech: the data file, decoding, labelling, cache."""
import importlib.util
import json

import numpy as np
import pytest
from voice2face.core.corpus import acted_english as queen

pytestmark = pytest.mark.skipif(not queen.QUEEN_1C.is_file(),
                                reason=f"{queen.QUEEN_1C} missing (apt-get install flight-of-the-amazon-queen)")
needs_pocketsphinx = pytest.mark.skipif(importlib.util.find_spec("pocketsphinx") is None,
                                        reason="pocketsphinx not installed")


def test_table_lists_the_sounds_back_to_back():
    entries = queen.read_table()
    sb = [e for e in entries if e.name.endswith(".SB")]
    assert 6700 <= len(sb) <= 6800
    table_end = 15 + 21 * len(entries)
    ordered = sorted(entries, key=lambda e: e.offset)
    assert ordered[0].offset == table_end
    assert all(a.offset + a.size == b.offset for a, b in zip(ordered, ordered[1:]))
    assert ordered[-1].offset + ordered[-1].size == queen.QUEEN_1C.stat().st_size


def test_a_line_decodes_to_16khz_speech():
    entry = next(e for e in queen.read_table() if e.name == "020001P2.SB")
    data = queen.read_entry(queen.QUEEN_1C, entry)
    assert data[0] == 0xFF and data[1] & 0xE0 == 0xE0  # an MP3 frame from the first byte
    samples = queen.decode_sb(data)
    assert samples.dtype == np.float32 and samples.ndim == 1
    assert 3.3 < len(samples) / queen.SR < 3.7  # 38,774 samples at 11,025 Hz
    assert np.abs(samples).max() > 0.1


def test_speakers_come_from_the_names_and_talk_files():
    who = queen.speakers()
    assert who["020001P2.SB"] == "queen-and"  # talk key 2 is AND1.DOG (Anderson)
    assert who["020006J1.SB"] == "queen-joe"
    assert who["JOE00841.SB"] == "queen-joe"
    assert not any(n.startswith("C") for n in who)  # cutaways: speaker not in the name
    assert len(set(who.values())) >= 25


def test_subtitles_cover_the_dialogue_and_joe_lines():
    sub = queen.subtitles()
    dialogue = [n for n in sub if queen._DIALOGUE.fullmatch(n)]
    assert len(dialogue) > 3000 and all(sub[n] for n in dialogue)
    assert sum(n.startswith("JOE") for n in sub) > 500
    assert set(sub) <= set(queen.speakers())  # only lines that exist, all with a known speaker
    # AND1.DOG's sentence 1 in parts, the second voiced as 020001P2 (checked below by aligning it);
    # an opening line, a later greeting; a Joe response
    assert sub["020001P2.SB"] == "You couldn't pilot your way out of a paper bag."
    assert sub["03SSSSJ2.SB"] == "Hi, I'm Joe King."
    assert sub["03XXXXP2.SB"] == "Oop oop!"
    assert sub["JOE00011.SB"] == "It doesn't seem to open"


def test_subtitles_become_dictionary_words():
    assert queen.dictionary_words("You couldn't pilot your way out of a paper bag.") == (
        ["you", "couldn't", "pilot", "your", "way", "out", "of", "a", "paper", "bag"], None)
    assert queen.dictionary_words("Hello Mary-Lou, 'cause...")[0] == ["hello", "mary", "lou", "'cause"]
    assert queen.dictionary_words("Bad news Bob. Floda's run by a mad scientist")[1] == "word not in the dictionary"
    assert queen.dictionary_words("Room 24, please")[1] == "number in the subtitle"
    assert queen.dictionary_words("<gulp>")[1] == "bracketed sound in the subtitle"


def test_a_damaged_talk_file_is_skipped(caplog):
    entries = queen.read_table()
    dog = next(e for e in entries if e.name == "AND1.DOG")
    broken = [queen.Entry(e.name, e.offset, 40) if e is dog else e for e in entries]
    sub = queen.subtitles(entries=broken)
    assert "020001P2.SB" not in sub and "03SSSSJ2.SB" in sub
    assert "1 damaged" in caplog.text


@needs_pocketsphinx
def test_a_known_line_aligns_with_its_subtitle_and_not_another():
    entry = next(e for e in queen.read_table() if e.name == "020001P2.SB")
    samples = queen.decode_sb(queen.read_entry(queen.QUEEN_1C, entry))

    def pause_share(text):
        phones, _ = queen.align_pocketsphinx(samples, text)
        return sum(e - s for s, e, p in phones if p == "pau") / (len(samples) / queen.SR)

    words, _ = queen.dictionary_words(queen.subtitles()["020001P2.SB"])
    assert pause_share(" ".join(words)) < 0.3
    assert pause_share("hello again joe") > 0.5  # a wrong transcript leaves the speech to pauses


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    cache = tmp_path_factory.mktemp("queen-labels")
    return cache, queen.labelled_clips(cache, minutes=0.01, log=lambda _: None)


@needs_pocketsphinx
def test_a_labelled_clip_is_its_subtitle_covered_by_phones(labelled):
    cache, clips = labelled
    assert len(clips) == 1
    clip = clips[0]
    dur = len(clip.samples) / queen.SR
    assert queen.MIN_S <= dur <= queen.MAX_S and clip.lang == "en"
    name = clip.source.removeprefix("queen:")
    assert clip.text == queen.subtitles()[name]
    segs = clip.segments
    assert segs[0][0] == 0.0 and abs(segs[-1][1] - dur) < 1e-6
    assert all(abs(a[1] - b[0]) < 1e-6 and a[0] < a[1] for a, b in zip(segs, segs[1:]))
    speech = [(s, e) for s, e, p in segs if p != "pau"]
    assert sum(e - s for s, e in speech) > 0.5 * dur  # the words fill the line, not pauses
    assert all(e - s < 1.0 for s, e in speech)
    doc = json.loads((cache / f"{name}.json").read_text())
    assert [w for _, _, w in doc["words"] if w != "<sil>"] == queen.dictionary_words(clip.text)[0]


@needs_pocketsphinx
def test_the_cache_spares_a_second_alignment(labelled, monkeypatch):
    cache, clips = labelled

    def no_aligning(*_args, **_kwargs):
        raise AssertionError("pocketsphinx ran although the label was cached")

    monkeypatch.setattr(queen, "align_pocketsphinx", no_aligning)
    again = queen.labelled_clips(cache, minutes=0.01, log=lambda _: None)
    assert [(c.uid, c.segments, c.text) for c in again] == [(c.uid, c.segments, c.text) for c in clips]


@needs_pocketsphinx
def test_keep_picks_the_speakers_before_anything_is_decoded(tmp_path):
    logged = []
    clips = queen.labelled_clips(tmp_path, minutes=0.05, log=logged.append, keep=lambda s: s == "queen-sec")
    assert clips and {c.speaker for c in clips} == {"queen-sec"}
    assert queen.labelled_clips(tmp_path, minutes=0.05, log=logged.append, keep=lambda _: False) == []
    assert "in 0 clips from 0 speakers; skipped 0: none" in logged[-2]  # the others are not counted as skipped
