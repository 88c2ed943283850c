"""Bundled style presets: latent optimization (paper 3.1.2, 5.1) for the styles of corpus speakers.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/make_presets.py [--bundle weights_io/bundled]
        [--corpus data/train_v2/corpus] [--styles articulate,relaxed,smiling] [--neutral] [--dry-run]

For each style the corpus speakers whose performance Style (corpus index.json) is the most extreme
in that respect are picked (articulate: high articulation + jaw range; relaxed: low; smiling: high
smile bias). The reference clips are lines of *held-out neutral voices* re-performed in those
speakers' Styles by the corpus's own coarticulation model (same phones, same loudness), exactly
as an artist restyles generated lines: a z optimized on the styled speakers' own lines learns
little, because the model already reproduces its training voices with their style from the voice
itself. z is optimized on them with the decoder frozen; then (unless --no-correction) a
per-channel rig correction (core.latent.RigCorrection, gain/offset) is fitted from the
generations with that z to the same targets: it carries what the latent does not express.
z goes into the manifest's "presets", the correction into "preset_corrections"; the existing
"neutral" is kept unless --neutral recomputes it (neutral targets, same voices).

The check runs on the *other* held-out neutral voices (never used for any preset) and the sample
line, and prints each preset's signature channels against "neutral", with the latent alone and
with the correction (what Generate delivers); it exits 1 when one moves the wrong way. Rerun the
script after every retraining: a z only means something to the decoder it was optimized with.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
CORPORA = (ROOT / "data" / "train_v2" / "corpus", ROOT / "data" / "corpus_v2")


def _import_package():
    """This checkout as package `voice2face` (what Blender calls it)."""
    try:
        import voice2face  # noqa: F401  (./dev setup links it into the venv)
    except ImportError:
        import tempfile
        link_dir = Path(tempfile.mkdtemp(prefix="v2f-presets-pkg-"))
        (link_dir / "voice2face").symlink_to(ROOT)
        sys.path.insert(0, str(link_dir))


_import_package()
from voice2face.core import channels, latent, rig  # noqa: E402
from voice2face.core.audio import load_audio  # noqa: E402
from voice2face.core.dataset import load_utterance  # noqa: E402
from voice2face.core.inference import generate  # noqa: E402
from voice2face.weights_io.bundle import MANIFEST, load_bundle, model_fingerprint  # noqa: E402

CI = {c: i for i, c in enumerate(channels.FACE_CHANNELS)}
SMILE = [CI["mouthSmileLeft"], CI["mouthSmileRight"]]
JAW = CI[channels.JAW_CHANNEL]
LIPS = [CI[c] for c in ("mouthClose", "mouthFunnel", "mouthPucker", "mouthStretchLeft", "mouthStretchRight",
                        "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight",
                        "mouthRollLower", "mouthPressLeft", "mouthPressRight")]


def _score(style: dict, kind: str) -> float | None:
    """How strongly a speaker's Style shows `kind` (None: not a candidate)."""
    art, jaw, smile = style["articulation"], style["jaw_range"], style["smile_bias"]
    if kind == "smiling":
        return smile if smile > 0.1 else None
    if smile > 0.0:  # keep the smile out of the articulation styles
        return None
    if kind == "articulate":
        return art + jaw if art + jaw > 2.1 else None
    if kind == "relaxed":
        return -(art + jaw) if art + jaw < 1.9 else None
    raise ValueError(f"unknown style {kind!r} (known: articulate, relaxed, smiling)")


def pick_speakers(index: dict, kind: str, n: int) -> list[str]:
    scored = [(s, k) for k, v in index["speakers"].items() if (s := _score(v["style"], kind)) is not None]
    return [k for _, k in sorted(scored, reverse=True)[:n]]


def gold_utterances(folder: Path, index: dict, speakers: set[str], model, limit: int) -> list:
    utts = []
    for e in index["utterances"]:
        if e["speaker"] in speakers and e["quality"] == "gold" and sum(u.speaker == e["speaker"] for u in utts) < limit:
            u = load_utterance(folder / "utt" / f"{e['id']}.npz")
            u.feats = model.stats.apply(u.feats).astype(np.float32)
            utts.append(u)
    return utts


