"""cVAE, Mesh2Rig and training: the per-bin inference path, falling loss, resume after a kill."""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter1d
from voice2face.core.head.channels import FACE_CHANNELS
from voice2face.core.runtime import features
from voice2face.core.runtime.inference import decode_offsets, generate
from voice2face.core.runtime.models import CVAE, CVAEConfig, FaceMesh2Rig
from voice2face.core.runtime.tongue_mesh2rig import TongueMesh2Rig
from voice2face.core.training.dataset import Utterance
from voice2face.core.training.train import (
    CVAETrainConfig,
    Mesh2RigTrainConfig,
    train_cvae,
    train_face_mesh2rig,
)
from voice2face.weights_io.bundle import (
    MANIFEST,
    TENSORS,
    BundleError,
    load_bundle,
    save_bundle,
)

D = 12


def synthetic_utterances(n: int = 6, seed: int = 0) -> list[Utterance]:
    """Speech-like inputs whose pose is a fixed function of the bin under each frame: learnable."""
    rng = np.random.default_rng(seed)
    proj = rng.normal(size=(features.N_FEATURES, D)).astype(np.float32)
    utts = []
    for i in range(n):
        n_frames = 40 + 7 * i
        n_bins = 200 + int(n_frames * 4.2)
        # smooth in time, as speech features are
        feats = (3 * gaussian_filter1d(rng.normal(size=(n_bins, features.N_FEATURES)), 4, axis=0)).astype(np.float32)
        windows = features.window_indices(n_frames, features.padding_offset())
        centre = windows[2:, features.WINDOW_BINS // 2]
        face = np.tanh(feats[centre] @ proj / 6).astype(np.float32)
        utts.append(Utterance(f"u{i}", "s0", 0, feats, windows, np.zeros((n_frames, 3), np.float32), None,
                              bilabial_times=np.array([]), face=face))
    return utts


def small_cvae() -> CVAE:
    return CVAE(CVAEConfig(out_dim=D, freq_channels=16, time_channels=16, lstm_hidden=24, fc_hidden=32, z_dim=4))


def decoding_case() -> tuple[CVAE, Utterance, torch.Tensor, torch.Tensor, torch.Tensor]:
    """An untrained small cVAE, an utterance, its features and windows, and a latent."""
    torch.manual_seed(0)
    u = synthetic_utterances(1)[0]
    return small_cvae().eval(), u, torch.from_numpy(u.feats), torch.from_numpy(u.windows).long(), torch.randn(4)


def test_per_bin_decoding_equals_per_window_decoding():
    model, u, feats, windows, z = decoding_case()
    with torch.no_grad():
        fast = decode_offsets(model, feats, windows, z)
        cond = model.condition(z[None], torch.tensor([0]))
        slow = []
        for t in range(u.n_frames):  # each window straight from the raw features, frame by frame
            codes = torch.stack([model.dec_time(model.freq(feats[windows[t + j]])[None], cond)[0] for j in range(3)])
            slow.append(model.decode_codes(codes[None])[0])
    assert fast.shape == (u.n_frames, D)
    assert torch.allclose(fast, torch.stack(slow), atol=1e-5)


def test_training_predicts_each_frame_as_inference_does():
    """The training objective's predictions of a chunk equal what generation gives those frames."""
    model, _, feats, windows, z = decoding_case()
    t0, frames = 7, 9
    with torch.no_grad():
        whole = decode_offsets(model, feats, windows, z)
        codes = model.freq(feats)[windows[t0:t0 + frames + 4]]  # the chunk's windows, as sample_batch cuts them
        chunk = model.dec_out(model.decode_windows(codes[None], model.condition(z[None], torch.tensor([0]))))[0]
    assert chunk.shape == (frames + 2, D)
    assert torch.allclose(chunk, whole[t0:t0 + frames + 2], atol=1e-5)


def test_face_offsets_are_computed_from_the_rig_when_not_stored():
    from voice2face.core.head import rig
    rng = np.random.default_rng(3)
    face_rig = rng.uniform(0, 1, (40, len(FACE_CHANNELS))).astype(np.float32)
    u = Utterance("u", "s0", 0, np.zeros((1, 1), np.float32), np.zeros((42, 1), np.int64), face_rig, None,
                  bilabial_times=np.array([]), face_scale=0.004)
    whole = rig.face_offsets(face_rig) / 0.004
    np.testing.assert_allclose(u.offsets("face"), whole, rtol=0, atol=1e-5)  # normalized units, about 1
    np.testing.assert_allclose(u.offsets("face", 7, 18), whole[7:25], rtol=0, atol=1e-5)
    assert u.offsets("face", 7, 18).shape == (18, whole.shape[1]) and np.abs(whole).max() > 0.5
    assert u.has("face") and not u.has("tongue")


def test_cvae_training_loss_falls(tmp_path):
    torch.manual_seed(0)
    model = small_cvae()
    utts = synthetic_utterances()
    cfg = CVAETrainConfig(steps=150, chunks=4, chunk_frames=8, lr=3e-3)
    hist = train_cvae(model, utts, "face", cfg, ckpt_path=tmp_path / "loss.pt", log=lambda m: None)
    assert np.mean(hist[-20:]) < 0.8 * np.mean(hist[:20])


KILLED_RUN = """
import sys
import torch
from test_models_training import CVAETrainConfig, small_cvae, synthetic_utterances, train_cvae
torch.manual_seed(0)
train_cvae(small_cvae(), synthetic_utterances(), "face", CVAETrainConfig(steps=200, chunks=2, chunk_frames=8,
           checkpoint_s=0.0), sys.argv[1], log=lambda m: None)
"""


def test_cvae_training_resumes_after_kill(tmp_path):
    """SIGKILL a training process mid-run; resuming ends with the weights of an uninterrupted run."""
    cfg = CVAETrainConfig(steps=200, chunks=2, chunk_frames=8, checkpoint_s=0.0)
    ckpt = tmp_path / "killed.pt"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN, str(ckpt)], env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if ckpt.exists() and torch.load(ckpt, weights_only=True)["step"] >= 20:
            proc.kill()
            break
        time.sleep(0.05)
    proc.wait()
    killed_at = torch.load(ckpt, weights_only=True)["step"]
    assert 20 <= killed_at < cfg.steps, "the run should have been killed part-way"

    torch.manual_seed(0)
    straight = small_cvae()
    train_cvae(straight, synthetic_utterances(), "face", cfg, tmp_path / "straight.pt", log=lambda m: None)
    resumed = small_cvae()
    train_cvae(resumed, synthetic_utterances(), "face", cfg, ckpt, log=lambda m: None)
    for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6), k


