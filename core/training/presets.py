"""The bundled style presets: latent optimization (paper 3.1.2, 5.1) on restyled reference lines.

For each named style (`performance.STYLE_PRESETS`) the reference clips are lines of *held-out
neutral voices* re-performed in that Style by the corpus's own coarticulation model (same phones,
same loudness), as an artist restyles generated lines. z is optimized on them with the decoder
frozen; then a per-channel rig correction (`latent.RigCorrection`, gain/offset) is fitted from the
generations with that z to the same targets: it carries what the latent does not express.
("neutral" is made in training, on closure-centred clips of neutral voices: train_cli.neutral_clips.)

The check runs on the *other* held-out neutral voices (never used for any preset) and prints
each preset's signature channels against "neutral", with the latent alone and with the
correction (what Generate delivers).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..corpus.coarticulation import STYLE_PRESETS, Style, frame_loudness, perform
from ..head import channels, rig
from ..runtime import style as latent
from ..runtime.audio import load_audio
from ..runtime.inference import Voice2FaceModel, generate
from .dataset import Utterance, load_utterance

CI = {c: i for i, c in enumerate(channels.FACE_CHANNELS)}
SMILE = [CI["mouthSmileLeft"], CI["mouthSmileRight"]]
JAW = CI[channels.JAW_CHANNEL]
LIPS = [CI[c] for c in ("mouthClose", "mouthFunnel", "mouthPucker", "mouthStretchLeft", "mouthStretchRight",
                        "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight",
                        "mouthRollLower", "mouthPressLeft", "mouthPressRight")]
EXPECT = {"smiling": ("smile", +1), "articulate": ("motion", +1), "relaxed": ("motion", -1)}


@dataclass
class PresetSettings:
    clips: int = 24     # clips per style
    frames: int = 30    # frames per clip (30 fps)
    steps: int = 150    # latent optimization steps
    lr: float = 0.05
    lines_per_voice: int = 4
    seed: int = 0


@dataclass
class ReferenceLine:
    """A held-out line the presets are made from, read once: its utterance (features normalized
    with the model's statistics), audio, phones and loudness."""

    utt: Utterance
    samples: np.ndarray
    segments: list[tuple[float, float, str]]
    loudness: np.ndarray


def reference_lines(corpus: Path, index: dict, speakers: set[str], model: Voice2FaceModel, limit: int
                    ) -> list[ReferenceLine]:
    """Up to `limit` gold lines of each speaker."""
    lines: list[ReferenceLine] = []
    per_speaker: dict[str, int] = {}
    for e in index["utterances"]:
        if e["speaker"] in speakers and e["quality"] == "gold" and per_speaker.get(e["speaker"], 0) < limit:
            per_speaker[e["speaker"]] = per_speaker.get(e["speaker"], 0) + 1
            u = load_utterance(corpus / "utt" / f"{e['id']}.npz", model.face.cfg)
            u.feats = model.stats.apply(u.feats).astype(np.float32)
            data = np.load(corpus / "utt" / f"{e['id']}.npz", allow_pickle=False)
            segs = [(float(a), float(b), str(p))
                    for a, b, p in zip(data["phones_start"], data["phones_end"], data["phones"])]
            samples = load_audio(corpus / "utt" / f"{e['id']}.wav")
            lines.append(ReferenceLine(u, samples, segs, frame_loudness(samples, u.n_frames)))
    return lines


def restyled(lines: list[ReferenceLine], style: Style) -> list[Utterance]:
    """The lines' utterances with their phones re-performed in `style`."""
    return [replace(ln.utt, face_rig=perform(ln.segments, ln.utt.n_frames, style, ln.loudness)[0]) for ln in lines]


def clips_of(utts: list[Utterance], model: Voice2FaceModel, cfg: PresetSettings, rng: np.random.Generator
             ) -> tuple[list[latent.Clip], list[tuple[Utterance, int, int]]]:
    """cfg.clips clips spread over the utterances, and each clip's (utterance, first frame, length)."""
    clips, spans = [], []
    order = rng.permutation(len(utts))
    for j in range(cfg.clips):
        u = utts[order[j % len(utts)]]
        n = min(cfg.frames, u.n_frames)
        t0 = int(rng.integers(0, max(1, u.n_frames - n)))
        target = torch.from_numpy((rig.face_offsets(u.face_rig[t0:t0 + n]) / model.face_scale).astype(np.float32))
        clips.append(latent.slice_clip(torch.from_numpy(u.feats), torch.from_numpy(u.windows).long(), t0, target))
        spans.append((u, t0, n))
    return clips, spans


def split_voices(index: dict) -> tuple[list[str], list[str]]:
    """Held-out neutral voices: every other one gives references, the rest are kept for the check."""
    voices = list(index["split"].get("val_neutral", []))
    if len(voices) < 2:
        raise ValueError("the corpus needs at least two held-out neutral voices (index split.val_neutral)")
    return voices[0::2], voices[1::2]


def make_presets(model: Voice2FaceModel, corpus: Path, index: dict, kinds: list[str],
                 cfg: PresetSettings = PresetSettings(), log: Callable[[str], None] = print) -> dict:
    """Optimize z (and fit a rig correction) for each of `kinds` (names in STYLE_PRESETS) into
    model.presets / model.preset_corrections; returns what was done, for the manifest."""
    rng = np.random.default_rng(cfg.seed)
    ref_voices, _ = split_voices(index)
    lines = reference_lines(corpus, index, set(ref_voices), model, cfg.lines_per_voice)
    samples = {ln.utt.uid: ln.samples for ln in lines}
    info: dict = {}
    for kind in kinds:
        style = STYLE_PRESETS[kind]
        clips, spans = clips_of(restyled(lines, style), model, cfg, rng)
        t0 = time.perf_counter()
        res = latent.optimize_latent(model.face, clips, steps=cfg.steps, lr=cfg.lr)
        secs = time.perf_counter() - t0
        model.presets[kind] = res.z
        targets = [(samples[u.uid], first, u.face_rig[first:first + n]) for u, first, n in spans]
        model.preset_corrections[kind] = latent.fit_style_correction(model, res.z, targets).correction
        n = sum(len(c.target) for c in clips)
        log(f"preset {kind}: {len(clips)} clips of {', '.join(ref_voices)}, {n / 30:.1f} s; "
            f"MSE {res.mse_zero:.4f} (z=0) -> {res.mse_after:.4f} in {secs:.1f} s")
        info[kind] = {"style": style.to_json(), "reference_voices": ref_voices, "clips": len(clips),
                      "seconds_of_reference": round(n / 30, 1), "mse_z0": res.mse_zero,
                      "mse_optimized": res.mse_after, "steps": cfg.steps}
    return info


def signature(face: np.ndarray) -> dict[str, float]:
    """The channels a style shows in: smile, jaw range, lip articulation."""
    moving = [JAW] + LIPS
    spread = np.percentile(face[:, moving], 95, axis=0) - np.percentile(face[:, moving], 5, axis=0)
    return {"smile": float(face[:, SMILE].mean()),
            "jaw_range": float(spread[0]),
            "motion": float(spread.mean())}  # jaw and lip shapes: what articulation and jaw range scale


def check(model: Voice2FaceModel, corpus: Path, index: dict, kinds: list[str], extra_audio: list[np.ndarray] = (),
          log: Callable[[str], None] = print) -> dict[str, dict]:
    """Signature channels of every preset on unseen audio (the check voices, plus extra_audio),
    against neutral: with the latent alone and with the rig correction. Returns
    {label: {channel: value, "moved_right_way": bool}}."""
    _, voices = split_voices(index)
    per_voice: dict[str, int] = {}
    unseen = []
    for e in index["utterances"]:
        if e["speaker"] in voices and per_voice.get(e["speaker"], 0) < 2:
            per_voice[e["speaker"]] = per_voice.get(e["speaker"], 0) + 1
            unseen.append(e)
    audio = [load_audio(corpus / "utt" / f"{e['id']}.wav") for e in unseen] + list(extra_audio)
    log(f"check on unseen audio ({len(unseen)} lines of held-out voices {', '.join(voices)} "
        f"+ {len(extra_audio)} more):")

    def sig(name: str, corrected: bool) -> dict[str, float]:
        c = model.preset_corrections.get(name) if corrected else None
        faces = [generate(model, a, model.presets.get(name)).face for a in audio]
        return signature(np.concatenate([c.apply(f) if c is not None else f for f in faces]))

    base = sig("neutral", True)
    log(f"  {'preset':22s} " + "  ".join(f"{k:>16s}" for k in base))
    log(f"  {'neutral':22s} " + "  ".join(f"{v:16.4f}" for v in base.values()))
    out: dict[str, dict] = {}
    for kind in kinds:
        for corrected in (False, True):
            s = sig(kind, corrected)
            label = f"{kind} ({'z + correction' if corrected else 'z only'})"
            key, sign = EXPECT[kind]
            right = bool((s[key] - base[key]) * sign > 0)
            out[label] = {**s, "moved_right_way": right}
            log(f"  {label:22s} " + "  ".join(f"{v:8.4f} ({v - base[k]:+.3f})" for k, v in s.items())
                + f"   {key} {'moves the right way' if right else 'MOVES THE WRONG WAY'}")
    return out