def clips_of(utts: list, model, n_clips: int, frames: int, rng: np.random.Generator,
             spans: list | None = None) -> list[latent.Clip]:
    """n_clips clips of `frames` frames, spread over the utterances (and so over the speakers)."""
    clips = []
    order = rng.permutation(len(utts))
    for j in range(n_clips):
        u = utts[order[j % len(utts)]]
        n = min(frames, u.n_frames)
        t0 = int(rng.integers(0, max(1, u.n_frames - n)))
        target = torch.from_numpy((rig.face_offsets(u.face_rig[t0:t0 + n]) / model.face_scale).astype(np.float32))
        clips.append(latent.slice_clip(torch.from_numpy(u.feats), torch.from_numpy(u.windows).long(), t0, target))
        if spans is not None:
            spans.append((u, t0, n))
    return clips


def restyled(corpus: Path, utts: list, styles: list) -> list:
    """The utterances with their phones re-performed in the given Styles (one per utterance, in turn)."""
    from dataclasses import replace

    from voice2face.core.performance import frame_loudness, perform
    out = []
    for i, u in enumerate(utts):
        data = np.load(corpus / "utt" / f"{u.uid}.npz", allow_pickle=False)
        segs = [(float(a), float(b), str(p)) for a, b, p in zip(data["phones_start"], data["phones_end"], data["phones"])]
        loud = frame_loudness(load_audio(corpus / "utt" / f"{u.uid}.wav"), u.n_frames)
        out.append(replace(u, face_rig=perform(segs, u.n_frames, styles[i % len(styles)], loud)[0]))
    return out


def fit_correction(model, corpus: Path, spans: list, z: np.ndarray) -> latent.RigCorrection:
    """Rig correction from the generations with z to the clips' targets."""
    gen, target, faces = [], [], {}
    for u, t0, n in spans:
        if u.uid not in faces:
            faces[u.uid] = generate(model, load_audio(corpus / "utt" / f"{u.uid}.wav"), z).face
        gen.append(faces[u.uid][t0:t0 + n])
        target.append(u.face_rig[t0:t0 + n])
    return latent.fit_rig_correction(gen, target)


def signature(face: np.ndarray) -> dict[str, float]:
    """The channels a style shows in: smile, jaw range, lip articulation."""
    moving = [JAW] + LIPS
    spread = np.percentile(face[:, moving], 95, axis=0) - np.percentile(face[:, moving], 5, axis=0)
    return {"smile": float(face[:, SMILE].mean()),
            "jaw_range": float(spread[0]),
            "motion": float(spread.mean())}  # jaw and lip shapes: what articulation and jaw range scale


