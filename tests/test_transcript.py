"""core/transcript: a line's text becomes dictionary words (digits spelled out), or a refusal that says why."""
from pathlib import Path

import numpy as np
import pytest
from voice2face.bench import eval_sets
from voice2face.core.runtime import transcript


@pytest.mark.parametrize("n, words", [(0, "zero"), (7, "seven"), (13, "thirteen"), (40, "forty"), (45, "forty five"),
                                      (100, "one hundred"), (245, "two hundred forty five"),
                                      (1500, "one thousand five hundred"), (2_000_019, "two million nineteen")])
def test_numbers_are_spelled_as_read(n, words):
    assert transcript.spell_number(n) == words


def test_transcript_words_are_the_dictionarys_and_unknown_ones_are_named():
    assert transcript.transcript_words("Go forward, TEN meters\u2014well-known!") == [
        "go", "forward", "ten", "meters", "well", "known"]
    assert transcript.transcript_words("'Don\u2019t map it.'") == ["don't", "map", "it"]
    assert transcript.transcript_words("Pay 1,500 coins, or 2.5 maps") == [
        "pay", "one", "thousand", "five", "hundred", "coins", "or", "two", "point", "five", "maps"]
    with pytest.raises(transcript.TranscriptError, match="qwzx, zorblax"):
        transcript.transcript_words("Zorblax has 10 maps of Qwzx")
    with pytest.raises(transcript.TranscriptError, match="no words"):
        transcript.transcript_words(" ?! ")


@pytest.mark.skipif(not (eval_sets.PS_DATA / "goforward.raw").is_file(), reason="pocketsphinx-testdata missing")
def test_a_transcript_that_cannot_be_used_is_refused_with_the_reason(monkeypatch):
    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    phones = transcript.align_transcript(samples, "go forward ten meters")
    assert [p for _, _, p in phones if p != "pau"][:4] == ["g", "ow", "f", "ao"]

    def cannot_align(*args):
        raise RuntimeError("no path")
    monkeypatch.setattr(transcript, "align_pocketsphinx", cannot_align)
    with pytest.raises(transcript.TranscriptError, match="this line's text"):
        transcript.align_transcript(samples, "go forward ten meters")
    monkeypatch.setattr(transcript, "MAX_SECONDS", 1.0)
    with pytest.raises(transcript.TranscriptError, match="split it into lines"):
        transcript.align_transcript(np.zeros(32000, np.float32), "go forward ten meters")


FAST_LINE = Path(__file__).parent / "data" / "fast_line.wav"  # a fast espeak-ng line of the corpus (2.75 s)


def test_a_fast_line_the_default_beams_lose_is_still_aligned(monkeypatch):
    from voice2face.core.runtime import aligner as pocketsphinx_align
    from voice2face.core.runtime import audio

    samples = audio.load_audio(FAST_LINE)
    text = "A tiny doctor moved every quiet beach."
    phones = transcript.align_transcript(samples, text)
    spoken = [p for _, _, p in phones if p != "pau"]
    assert spoken[:3] == ["ah", "t", "ay"] and spoken[-3:] == ["b", "iy", "ch"]
    assert 2.0 < next(s for s, _, p in phones if p == "b") < 2.75  # the b of "beach", near the end
    monkeypatch.setattr(pocketsphinx_align, "WIDE_BEAMS", {})  # the default beams alone
    with pytest.raises(transcript.TranscriptError, match="could not be aligned"):
        transcript.align_transcript(samples, text)
