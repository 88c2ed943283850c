"""How well the face cVAE's speech path can tell a /p b m/ frame from the audio at all, in ~10 minutes.

    python bench/speech_probe.py [--corpus data/train/corpus] [--steps 4000] [--gold-only] [--keep 0.5]
                                 [--front-end whisper-base] [--unseen pl,ru,uk,bg,hr,sl]

The frequency stack, time stack and LSTM over S_{t-2..t} of the bundled face cVAE's sizes, with a
logistic read-out instead of the mesh decoder, trained from scratch on the corpus' own /p b m/
frame labels (cross-entropy; chunks of consecutive frames as `training.train_cvae` samples them).
Whole face cVAE runs take 55 minutes a seed; this screens a change to the audio side (features,
training mix) in a sixth of that. The closure F1 of the bundled model's lips on held-out TTS
(0.70) is about what this probe reaches, so it measures the ceiling those lips work under.

Every 1,000 steps it prints frame-level F1 over speech frames (best of thresholds 0.2-0.5 on the
read-out's probability) on the held-out TTS quick set, the real English clips and 120 training lines
each of gold and silver; at the end a table of F1, precision, recall and threshold for those and for
up to 150 training lines of each voice (clean and augmented apart). Learning rate 3e-4: at the cVAE's
1e-3 the time stack's output grew past 100 and saturated the LSTM, and the probe learnt nothing.
"""
from __future__ import annotations

import argparse
import json
import re
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from voice2face.bench import eval_sets
from voice2face.bench.eval_lipsync import Tally
from voice2face.core.runtime import audio, features, inference, speech_encoder
from voice2face.core.runtime.models import (
    CVAEConfig,
    TimeStack,
    front_end,
    init_leaky,
)
from voice2face.core.training import metrics
from voice2face.core.training.cli import cvae_config
from voice2face.core.training.dataset import cached_encoding

ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS = (0.2, 0.3, 0.4, 0.5)
CHUNK_FRAMES = 16
EVAL_LINES = 120
GROUP_LINES = 150

Clip = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # standardized feats, windows, speech, /p b m/


class Probe(torch.nn.Module):
    """The cVAE decoder's speech path (no condition) and one logistic output per frame."""

    def __init__(self, cfg: CVAEConfig):
        super().__init__()
        self.freq, self.time = front_end(cfg), TimeStack(cfg, 0)
        self.lstm = torch.nn.LSTM(cfg.time_channels, cfg.lstm_hidden, batch_first=True)
        self.hidden = torch.nn.Sequential(torch.nn.Linear(cfg.lstm_hidden, cfg.fc_hidden), torch.nn.LeakyReLU(0.2))
        init_leaky(self)
        self.out = torch.nn.Linear(cfg.fc_hidden, 1)
        self.context = cfg.context

    def forward(self, feats: torch.Tensor, windows: torch.Tensor) -> torch.Tensor:
        """feats (U, bins, F), windows (U, rows, window_bins) -> logits (U, rows - context + 1)"""
        u, rows = windows.shape[:2]
        codes = self.freq(feats)[torch.arange(u)[:, None, None], windows]
        t = self.time(codes.flatten(0, 1)).reshape(u, rows, -1)
        ctx = t.unfold(1, self.context, 1).permute(0, 1, 3, 2).flatten(0, 1)
        return self.out(self.hidden(self.lstm(ctx)[0][:, -1])).reshape(u, rows - self.context + 1)


def raw_clip(samples: np.ndarray, phones: list, cfg: CVAEConfig, encoded: np.ndarray | None = None) -> Clip:
    """The front end's features (not yet standardized), windows and frame labels, as training loads them."""
    feats, windows = inference.raw_speech_inputs(samples, cfg, encoded)
    speech, positive = metrics.frame_labels(phones, features.frame_count(len(samples)))
    return feats.astype(np.float32), windows, speech, positive


