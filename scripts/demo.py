"""Demo: the template head speaks the bundled sample line.

    ./dev demo [--out out/demo] [--fps 24] [--presets neutral,smiling] [--lip-seals ENGLISH_WORDS] [--transcript]
               [--gltf avatar.glb --head Wolf3D_Head]
    blender --background --python scripts/demo.py -- [--out out/demo] [--fps 24]

Builds a scene with the template head, adds samples/sample_line.wav as a sound strip, runs
Generate Lip Sync (with --transcript, the line's text in the strip's Transcript field), saves a
.blend, and writes a contact sheet and a curve plot. With --presets A,B it also renders the
same line in two style presets side by side (contact_sheet_presets.png: each picked frame in A,
then in B). With --gltf FILE --head OBJECT it animates that head of an imported glTF character
instead of the template head. contact_sheet_profile.png shows a few of the frames from the side.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"


sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ itself, also under `blender --python`
from checkout import import_checkout  # noqa: E402

import_checkout()


def import_addon():
    """Register this checkout's add-on (imported as `voice2face`, Blender's name for it)."""
    import voice2face
    voice2face.register()
    return voice2face


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "demo")
    ap.add_argument("--fps", type=int, default=24, help="scene frame rate (the model runs at 30 and is retimed)")
    ap.add_argument("--presets", default="", help="two style presets to render side by side, e.g. neutral,smiling")
    ap.add_argument("--lip-seals", default="", choices=("", "NONE", "ENGLISH_WORDS"),
                    help="the sidebar's Lip Seals: NONE (Model Alone) or ENGLISH_WORDS (English); default: the "
                         "add-on's default")
    ap.add_argument("--transcript", action="store_true",
                    help="type the sample line's text into the strip's Transcript field before generating")
    ap.add_argument("--gltf", type=Path, help="a glTF character (.glb/.gltf) to animate instead of the template head")
    ap.add_argument("--head", default="", help="with --gltf: the name of its head mesh object")
    args = ap.parse_args(argv)
    if bool(args.gltf) != bool(args.head):
        ap.error("--gltf and --head go together, e.g. --gltf avatar.glb --head Wolf3D_Head")
    compare = [p for p in args.presets.split(",") if p]
    if compare and len(compare) != 2:
        ap.error("--presets takes two preset names, e.g. --presets neutral,smiling")
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-demo-blender-"))
    import bpy
    import_addon()
    from voice2face.core.head import channels
    from voice2face.operators import keying, targets
    from voice2face.scripts import preview

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = args.fps, 1.0
    if args.gltf:
        bpy.ops.import_scene.gltf(filepath=str(args.gltf))
        head = bpy.data.objects.get(args.head)
        if head is None or head.type != "MESH":
            raise SystemExit(f"{args.gltf} has no mesh object '{args.head}': "
                             f"{', '.join(o.name for o in bpy.data.objects if o.type == 'MESH')}")
        scene.voice2face.head = head
    else:
        bpy.ops.voice2face.add_template_head()
        head = bpy.context.view_layer.objects.active
    se = scene.sequence_editor_create()
    start = 1
    strip = se.strips.new_sound("sample_line", str(SAMPLE), 1, start)
    se.active_strip = strip
    if args.lip_seals:
        scene.voice2face.lip_seals = args.lip_seals
    if args.transcript:
        strip.voice2face_transcript = json.loads(SAMPLE.with_suffix(".json").read_text())["text"]
    scene.frame_start, scene.frame_end = strip.frame_final_start, strip.frame_final_end - 1
    with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
        bpy.ops.voice2face.generate_lipsync()
    args.out.mkdir(parents=True, exist_ok=True)
    blend = args.out / "demo.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    print(f"scene saved: {blend}")

    phones = json.loads(SAMPLE.with_suffix(".json").read_text())["phones"]
    character = targets.character_from(scene.voice2face, bpy.context)
    frames = list(range(strip.frame_final_start, strip.frame_final_end))
    curves = read_channels(keying, targets, character, frames)
    text = json.loads(SAMPLE.with_suffix(".json").read_text())["text"]
    plot = preview.curve_plot(frames, curves, phones, start, args.fps, f'"{text}" — rig curves at {args.fps} fps',
                              args.out / "curves.png")
    print(f"curve plot: {plot}")
    preview.setup_camera(scene, head)
    picks = preview.pick_frames(phones, start, args.fps)
    images = preview.render_frames(scene, [f for f, _ in picks])
    sheet = preview.contact_sheet(images, [f"f{f} /{p}/" for f, p in picks],
                                  f'"{text}" ({args.fps} fps; /p b m/ in red)', args.out / "contact_sheet.png")
    print(f"contact sheet: {sheet}")
    preview.setup_camera(scene, head, "PROFILE")
    side = picks[::max(1, len(picks) // 8)][:8]
    sheet = preview.contact_sheet(preview.render_frames(scene, [f for f, _ in side]), [f"f{f} /{p}/" for f, p in side],
                                  f'"{text}" from the side', args.out / "contact_sheet_profile.png")
    print(f"profile sheet: {sheet}")
    preview.setup_camera(scene, head, "FRONT")
    if compare:
        print(f"presets side by side: {side_by_side(scene, head, strip, compare, picks, text, args, keying, targets)}")
    missing = [c for c in channels.FACE_CHANNELS if c not in curves]
    return 1 if missing and not args.gltf else 0


def side_by_side(scene, head, strip, names, picks, text, args, keying, targets) -> Path:
    """The same line generated in two style presets; each picked frame rendered in both, next to each other."""
    import bpy
    import numpy as np
    from voice2face.operators.settings import preset_names
    from voice2face.scripts import preview
    settings = scene.voice2face
    unknown = [n for n in names if n not in preset_names(settings)]
    if unknown:
        raise SystemExit(f"unknown preset(s) {', '.join(unknown)}; the model has: {', '.join(preset_names(settings))}")
    picks = picks[::2]  # two renders per frame: keep the sheet (and the render time) the size of the default one
    renders, stats = [], []
    frames = list(range(strip.frame_final_start, strip.frame_final_end))
    character = targets.character_from(settings, bpy.context)
    for name in names:
        settings.style_name = name
        with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
            bpy.ops.voice2face.generate_lipsync(strip=strip.name)
        curves = read_channels(keying, targets, character, frames)
        smile = float(np.mean([curves[c].mean() for c in ("mouthSmileLeft", "mouthSmileRight") if c in curves]))
        jaw = curves.get("jawOpen", np.zeros(1))
        stats.append(f"{name}: smile {smile:.3f}, jaw p95 {np.percentile(jaw, 95):.3f}")
        renders.append(preview.render_frames(scene, [f for f, _ in picks]))
    images, labels = [], []
    for i, (f, p) in enumerate(picks):
        for name, imgs in zip(names, renders):
            images.append(imgs[i])
            labels.append(f"f{f} /{p}/ {name}")
    print("  " + "; ".join(stats))
    return preview.contact_sheet(images, labels, f'"{text}": {names[0]} | {names[1]} ({"; ".join(stats)})',
                                 args.out / "contact_sheet_presets.png", cols=8)


def read_channels(keying, targets, character, frames) -> dict:
    """Channel name -> keyed values at `frames`, read back from the generated Action."""
    chans, _ = targets.resolve_targets(character)
    cache: dict = {}
    out = {}
    for t in chans:
        if t.idb.as_pointer() not in cache:
            cache[t.idb.as_pointer()] = keying.read_curves(t.idb, frames)
        values = cache[t.idb.as_pointer()].get((t.data_path, t.index))
        if values is not None:
            out[t.channel] = values / t.scale
    return out


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.exit(main(argv))