def test_face_mesh2rig_learns_a_linear_rig(tmp_path):
    rng = np.random.default_rng(0)
    rig = rng.uniform(0, 1, size=(2000, 5)).astype(np.float32)
    basis = rng.normal(size=(5, 30)).astype(np.float32)
    m2r = FaceMesh2Rig(30, 5, hidden=64)
    train_face_mesh2rig(m2r, rig @ basis, rig, Mesh2RigTrainConfig(steps=800, sigma=0.0), tmp_path / "m.pt",
                        log=lambda m: None)
    with torch.no_grad():
        pred = m2r(torch.from_numpy(rig[:200] @ basis)).numpy()
    assert np.sqrt(np.mean((pred - rig[:200]) ** 2)) < 0.05


def test_tongue_mesh2rig_inverts_a_cubic_rig_and_clips():
    rng = np.random.default_rng(1)
    rig = rng.uniform(0, 1, size=(3000, 3))
    basis = rng.normal(size=(3, 40))
    offsets = rig @ basis + 0.3 * (rig ** 2) @ basis
    m2r = TongueMesh2Rig.fit(offsets, rig, n_components=3)
    assert np.abs(m2r(offsets[:100]) - rig[:100]).max() < 0.02
    extreme = m2r(offsets[:10] * 5)
    assert (extreme >= m2r.lo - 1e-6).all() and (extreme <= m2r.hi + 1e-6).all()
    noisy = offsets[:100] + rng.normal(0, 0.02 * offsets.std(), offsets[:100].shape)  # like a cVAE's output
    assert np.abs(TongueMesh2Rig.fit(offsets, rig)(noisy) - rig[:100]).mean() < 0.05  # 8 requested, rank 3
    again = TongueMesh2Rig.from_arrays(m2r.to_arrays())
    assert np.allclose(again(offsets[:5]), m2r(offsets[:5]), atol=1e-4)


