"""bench/speech_probe.py: its batches label the frames their windows belong to, and it learns a cue."""

import numpy as np
import torch
from voice2face.bench import speech_probe as probe
from voice2face.core.runtime import features
from voice2face.core.runtime.models import CVAEConfig

SMALL = CVAEConfig(out_dim=1, time_channels=16, lstm_hidden=16, fc_hidden=16)


def _clip(n_frames: int, rng: np.random.Generator, cue: float = 0.0):
    """Random bins, frame labels at random, and (cue > 0) a loud feature 0 on each labelled frame's centre bin."""
    offset = features.padding_offset()
    windows = features.window_indices(n_frames, offset)
    n_bins = int(windows.max()) + 1
    feats = rng.normal(size=(n_bins, features.N_FEATURES)).astype(np.float32)
    labels = rng.random(n_frames) < 0.3
    centres = offset + features.bin_index_of_frames(n_frames)
    feats[centres[labels], 0] += cue
    return feats, windows, np.ones(n_frames, bool), labels


def test_batch_labels_are_the_frames_of_their_windows():
    rng = np.random.default_rng(0)
    feats, windows, _, labels = clip = _clip(60, rng)
    fb, wb, yb = probe.sample_batch([clip], rng, chunks=6, context=SMALL.context)
    assert wb.shape[1] == yb.shape[1] + SMALL.context - 1
    for f, w, y in zip(fb.numpy(), wb.numpy(), yb.numpy()):
        lo = int(np.flatnonzero((feats == f[0]).all(1))[0])  # the chunk's first bin in the clip
        t0 = int(np.flatnonzero((windows == w[0] + lo).all(1))[0])  # row of frame t0 - (context - 1)
        assert np.array_equal(w + lo, windows[t0:t0 + len(w)])
        assert np.array_equal(y.astype(bool), labels[t0:t0 + len(y)])  # output k is frame t0 + k
        assert np.array_equal(f[w], feats[w + lo])  # the bins are the clip's own


def test_probe_learns_a_cue_on_the_labelled_frames():
    torch.manual_seed(0)  # its own init: after the whole suite's tests, the RNG state left once gave a start that learnt nothing
    rng = np.random.default_rng(1)
    clips = [_clip(80, rng, cue=4.0) for _ in range(6)]
    untrained = probe.frame_f1(probe.Probe(SMALL).eval(), clips)[0]
    model = probe.train_probe(clips, SMALL, steps=300, lr=3e-3, chunks=8, rng=rng)
    f1 = probe.frame_f1(model, clips)[0]
    assert f1 > 0.9 and f1 > untrained + 0.2, (untrained, f1)
