"""core/lip_seal: recognized P, B and M become the frames inside them, and those frames' lips meet."""
import sys

import numpy as np
import pytest
from voice2face.bench import eval_sets
from voice2face.core.head.channels import FACE_CHANNELS
from voice2face.core.runtime import lip_seals as lip_seal
from voice2face.core.runtime import whisper_words as english_words
from voice2face.core.runtime.transcript import align_transcript
from voice2face.core.training import metrics

needs_goforward = pytest.mark.skipif(not (eval_sets.PS_DATA / "goforward.raw").is_file(),
                                     reason="pocketsphinx-testdata missing")


def test_frames_inside_a_recognized_bilabial_are_marked():
    # pocketsphinx frames are 10 ms: P spans 0.10-0.20 s, i.e. 30 fps frames 3, 4 and 5 (frame 6 is at 0.2 s)
    recognized = [("SIL", 0, 9), ("P", 10, 19), ("AA", 20, 39), ("M", 40, 45), ("T", 46, 60)]
    marked = lip_seal.bilabial_frames(recognized, 20)
    assert np.flatnonzero(marked).tolist() == [3, 4, 5, 12, 13]


def test_recognition_matching_the_labels_scores_a_perfect_closure_row():
    phones = [(0.0, 0.1, "pau"), (0.1, 0.2, "p"), (0.2, 0.4, "aa"), (0.4, 0.5, "m"), (0.5, 0.7, "t")]
    recognized = [("SIL", 0, 9), ("P", 10, 19), ("AA", 20, 39), ("M", 40, 49), ("T", 50, 69)]
    closed = lip_seal.bilabial_frames(recognized, 21)
    sc = metrics.closure_scores(np.where(closed, 0.0, 1.0), phones)
    assert (sc.tp, sc.fp, sc.fn, sc.n_hits, sc.n_events) == (6, 0, 0, 2, 2)
    wrong = lip_seal.bilabial_frames([("T", 10, 19), ("M", 20, 29)], 21)  # the /p/ heard as T, an M inside the vowel
    sc = metrics.closure_scores(np.where(wrong, 0.0, 1.0), phones)
    assert sc.tp == 0 and sc.fp == 3 and sc.n_hits == 0


def test_sealed_frames_close_the_lips_and_leave_the_rest():
    face = np.zeros((6, len(FACE_CHANNELS)), np.float32)  # an open jaw, a smile, the mouth a little wide
    face[:, FACE_CHANNELS.index("jawOpen")] = [0.2, 0.3, 0.4, 0.25, 0.3, 0.2]
    face[:, FACE_CHANNELS.index("mouthSmileLeft")] = face[:, FACE_CHANNELS.index("mouthSmileRight")] = 0.3
    face[:, FACE_CHANNELS.index("mouthStretchLeft")] = 0.1
    face[:, FACE_CHANNELS.index("mouthLowerDownLeft")] = 0.4  # a lowered lower lip: open whatever mouthClose does
    weights = np.array([0, 0.5, 1, 1, 0.5, 0], np.float32)
    out = lip_seal.seal_lips(face, weights)
    gap, before = metrics.lip_gap(out), metrics.lip_gap(face)
    assert (gap[2:4] < metrics.CLOSED_GAP_M).all() and (before[2:4] > 2 * metrics.CLOSED_GAP_M).all()
    assert (gap[[1, 4]] < before[[1, 4]]).all() and (gap[[1, 4]] > gap[2:4].max()).all()  # half a seal beside
    assert np.array_equal(out[[0, 5]], face[[0, 5]])
    lower = FACE_CHANNELS.index("mouthLowerDownLeft")
    assert np.allclose(out[:, lower], face[:, lower] * (1 - weights))
    closing = [FACE_CHANNELS.index(c) for c in ("jawOpen", "mouthClose", "mouthPressLeft", "mouthPressRight")]
    others = [i for i in range(len(FACE_CHANNELS)) if i not in closing and i not in lip_seal.PARTING]
    assert np.array_equal(out[:, others], face[:, others])  # smile, stretch: the cVAE's


@pytest.mark.parametrize("jaw", [0.0, 0.05, 0.1, 0.5, 0.8])
def test_a_seal_closes_the_lips_whatever_the_jaw(jaw):
    # most /p b m/ come with a nearly shut jaw, where mouthClose alone left the lips their rest gap apart
    face = np.zeros((1, len(FACE_CHANNELS)), np.float32)
    face[0, FACE_CHANNELS.index("jawOpen")] = jaw
    assert metrics.lip_gap(lip_seal.seal_lips(face, np.ones(1, np.float32)))[0] < 0.5 * metrics.CLOSED_GAP_M