@pytest.mark.parametrize("bad", ["pickle", "truncated", "version", "shape"])
def test_bundle_loading_refuses_damaged_files(tmp_path, bad, tiny_model):
    folder = save_bundle(tiny_model, tmp_path / "b")
    if bad == "pickle":
        torch.save({"x": torch.zeros(1)}, folder / TENSORS)
    elif bad == "truncated":
        data = (folder / TENSORS).read_bytes()
        (folder / TENSORS).write_bytes(data[: len(data) // 2])
    elif bad == "version":
        text = (folder / MANIFEST).read_text().replace('"version": 1', '"version": 99')
        (folder / MANIFEST).write_text(text)
    else:
        text = (folder / MANIFEST).read_text().replace('"fc_hidden": 32', '"fc_hidden": 33')
        (folder / MANIFEST).write_text(text)
    with pytest.raises(BundleError) as err:
        load_bundle(folder)
    assert str(folder) in str(err.value)


def test_bundle_round_trip_gives_identical_curves(tmp_path, tiny_model):
    from voice2face.core.runtime.inference import generate
    t = np.arange(16000) / 16000
    speech = (0.3 * np.sin(2 * np.pi * 180 * t) * (np.sin(2 * np.pi * 2 * t) > 0)).astype(np.float32)
    loaded = load_bundle(save_bundle(tiny_model, tmp_path / "b"))
    a, b = generate(tiny_model, speech), generate(loaded, speech)
    assert a.face.shape == (30, 23) and a.tongue.shape == (30, 5)
    assert np.array_equal(a.face, b.face) and np.array_equal(a.tongue, b.tongue)
    assert np.array_equal(loaded.presets["neutral"], tiny_model.presets["neutral"])


@pytest.mark.skipif(shutil.which("festival") is None, reason="festival is not installed (apt-get install festival)")
def test_one_command_makes_a_bundle_with_every_preset(tmp_path, monkeypatch):
    """./dev train end to end at toy size: corpus (TTS + a real-speech source), all four networks,
    neutral and the bundled style presets, a bundle that loads and generates."""
    from voice2face.core.corpus import build as corpus
    from voice2face.core.corpus.coarticulation import STYLE_PRESETS
    from voice2face.core.corpus.real_clip import RealClip
    from voice2face.core.training import cli as train_cli
    from voice2face.weights_io.bundle import load_bundle

    def fake_clips(cache, minutes, log=print):
        rng = np.random.default_rng(0)
        samples = (0.05 * rng.standard_normal(24000) * (np.arange(24000) > 8000)).astype(np.float32)
        segs = [(0.0, 0.5, "pau"), (0.5, 0.6, "m"), (0.6, 1.0, "aa"), (1.0, 1.5, "pau")]
        return [RealClip(f"fake-{i}", f"actor{i % 3}", "en", "fake", samples, segs, "ma") for i in range(3)]

    monkeypatch.setattr(corpus, "labeller", lambda source: type("L", (), {"labelled_clips": staticmethod(fake_clips)}))
    work = tmp_path / "train"
    train_cli.main(["--work", str(work), "--minutes", "6", "--real", "queen:0.1", "--face-steps", "3",
                    "--tongue-steps", "3", "--m2r-steps", "3", "--preset-steps", "2"])
    model = load_bundle(work / "bundle")
    assert set(model.presets) == {"neutral", *STYLE_PRESETS} and set(model.preset_corrections) == set(STYLE_PRESETS)
    index = json.loads((work / "corpus" / "index.json").read_text())
    assert any(u["speaker"].startswith("queen_") and u["quality"] == "silver" for u in index["utterances"])
    face = generate(model, np.zeros(16000, np.float32), model.presets["smiling"]).face
    assert face.shape == (30, len(FACE_CHANNELS)) and np.isfinite(face).all()


def test_gold_share_sets_the_tiers_share_of_each_batch():
    from dataclasses import replace

    from voice2face.core.training.train import sample_batch
    utts = synthetic_utterances(6)
    utts = [replace(u, quality=int(i >= 1)) for i, u in enumerate(utts)]  # one gold line, five silver
    rng = np.random.default_rng(0)
    natural = np.mean([float((sample_batch(utts, "face", rng, 8, 16).quality == 0).float().mean()) for _ in range(200)])
    balanced = np.mean([float((sample_batch(utts, "face", rng, 8, 16, 0.7).quality == 0).float().mean())
                        for _ in range(200)])
    assert natural < 0.25 and abs(balanced - 0.7) < 0.05
    with pytest.raises(ValueError, match="both gold and silver"):
        sample_batch(utts[1:], "face", rng, 8, 16, 0.7)


def test_lip_gap_loss_prefers_the_likelier_of_shut_and_open_to_a_slit_between():
    """Where the same audio is shut 7 times in 10 and open 3, the loss is least at shut (a squared
    error would put it at a 0.3 slit, which reads as open lips at /p b m/)."""
    from voice2face.core.training.train import LipGapLoss
    loss = LipGapLoss(np.array([0]), np.array([1]))  # vertex 0 the upper lip, vertex 1 the lower

    def mesh(gap: float) -> torch.Tensor:
        return torch.tensor([0.0, gap, 0.0, 0.0, 0.0, 0.0])

    targets = torch.stack([mesh(0.0)] * 7 + [mesh(1.0)] * 3)
    assert float(loss(targets, targets)) < 1e-3
    candidates = np.linspace(0, 1, 21)
    costs = [float(loss(mesh(g).expand(10, -1), targets)) for g in candidates]
    assert candidates[int(np.argmin(costs))] == 0.0
    assert costs[6] > costs[0]  # the mean's slit (0.3) costs more than shut


def test_labiodental_frames_weigh_more_in_the_lip_gap_loss():
    """Closing the lips on an /f v/ frame costs labiodental_weight times what it costs elsewhere."""
    from dataclasses import replace

    from voice2face.core.training.train import LipGapLoss, sample_batch
    loss = LipGapLoss(np.array([0]), np.array([1]))
    shut, open_ = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0, 0.0]])
    assert float(loss(shut, open_, torch.tensor([3.0]))) == pytest.approx(3 * float(loss(shut, open_)), rel=1e-4)
    utts = synthetic_utterances(2)
    utts = [replace(u, labiodental=np.arange(u.n_frames) % 5 == 0) for u in utts]
    batch = sample_batch(utts, "face", np.random.default_rng(0), 8, 16, labiodental_weight=3.0)
    assert batch.lip_weights.shape == batch.targets.shape[:2]
    assert set(batch.lip_weights.unique().tolist()) == {1.0, 3.0}
    assert float((batch.lip_weights == 3.0).float().mean()) == pytest.approx(0.2, abs=0.05)


def test_phone_frames_follow_the_metric_frame_rule():
    from voice2face.core.training import metrics
    segs = [(0.0, 0.1, "pau"), (0.1, 0.2, "v"), (0.2, 0.3, "b"), (0.3, 0.4, "f")]
    lab = metrics.phone_frames(segs, 12, frozenset({"f", "v"}))
    assert np.flatnonzero(lab).tolist() == [3, 4, 5, 9, 10, 11]
    assert np.flatnonzero(metrics.frame_labels(segs, 12)[1]).tolist() == [6, 7, 8]
