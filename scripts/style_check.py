"""Printed check of Optimize Style, through Blender as an artist would use it (headless).

    OMP_NUM_THREADS=1 .venv/bin/python scripts/style_check.py [--seconds 20] [--smile 0.3] [--steps 120]

Builds the template head, generates ~20 s of lines (corpus gold utterances when the corpus is
there, else the sample line repeated), raises mouthSmileLeft/Right by --smile in every keyed
Action as an artist would in the Graph Editor, adds each line as a reference (one click each),
runs voice2face.optimize_style and times it, then generates *unseen* lines (held-out speakers, or
the second half of the sample line) with the new preset and with "neutral" and prints the smile
and jaw signature of both. Exit status 1 when the smile does not move up or the MSE does not drop.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "data" / "train" / "corpus"  # where ./dev train puts it


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of reference lines")
    ap.add_argument("--smile", type=float, default=0.3, help="added to the smile curves of the references")
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--corpus", type=Path, default=CORPUS if (CORPUS / "index.json").exists() else None)
    args = ap.parse_args(argv)
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-style-blender-"))
    import torch
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    import bpy
    from voice2face.scripts.demo import import_addon
    import_addon()
    from voice2face.core.head import channels
    from voice2face.operators.style_refs import action_channelbags, face_fcurves

    refs, unseen = pick_audio(args.corpus, args.seconds)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    bpy.ops.voice2face.add_template_head()
    head = bpy.context.view_layer.objects.active
    se = scene.sequence_editor_create()
    ctx = dict(object=head, active_object=head, selected_objects=[head])
    settings = scene.voice2face
    start = 1
    for i, path in enumerate(refs):
        strip = se.strips.new_sound(f"ref{i}", str(path), 1 + i % 3, start)
        se.active_strip = strip
        with bpy.context.temp_override(**ctx):
            bpy.ops.voice2face.generate_lipsync()
        act = head.data.shape_keys.animation_data.action
        for cb in action_channelbags(act):
            for fc in cb.fcurves:
                if fc.data_path in ('key_blocks["mouthSmileLeft"].value', 'key_blocks["mouthSmileRight"].value'):
                    for kp in fc.keyframe_points:
                        kp.co[1] = min(1.0, kp.co[1] + args.smile)
                        kp.handle_left[1] = kp.handle_right[1] = kp.co[1]
                    fc.update()
        scene.frame_current = strip.frame_final_start + 1
        with bpy.context.temp_override(**ctx):
            bpy.ops.voice2face.add_reference()
        act.use_fake_user = True
        start = strip.frame_final_end + 10
    n_frames = sum(r.frame_end - r.frame_start + 1 for r in settings.references)
    print(f"{len(settings.references)} references, {n_frames} frames ({n_frames / 30:.1f} s), smile +{args.smile}")
    t0 = time.perf_counter()
    with bpy.context.temp_override(**ctx):
        bpy.ops.voice2face.optimize_style(name="smiley", steps=args.steps)
    seconds = time.perf_counter() - t0
    preset = settings.scene_presets["smiley"]
    settings.style_rig_correction = False  # the paper's latent alone, for comparison
    with bpy.context.temp_override(**ctx):
        bpy.ops.voice2face.optimize_style(name="smiley_z", steps=args.steps)
    print(f"optimize_style: {seconds:.1f} s for {n_frames / 30:.1f} s of references "
          f"(torch threads {torch.get_num_threads()}); MSE {preset.mse_zero:.4f} at z=0 -> {preset.mse_after:.4f}")

    smile = [channels.FACE_CHANNELS.index("mouthSmileLeft"), channels.FACE_CHANNELS.index("mouthSmileRight")]
    jaw = channels.FACE_CHANNELS.index(channels.JAW_CHANNEL)
    results = {}
    for style in ("neutral", "smiley_z", "smiley"):
        settings.style_name = style
        faces = []
        for i, path in enumerate(unseen):
            name = f"unseen{i}"
            if name not in se.strips_all:
                se.strips.new_sound(name, str(path), 4, start)
                start += 400
            with bpy.context.temp_override(**ctx):
                bpy.ops.voice2face.generate_lipsync(strip=name)
            curves = face_fcurves(head.data.shape_keys.animation_data.action, {})
            rig_curves = face_fcurves(settings.rig.animation_data.action, {})
            n = len(next(iter(curves.values()))[0].keyframe_points)
            face = np.zeros((n, len(channels.FACE_CHANNELS)), np.float32)
            for ch, (fc, scale) in {**curves, **rig_curves}.items():
                co = np.empty(2 * n, np.float32)
                fc.keyframe_points.foreach_get("co", co)
                face[:, channels.FACE_CHANNELS.index(ch)] = co[1::2] / scale
            faces.append(face)
        face = np.concatenate(faces)
        results[style] = (face[:, smile].mean(), np.percentile(face[:, jaw], 95))
        print(f"unseen audio ({len(unseen)} lines, {len(face) / 30:.1f} s), style {style:8s}: "
              f"smile {results[style][0]:.3f}, jaw p95 {results[style][1]:.3f}")
    shift = results["smiley"][0] - results["neutral"][0]
    print(f"smile shift on unseen audio: {shift:+.3f} with latent + rig correction, "
          f"{results['smiley_z'][0] - results['neutral'][0]:+.3f} with the latent alone (references: +{args.smile})")
    ok = shift > 0 and preset.mse_after < preset.mse_zero
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


def pick_audio(corpus: Path | None, seconds: float) -> tuple[list[Path], list[Path]]:
    """Reference and unseen wavs: corpus gold lines of training / held-out speakers, else the sample line."""
    if corpus is not None and (corpus / "index.json").exists():
        index = json.loads((corpus / "index.json").read_text())
        val = set(index["split"]["val"])
        refs, total = [], 0.0
        for e in index["utterances"]:
            if e["quality"] == "gold" and e["speaker"] not in val and e.get("lang", "en") == "en" and total < seconds:
                refs.append(corpus / "utt" / f"{e['id']}.wav")
                total += e["duration_s"]
        unseen = [corpus / "utt" / f"{e['id']}.wav" for e in index["utterances"]
                  if e["speaker"] in set(index["split"].get("val_neutral", [])) and e.get("lang") == "en"][:4]
        return refs, unseen
    sample = ROOT / "samples" / "sample_line.wav"
    s, sr = sf.read(sample, dtype="float32")
    tmp = Path(tempfile.mkdtemp(prefix="v2f-style-audio-"))
    cut = int(0.55 * len(s))
    sf.write(tmp / "refs.wav", s[:cut], sr)
    sf.write(tmp / "unseen.wav", s[cut:], sr)
    n = max(1, int(round(seconds / (cut / sr))))
    return [tmp / "refs.wav"] * n, [tmp / "unseen.wav"]


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.exit(main(argv))