def load_training(folder: Path, gold_only: bool, keep: float, cfg: CVAEConfig, unseen: frozenset[str] = frozenset()
                  ) -> tuple[list[Clip], list[dict]]:
    """Training lines of the corpus (held-out speakers and the `unseen` languages left out), with their index entries."""
    index = json.loads((folder / "index.json").read_text())
    held_out = set(index["split"]["val"])
    clips, meta = [], []
    for i, e in enumerate(index["utterances"]):
        if e["speaker"] in held_out or (gold_only and e["quality"] != "gold") or e.get("lang") in unseen:
            continue
        if keep < 1 and np.random.default_rng(i).random() >= keep:
            continue
        d = np.load(folder / "utt" / f"{e['id']}.npz")
        phones = list(zip(d["phones_start"].tolist(), d["phones_end"].tolist(), d["phones"].tolist()))
        encoded = cached_encoding(folder / "utt" / f"{e['id']}.npz", cfg)
        clips.append(raw_clip(audio.load_audio(folder / "utt" / f"{e['id']}.wav"), phones, cfg, encoded))
        meta.append(e)
    return clips, meta


def sample_batch(clips: list[Clip], rng: np.random.Generator, chunks: int, context: int):
    """Chunks of CHUNK_FRAMES consecutive frames, lines drawn in proportion to their length."""
    lengths = np.array([len(c[3]) for c in clips], float)
    feats, wins, labels = [], [], []
    for i in rng.choice(len(clips), size=chunks, p=lengths / lengths.sum()):
        f, w, _, y = clips[i]
        t0 = int(rng.integers(0, max(1, len(y) - CHUNK_FRAMES + 1)))
        n = min(CHUNK_FRAMES, len(y) - t0)
        win = w[t0:t0 + n + context - 1]
        lo = int(win.min())
        feats.append(f[lo:int(win.max()) + 1])
        wins.append(win - lo)
        labels.append(y[t0:t0 + n].astype(np.float32))
    n = min(len(y) for y in labels)  # a line shorter than a chunk shortens this batch's chunks
    n_bins = max(len(f) for f in feats)
    return (torch.from_numpy(np.stack([np.pad(f, ((0, n_bins - len(f)), (0, 0))) for f in feats])),
            torch.from_numpy(np.stack([w[:n + context - 1] for w in wins])).long(),
            torch.from_numpy(np.stack([y[:n] for y in labels])))


def frame_f1(model: Probe, clips: list[Clip]) -> tuple[float, float, float, float]:
    """Best (F1, threshold, precision, recall) over THRESHOLDS, pooled over the clips' speech frames."""
    probs, speech, pos = [], [], []
    with torch.no_grad():
        for f, w, s, y in clips:
            probs.append(torch.sigmoid(model(torch.from_numpy(f)[None], torch.from_numpy(w).long()[None]))[0].numpy())
            speech.append(s)
            pos.append(y)
    p, s, y = (np.concatenate(x) for x in (probs, speech, pos))
    best = (0.0, THRESHOLDS[0], 0.0, 0.0)
    for th in THRESHOLDS:
        c = p > th
        tp, fp, fn = (c & y & s).sum(), (c & ~y & s).sum(), (~c & y & s).sum()
        pr, rc, f1 = Tally.prf(int(tp), int(fp), int(fn))
        best = max(best, (f1, th, pr, rc))
    return best