@needs_goforward
def test_a_clip_is_recognized_the_same_whatever_was_decoded_before():
    clip = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    first = lip_seal.recognize(clip)
    lip_seal.recognize(eval_sets.read_clip(eval_sets.PS_DATA / "something.raw"))
    assert lip_seal.recognize(clip) == first
    assert first[0][0] == "SIL" and any(p != "SIL" for p, _, _ in first)


@needs_goforward
def test_long_audio_is_recognized_in_pieces_on_one_timeline(monkeypatch):
    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    head = lip_seal.recognize(samples[:16000])
    monkeypatch.setattr(lip_seal, "PIECE_S", 1.0)
    segs = lip_seal.recognize(samples)
    assert segs[:len(head)] == head
    assert all(a[2] < b[1] for a, b in zip(segs, segs[1:]))  # in order across the piece boundaries
    assert segs[-1][2] >= 270


@needs_goforward
def test_generation_seals_the_recognized_frames_even_after_a_style_correction(tiny_model):
    from voice2face.core.runtime.inference import generate
    from voice2face.core.runtime.style import RigCorrection
    from voice2face.weights_io.presets import StyleChoice

    samples = eval_sets.read_clip(eval_sets.PS_DATA / "something.raw")  # "do something": an M the recognizer hears
    curves = generate(tiny_model, samples, lip_seals="english_words")
    assert np.array_equal(curves.seal, lip_seal.seal_weights(samples, len(curves.face), "english_words"))
    sealed = curves.seal == 1
    assert sealed.any() and (metrics.lip_gap(curves.face)[sealed] < metrics.CLOSED_GAP_M).all()
    n = len(FACE_CHANNELS)
    shut_off = RigCorrection(np.where(np.arange(n) == FACE_CHANNELS.index("mouthClose"), 0.0, 1.0), np.zeros(n))
    styled = StyleChoice(np.zeros(4, np.float32), 1.0, "test", shut_off).face_output(curves)
    assert (metrics.lip_gap(styled)[sealed] < metrics.CLOSED_GAP_M).all()
    assert (styled[~(curves.seal > 0), FACE_CHANNELS.index("mouthClose")] == 0).all()  # the correction did apply


@needs_goforward
def test_the_english_word_recognizer_seals_the_m_of_meters_and_opens_the_other_words():
    # "go forward ten meters": the phone search hears no M here; Whisper hears the words (the ten in
    # words, as said), and aligned they put the M where the transcript's forced alignment does (1.53-1.59 s)
    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    assert english_words.heard_words(samples) == ["go", "forward", "ten", "meters"]
    bilabials = [(first, last) for p, first, last in lip_seal.recognize_words(samples) if p in lip_seal.BILABIAL_PHONES]
    assert len(bilabials) == 1 and abs(bilabials[0][0] - 153) <= 2 and abs(bilabials[0][1] - 158) <= 2
    weights = lip_seal.seal_weights(samples, 90, "english_words")
    assert np.flatnonzero(weights == 1).tolist() == [46, 47]  # 30 fps frames at 1.533 and 1.567 s
    assert np.array_equal(weights, lip_seal.seal_weights(samples, 90, transcript="go forward ten meters"))


@needs_goforward
def test_long_audio_is_heard_in_pieces_on_one_timeline(monkeypatch):
    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")  # 2.8 s
    monkeypatch.setattr(lip_seal, "PIECE_S", 1.5)
    segs = lip_seal.recognize_words(samples)
    assert all(a[2] <= b[1] for a, b in zip(segs, segs[1:]))  # in order across the piece boundary
    assert segs[0][1] < 150 <= segs[-1][1] and segs[-1][2] < 285  # both pieces heard, on the clip's timeline


