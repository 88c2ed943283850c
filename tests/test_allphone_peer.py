"""bench/allphone_peer.py: recognized P, B and M become the animation frames inside them, scored as closures."""
import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from voice2face.core import metrics

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
peer = importlib.import_module("allphone_peer")
eval_sets = importlib.import_module("eval_sets")


def test_frames_inside_a_recognized_bilabial_are_marked():
    # pocketsphinx frames are 10 ms: P spans 0.10-0.20 s, i.e. 30 fps frames 3, 4 and 5 (frame 6 is at 0.2 s)
    recognized = [("SIL", 0, 9), ("P", 10, 19), ("AA", 20, 39), ("M", 40, 45), ("T", 46, 60)]
    marked = peer.bilabial_frames(recognized, 20)
    assert np.flatnonzero(marked).tolist() == [3, 4, 5, 12, 13]


def test_recognition_matching_the_labels_scores_a_perfect_closure_row():
    phones = [(0.0, 0.1, "pau"), (0.1, 0.2, "p"), (0.2, 0.4, "aa"), (0.4, 0.5, "m"), (0.5, 0.7, "t")]
    recognized = [("SIL", 0, 9), ("P", 10, 19), ("AA", 20, 39), ("M", 40, 49), ("T", 50, 69)]
    closed = peer.bilabial_frames(recognized, 21)
    sc = metrics.closure_scores(np.where(closed, 0.0, 1.0), phones)
    assert (sc.tp, sc.fp, sc.fn, sc.n_hits, sc.n_events) == (6, 0, 0, 2, 2)
    wrong = peer.bilabial_frames([("T", 10, 19), ("M", 20, 29)], 21)  # the /p/ heard as T, an M inside the vowel
    sc = metrics.closure_scores(np.where(wrong, 0.0, 1.0), phones)
    assert sc.tp == 0 and sc.fp == 3 and sc.n_hits == 0


@pytest.mark.skipif(not (eval_sets.PS_DATA / "goforward.raw").is_file(), reason="pocketsphinx-testdata missing")
def test_a_clip_is_recognized_the_same_whatever_was_decoded_before():
    decoder = peer.allphone_decoder(2.0)
    clip = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    first = peer.recognize(decoder, clip)
    peer.recognize(decoder, eval_sets.read_clip(eval_sets.PS_DATA / "something.raw"))
    assert peer.recognize(decoder, clip) == first
    assert first[0][0] == "SIL" and any(p != "SIL" for p, _, _ in first)