def train_probe(clips: list[Clip], cfg: CVAEConfig, steps: int, lr: float, chunks: int, rng: np.random.Generator,
                report: Callable[[int, Probe, float, float], None] | None = None, every: int = 1000) -> Probe:
    """A probe of `cfg`'s sizes trained with cross-entropy on the clips' /p b m/ frame labels; `report`
    (step, model in eval mode, running loss, seconds) every `every` steps and at the end."""
    model = Probe(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    t0, loss_avg = time.time(), None
    for step in range(1, steps + 1):
        feats, windows, labels = sample_batch(clips, rng, chunks, cfg.context)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(model(feats, windows), labels)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        loss_avg = loss.item() if loss_avg is None else 0.98 * loss_avg + 0.02 * loss.item()
        if report is not None and (step % every == 0 or step == steps):
            model.eval()
            report(step, model, loss_avg, time.time() - t0)
            model.train()
    return model.eval()


def voice_group(entry: dict) -> str:
    """A training line's voice (TTS speakers without their variant number), and clean or augmented."""
    voice = re.sub(r"\d+$", "", entry["speaker"].split("-")[0])
    return f"{entry['quality']} {voice} {'augmented' if entry.get('augmented') else 'clean'}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--corpus", type=Path, default=ROOT / "data" / "train" / "corpus")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--chunks", type=int, default=8, help="chunks per step (the face cVAE's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gold-only", action="store_true", help="train on the gold (TTS) lines only")
    ap.add_argument("--keep", type=float, default=1.0, help="train on this share of the lines (a fixed draw)")
    ap.add_argument("--front-end", default="mfcc_ssc", choices=("mfcc_ssc", *speech_encoder.ENCODERS),
                    help="what the probe hears (an encoder's corpus frames are cached by ./dev train)")
    ap.add_argument("--unseen", default="", help="comma-separated languages left out of training (their langs rows "
                    "then measure a language the probe never heard)")
    args = ap.parse_args(argv)
    cfg = cvae_config(args.front_end, 1)
    unseen = frozenset(x.strip() for x in args.unseen.split(",") if x.strip())
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    raw, meta = load_training(args.corpus, args.gold_only, args.keep, cfg, unseen)
    if not raw:
        raise SystemExit(f"{args.corpus}: no training lines (build the corpus with ./dev train first)")
    stats = features.FeatureStats.fit([c[0] for c in raw])
    train = [(stats.apply(f, inplace=True), w, s, y) for f, w, s, y in raw]
    sets: dict[str, list[Clip]] = {}
    for name in ("tts", "real", "langs"):
        items = eval_sets.load(name)
        items = eval_sets.quick_subset(items) if name == "tts" else items
        clips = [(stats.apply(f), w, s, y) for f, w, s, y in (raw_clip(it.samples, it.phones, cfg) for it in items)]
        if name == "langs":  # one row per language: the product is judged on languages it never heard
            for lang in sorted({it.speaker for it in items}):
                sets[f"langs {lang}"] = [c for c, it in zip(clips, items) if it.speaker == lang]
        else:
            sets[name] = clips
    for quality in ("gold", "silver"):
        pick = [i for i in np.random.default_rng(9).permutation(len(train)) if meta[i]["quality"] == quality]
        if pick:
            sets[f"train {quality}"] = [train[i] for i in pick[:EVAL_LINES]]
    print(f"{len(train)} training lines, {train[0][0].shape[1]} features per bin, loaded in {time.time() - t0:.0f} s",
          flush=True)

    def report(step: int, model: Probe, loss: float, seconds: float) -> None:
        scores = "  ".join(f"{name} {frame_f1(model, clips)[0]:.3f}" for name, clips in sets.items())
        print(f"step {step:5d}  loss {loss:.3f}  {seconds:4.0f} s  frame F1: {scores}", flush=True)

    model = train_probe(train, cfg, args.steps, args.lr, args.chunks, rng, report)
    print_table(model, sets, train, meta)


def print_table(model: Probe, sets: dict[str, list[Clip]], train: list[Clip], meta: list[dict]) -> None:
    """The final scores: each set, then the training lines of each voice with at least 10 of them."""
    groups: dict[str, list[int]] = defaultdict(list)
    for i, e in enumerate(meta):
        groups[voice_group(e)].append(i)
    rows = dict(sets) | {g: [train[i] for i in idx[:GROUP_LINES]] for g, idx in sorted(groups.items()) if len(idx) >= 10}
    print(f"\n{'set':34s} {'F1':>6s} {'P':>6s} {'R':>6s} {'thr':>5s}  lines")
    for name, clips in rows.items():
        f1, th, p, r = frame_f1(model, clips)
        print(f"{name:34s} {f1:6.3f} {p:6.3f} {r:6.3f} {th:5.1f}  {len(clips)}", flush=True)

if __name__ == "__main__":
    main()