def test_silence_and_noise_are_heard_as_no_words():
    rng = np.random.default_rng(0)
    for samples in (np.zeros(32000, np.float32), (0.05 * rng.standard_normal(48000)).astype(np.float32)):
        assert english_words.heard_words(samples) == []
        assert not lip_seal.seal_weights(samples, len(samples) * 30 // 16000, "english_words").any()


@pytest.fixture
def aligner_fails(monkeypatch):
    def cannot_align(*args):
        raise RuntimeError("no path")
    monkeypatch.setattr(lip_seal, "align_pocketsphinx", cannot_align)


@needs_goforward
def test_words_the_aligner_cannot_place_are_sealed_by_the_phone_search(aligner_fails):
    samples = eval_sets.read_clip(eval_sets.PS_DATA / "something.raw")  # "do something": an M the phone search hears
    phone_bilabials = [s for s in lip_seal.recognize(samples) if s[0] in lip_seal.BILABIAL_PHONES]
    assert phone_bilabials and lip_seal.recognize_words(samples) == phone_bilabials
    weights = lip_seal.seal_weights(samples, 60, "english_words")
    inside = lip_seal.bilabial_frames(phone_bilabials, 60)
    assert inside.any() and (weights[inside] == 1).all() and (weights >= 0).all()  # sealed on them, none opened


def test_without_whisper_installed_english_seals_say_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "faster_whisper", None)  # import faster_whisper now raises ImportError
    english_words._model.cache_clear()
    try:
        with pytest.raises(english_words.RecognizerError, match="faster-whisper.*extension zip.*Model Alone"):
            lip_seal.seal_weights(np.zeros(16000, np.float32), 30, "english_words")
    finally:
        english_words._model.cache_clear()


@pytest.mark.parametrize("name", ["klingon", "phones"])  # phones: the removed phone-recognizer choice
def test_an_unknown_recognizer_is_refused(name):
    with pytest.raises(ValueError, match="english_words"):
        lip_seal.seal_weights(np.zeros(16000, np.float32), 30, name)


@needs_goforward
def test_the_model_alone_is_left_as_the_network_made_it(tiny_model):
    from voice2face.core.runtime.inference import generate

    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    alone = generate(tiny_model, samples, lip_seals="none")
    assert not alone.seal.any()
    sealed = generate(tiny_model, samples, lip_seals="english_words")
    assert sealed.seal.any()
    np.testing.assert_array_equal(lip_seal.seal_lips(alone.face, sealed.seal), sealed.face)


@needs_goforward
def test_generation_seals_with_the_chosen_recognizer(tiny_model):
    from voice2face.core.runtime.inference import generate

    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    curves = generate(tiny_model, samples, lip_seals="english_words")
    assert np.array_equal(curves.seal, lip_seal.seal_weights(samples, len(curves.face), "english_words"))
    assert (metrics.lip_gap(curves.face)[curves.seal == 1] < metrics.CLOSED_GAP_M).all()


def test_negative_weights_keep_the_lips_from_meeting():
    face = np.zeros((3, len(FACE_CHANNELS)), np.float32)
    face[:, FACE_CHANNELS.index("jawOpen")] = 0.2
    face[:, FACE_CHANNELS.index("mouthSmileLeft")] = 0.3
    closed = lip_seal.seal_lips(face, np.ones(3, np.float32))  # as the cVAE's own closures are made
    assert (metrics.lip_gap(closed) < metrics.CLOSED_GAP_M).all()
    out = lip_seal.seal_lips(closed, np.array([-1, 0, -0.5], np.float32))
    gap = metrics.lip_gap(out)
    assert gap[0] > 2 * metrics.CLOSED_GAP_M and np.array_equal(out[1], closed[1]) and gap[1] < gap[2] < gap[0]
    others = [i for i, c in enumerate(FACE_CHANNELS) if c not in ("mouthClose", "mouthPressLeft", "mouthPressRight")]
    assert np.array_equal(out[:, others], closed[:, others])


@needs_goforward
def test_a_transcript_seals_its_bilabials_and_opens_its_other_speech():
    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    weights = lip_seal.seal_weights(samples, 90, transcript="Go forward ten meters.")
    assert np.flatnonzero(weights == 1).tolist() == [46, 47]  # the M at 1.53-1.59 s, as the aligner puts it
    assert weights[45] == weights[48] == lip_seal.EDGE_SEAL
    opened = np.flatnonzero(weights == -1)
    assert len(opened) > 20 and weights[44] == weights[49] == -1  # OPEN_MARGIN (1) frame either side kept
    speech, _ = metrics.frame_labels(align_transcript(samples, "go forward ten meters"), 90)
    assert not speech[:5].any() and (weights[~speech] >= 0).all()  # the silence before the words is left alone


@needs_goforward
def test_generation_seals_on_the_transcript(tiny_model):
    from voice2face.core.runtime.inference import generate

    samples = eval_sets.read_clip(eval_sets.PS_DATA / "goforward.raw")
    curves = generate(tiny_model, samples, transcript="go forward ten meters")
    text = "go forward ten meters"
    assert np.array_equal(curves.seal, lip_seal.seal_weights(samples, len(curves.face), transcript=text))
    assert (metrics.lip_gap(curves.face)[curves.seal == 1] < metrics.CLOSED_GAP_M).all()
    assert (metrics.lip_gap(curves.face)[curves.seal == -1] > metrics.CLOSED_GAP_M).all()