EXPECT = {"smiling": ("smile", +1), "articulate": ("motion", +1), "relaxed": ("motion", -1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=ROOT / "weights_io" / "bundled")
    ap.add_argument("--corpus", type=Path, default=next((c for c in CORPORA if (c / "index.json").exists()), CORPORA[0]))
    ap.add_argument("--styles", default="articulate,relaxed,smiling")
    ap.add_argument("--speakers", type=int, default=3, help="speakers per style")
    ap.add_argument("--clips", type=int, default=24, help="clips per style")
    ap.add_argument("--frames", type=int, default=30, help="frames per clip (30 fps)")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--neutral", action="store_true", help="recompute 'neutral' from neutral held-out speakers")
    ap.add_argument("--no-correction", action="store_true", help="latents only, no rig corrections")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dry-run", action="store_true", help="optimize and check, but do not write the manifest")
    args = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    model = load_bundle(args.bundle)
    index = json.loads((args.corpus / "index.json").read_text())
    print(f"model {args.bundle} (fingerprint {model_fingerprint(model)}), corpus {args.corpus}")
    rng = np.random.default_rng(args.seed)
    kinds = [k for k in args.styles.split(",") if k]
    if args.neutral:
        kinds = ["neutral"] + kinds
    from voice2face.core.performance import Style
    new: dict[str, np.ndarray] = {}
    corrections: dict[str, latent.RigCorrection] = dict(getattr(model, "preset_corrections", {}))
    info: dict[str, dict] = {}
    voices = list(index["split"].get("val_neutral", []))
    ref_voices, check_voices = voices[0::2], voices[1::2]
    if not ref_voices or not check_voices:
        raise SystemExit(f"{args.corpus}: needs held-out neutral voices (split.val_neutral) for references and checks")
    voice_utts = gold_utterances(args.corpus, index, set(ref_voices), model, limit=4)
    print(f"reference voices (held out, neutral): {', '.join(ref_voices)}; check voices: {', '.join(check_voices)}")
    for kind in kinds:
        speakers = [] if kind == "neutral" else pick_speakers(index, kind, args.speakers)
        if kind != "neutral" and not speakers:
            raise SystemExit(f"no corpus speaker shows the style '{kind}'")
        styles = [Style(**index["speakers"][sp]["style"]) for sp in speakers] or [Style.neutral()]
        utts = restyled(args.corpus, voice_utts, styles)
        spans: list = []
        clips = clips_of(utts, model, args.clips, args.frames, rng, spans)
        t0 = time.perf_counter()
        res = latent.optimize_latent(model.face, clips, steps=args.steps, lr=args.lr)
        secs = time.perf_counter() - t0
        if args.no_correction:
            corrections.pop(kind, None)
        else:
            corrections[kind] = fit_correction(model, args.corpus, spans, res.z)
        n = sum(len(c.target) for c in clips)
        styles = {s: {k: round(v, 3) for k, v in index["speakers"][s]["style"].items()
                      if k in ("articulation", "jaw_range", "smile_bias")} for s in speakers}
        print(f"{kind:10s} styles of {', '.join(speakers) or 'neutral'}: {len(clips)} clips, {n / 30:.1f} s; "
              f"MSE {res.mse_zero:.4f} (z=0) -> {res.mse_after:.4f} in {secs:.1f} s")
        new[kind] = res.z
        info[kind] = {"speakers": styles, "clips": len(clips), "seconds_of_reference": round(n / 30, 1),
                      "mse_z0": res.mse_zero, "mse_optimized": res.mse_after, "steps": args.steps,
                      "correction": kind in corrections}
        if kind in corrections:
            c = corrections[kind]
            top = np.argsort(-np.abs(c.bias) - np.abs(c.gain - 1))[:4]
            print("           rig correction: " + ", ".join(
                f"{channels.FACE_CHANNELS[i]} x{c.gain[i]:.2f}{c.bias[i]:+.3f}" for i in top))
    presets = dict(model.presets)
    presets.update(new)
    ok = check(model, presets, corrections, args.corpus, index, check_voices, [k for k in new if k != "neutral"])
    if not args.dry_run:
        path = args.bundle / MANIFEST
        manifest = json.loads(path.read_text())
        manifest["presets"] = {k: [float(x) for x in v] for k, v in presets.items()}
        manifest["preset_corrections"] = {k: {"gain": [float(x) for x in c.gain], "bias": [float(x) for x in c.bias]}
                                          for k, c in corrections.items() if k in presets}
        manifest.setdefault("training", {})["style_presets"] = info
        tmp = path.with_name(MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=1))
        tmp.replace(path)
        print(f"wrote presets {', '.join(sorted(presets))} into {path}")
    return 0 if ok else 1


def check(model, presets: dict, corrections: dict, corpus: Path, index: dict, voices: list[str],
          kinds: list[str]) -> bool:
    """Signature channels of every preset on unseen audio, against neutral (latent alone, and with the
    rig correction: what Generate delivers)."""
    per_voice: dict[str, int] = {}
    unseen = []
    for e in index["utterances"]:
        if e["speaker"] in voices and per_voice.get(e["speaker"], 0) < 2:
            per_voice[e["speaker"]] = per_voice.get(e["speaker"], 0) + 1
            unseen.append(e)
    audio = [load_audio(corpus / "utt" / f"{e['id']}.wav") for e in unseen] + [load_audio(ROOT / "samples" / "sample_line.wav")]
    print(f"check on unseen audio ({len(audio) - 1} lines of {len(per_voice)} other held-out voices + the sample line):")

    def sig(name, corrected):
        c = corrections.get(name) if corrected else None
        faces = [generate(model, a, presets.get(name)).face for a in audio]
        return signature(np.concatenate([c.apply(f) if c is not None else f for f in faces]))

    base = sig("neutral", True)
    print(f"  {'preset':22s} " + "  ".join(f"{k:>16s}" for k in base))
    print(f"  {'neutral':22s} " + "  ".join(f"{v:16.4f}" for v in base.values()))
    ok = True
    for kind in kinds:
        for corrected in ((False, True) if kind in corrections else (False,)):
            s = sig(kind, corrected)
            label = f"{kind} ({'z + correction' if corrected else 'z only'})"
            print(f"  {label:22s} " + "  ".join(f"{v:8.4f} ({v - base[k]:+.3f})" for k, v in s.items()))
            if kind in EXPECT:
                key, sign = EXPECT[kind]
                moved = (s[key] - base[key]) * sign
                if corrected or kind not in corrections:
                    ok &= moved > 0
                print(f"    {key} moves {'the right way' if moved > 0 else 'THE WRONG WAY'} vs neutral")
    return ok


if __name__ == "__main__":
    sys.exit(main())
