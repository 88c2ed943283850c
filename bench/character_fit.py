"""Fit to Character on a real third-party avatar: the figures issue 24 asks for.

    python bench/character_fit.py [--sheet out.png] [--quick]

Imports tests/data/heads/RPM_Template_Mesh_XR.glb (the shared avatar) with Blender's glTF importer (as a user
would), fits it once with `voice2face.fit_character`, builds a viseme-only variant from its ARKit
keys (15 Oculus visemes, ARKit keys removed) and fits that, fits the template head, then speaks
the `real` eval set (pocketsphinx-testdata English) and samples/sample_line.wav through the
bundled model and scores every head on the aligned phones with the inner-lip gap at its lip
landmarks (signed, along the head's mouth-frame up axis; negative = the lips cross):

- transcript typed: share of /p b m/ frames with |gap| <= 1 mm (vs the template head keyed by name);
- default settings (the model alone): agreement of closed frames (gap <= 1 mm) with the
  template head over speech frames;
- worst crossing (mm), median gap on open vowels (mm), worst channel saturation (share of frames
  at the far end of a control's range).
Then renders a Workbench contact sheet (front + profile) of the fitted avatar on the sample line.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-bench-blender-"))

import bpy  # noqa: E402

import voice2face  # noqa: E402
from voice2face.bench import eval_sets  # noqa: E402
from voice2face.core.head.channels import FACE_CHANNELS  # noqa: E402
from voice2face.core.runtime import character_fit as cf  # noqa: E402
from voice2face.core.runtime.lines import line_curves  # noqa: E402
from voice2face.core.runtime.phones import BILABIALS, is_silence, normalize  # noqa: E402
from voice2face.weights_io.bundle import BUNDLED, cached_bundle  # noqa: E402
from voice2face.weights_io.presets import choose_style  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
AVATAR = ROOT / "tests" / "data" / "heads" / "RPM_Template_Mesh_XR.glb"  # MIT, Ready Player Me; LICENSE.md beside it
OPEN_VOWELS = frozenset({"aa", "ae", "ah", "ao", "aw", "ay"})
MEET_MM = 1.0
# Oculus visemes as fixed mixes of ARKit keys (a common conversion; sil is the rest pose)
VISEMES = {
    "viseme_sil": {},
    "viseme_PP": {"mouthPressLeft": 0.45, "mouthPressRight": 0.45, "mouthRollLower": 0.15, "mouthRollUpper": 0.1},
    "viseme_FF": {"mouthRollLower": 0.6, "mouthUpperUpLeft": 0.2, "mouthUpperUpRight": 0.2, "jawOpen": 0.05},
    "viseme_TH": {"jawOpen": 0.15, "mouthStretchLeft": 0.05, "mouthStretchRight": 0.05},
    "viseme_DD": {"jawOpen": 0.2, "mouthStretchLeft": 0.15, "mouthStretchRight": 0.15},
    "viseme_kk": {"jawOpen": 0.25, "mouthStretchLeft": 0.2, "mouthStretchRight": 0.2},
    "viseme_CH": {"jawOpen": 0.15, "mouthFunnel": 0.5, "mouthPucker": 0.2},
    "viseme_SS": {"jawOpen": 0.08, "mouthStretchLeft": 0.3, "mouthStretchRight": 0.3, "mouthSmileLeft": 0.15,
                  "mouthSmileRight": 0.15},
    "viseme_nn": {"jawOpen": 0.15, "mouthStretchLeft": 0.1, "mouthStretchRight": 0.1},
    "viseme_RR": {"jawOpen": 0.15, "mouthPucker": 0.35, "mouthFunnel": 0.2},
    "viseme_aa": {"jawOpen": 0.6},
    "viseme_E": {"jawOpen": 0.35, "mouthSmileLeft": 0.3, "mouthSmileRight": 0.3, "mouthStretchLeft": 0.2,
                 "mouthStretchRight": 0.2},
    "viseme_I": {"jawOpen": 0.2, "mouthSmileLeft": 0.4, "mouthSmileRight": 0.4, "mouthStretchLeft": 0.3,
                 "mouthStretchRight": 0.3},
    "viseme_O": {"jawOpen": 0.4, "mouthFunnel": 0.6, "mouthPucker": 0.2},
    "viseme_U": {"jawOpen": 0.15, "mouthPucker": 0.8, "mouthFunnel": 0.3},
}


# ------------------------------------------------------------------------------ scenes

def fresh_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not hasattr(bpy.types.Scene, "voice2face"):
        voice2face.register()


def select_only(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def import_avatar() -> bpy.types.Object:
    bpy.ops.import_scene.gltf(filepath=str(AVATAR))
    return bpy.data.objects["Wolf3D_Head"]


def make_viseme_only(head: bpy.types.Object) -> None:
    """Replace the head's ARKit keys by 15 viseme keys, each a fixed mix of them."""
    keys = head.data.shape_keys
    n = len(head.data.vertices)

    def co(kb):
        a = np.empty(3 * n, np.float32)
        kb.data.foreach_get("co", a)
        return a.reshape(n, 3)

    basis = co(keys.reference_key)
    arkit = {kb.name: co(kb) - basis for kb in keys.key_blocks if kb != keys.reference_key}
    for name, mix in VISEMES.items():
        kb = head.shape_key_add(name=name, from_mix=False)
        pos = basis + sum((w * arkit[k] for k, w in mix.items()), np.zeros_like(basis))
        kb.data.foreach_set("co", pos.astype(np.float32).ravel())
    for name in arkit:
        head.shape_key_remove(keys.key_blocks[name])


def fit_head(head):
    from voice2face.operators import character
    select_only(head)
    t0 = time.perf_counter()
    res = bpy.ops.voice2face.fit_character()
    seconds = time.perf_counter() - t0
    assert res == {"FINISHED"}, res
    return character.stored_fit(head), seconds


# ------------------------------------------------------------------------------ lines

def lines(quick: bool) -> list[dict]:
    items = eval_sets.load("real")
    out = [dict(id=it.id, samples=it.samples, phones=it.phones, text=it.text) for it in items]
    doc = json.loads((ROOT / "samples" / "sample_line.json").read_text())
    samples = eval_sets.audio.load_audio(ROOT / "samples" / "sample_line.wav")
    out.append(dict(id="sample_line", samples=samples, text=doc["text"],
                    phones=[(p["start"], p["end"], normalize(p["phone"])) for p in doc["phones"]]))
    return out[:3] + out[-1:] if quick else out


def frame_labels(phones, n: int) -> np.ndarray:
    t = np.arange(n) / 30.0
    lab = np.full(n, "pau", object)
    for s, e, p in phones:
        lab[(t >= s) & (t < e)] = p
    return lab


def template_curves(model, style, line, transcript: bool) -> np.ndarray:
    """Template face channels as Generate Lip Sync makes them (the lead's use case, style applied)."""
    values = line_curves(model, line["samples"], style, transcript=line["text"] if transcript else None)
    return np.asarray(values[:, :len(FACE_CHANNELS)], np.float64)


# ------------------------------------------------------------------------------ scoring

def saturation(values: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Per control, the share of frames within 1% of the far end of its range."""
    lo, hi = ranges[:, 0], ranges[:, 1]
    far = np.where(np.abs(hi) >= np.abs(lo), hi, lo)
    return (np.abs(values - far) <= 0.01 * np.abs(far - np.clip(0, lo, hi)).clip(1e-9)).mean(0)


def score(name, gaps_t, gaps_d, gaps_t_tmpl, gaps_d_tmpl, labels, sats, control_names) -> dict:
    lab = np.concatenate(labels)
    gt, gd = np.concatenate(gaps_t), np.concatenate(gaps_d)
    bil = np.isin(lab, list(BILABIALS))
    speech = ~np.array([is_silence(p) for p in lab])
    vow = np.isin(lab, list(OPEN_VOWELS))
    closed_d = gd <= MEET_MM
    closed_tmpl = np.concatenate(gaps_d_tmpl) <= MEET_MM
    return dict(
        head=name,
        meet_bilabial=float((np.abs(gt[bil]) <= MEET_MM).mean()),
        meet_bilabial_template=float((np.abs(np.concatenate(gaps_t_tmpl)[bil]) <= MEET_MM).mean()),
        agree_default=float((closed_d[speech] == closed_tmpl[speech]).mean()),
        worst_cross_mm=float(max(0.0, -gt.min(), -gd.min())),
        open_vowel_median_mm=float(np.median(gd[vow])),
        open_vowel_median_transcript_mm=float(np.median(gt[vow])),
        saturation=float(np.max(sat_all := np.average(np.stack([s_ for s_, _ in sats]), axis=0,
                                                      weights=[n_ for _, n_ in sats]))),
        saturated=control_names[int(np.argmax(sat_all))],
        saturation_worst_line=float(max(s_.max() for s_, _ in sats)),
        frames=int(len(lab)), bilabial_frames=int(bil.sum()), speech_frames=int(speech.sum()))


def run_head(name, fit, model, style, all_lines, tmpl_cache) -> dict:
    tc = cf.template_carrier()
    gaps_t, gaps_d, gt_t, gt_d, labels, sats = [], [], [], [], [], []
    for line in all_lines:
        for transcript, dst, dst_t in ((True, gaps_t, gt_t), (False, gaps_d, gt_d)):
            key = (line["id"], transcript)
            if key not in tmpl_cache:
                tmpl_cache[key] = template_curves(model, style, line, transcript)
            face = tmpl_cache[key]
            tmpl_gap = tc.gap_m(face) * 1000.0
            dst_t.append(tmpl_gap)
            if fit is None:  # the template head keyed by name: its own channel values
                dst.append(tmpl_gap)
                ranges = np.tile([0.0, 1.0], (face.shape[1], 1))
                sats.append((saturation(face, ranges), len(face)))
                names = list(FACE_CHANNELS)
            else:
                ctrl = fit.controls_for_template(face)
                dst.append(fit.gap_m(ctrl) * 1000.0)
                sats.append((saturation(ctrl, fit.rig.ranges), len(ctrl)))
                names = [n.split(":", 1)[1] for n in fit.rig.control_names]
        labels.append(frame_labels(line["phones"], len(gaps_t[-1])))
    return score(name, gaps_t, gaps_d, gt_t, gt_d, labels, sats, names)


def compare_solvers(fit, all_lines, cache, sigmas_fit=None) -> list[str]:
    """Mesh2Rig alone vs bounded least squares alone vs both, on the carried speech of every line."""
    from voice2face.core.runtime.character_fit import solve_controls
    tc = cf.template_carrier()
    face = np.concatenate([cache[(x["id"], t)] for x in all_lines for t in (True, False)])
    target = fit.carry(tc.features(face))
    mm = fit.frame.scale * fit.rig.unit_m * 1000.0
    out = []
    zeros = np.zeros((len(target), fit.rig.n_controls))
    for name, run in (("Mesh2Rig alone", lambda: fit.predict(target)),
                      ("bounded LSQ alone (from rest)", lambda: solve_controls(
                          fit.rig, fit.landmarks, fit.frame, fit.rest, target, zeros, fit.solve_prior * 1e-3, fit.solve_steps)),
                      ("Mesh2Rig + bounded LSQ (kept)", lambda: fit.solve(target))):
        t0 = time.perf_counter()
        ctrl = run()
        sec = time.perf_counter() - t0
        got = cf.features(fit.points(ctrl), fit.rest, fit.frame)
        lm_err = np.linalg.norm((got - target)[:, :-3].reshape(len(got), -1, 3), axis=-1).mean() * mm
        gap_err = np.abs(got[:, -3] - target[:, -3]) * mm
        active = (np.abs(ctrl) > 0.02 * np.abs(fit.rig.ranges).max(1)).sum(1).mean()
        out.append(f"  {name:32s} landmarks {lm_err:.2f} mm, lip gap |err| mean {gap_err.mean():.3f} / max "
                   f"{gap_err.max():.2f} mm, {active:.1f} controls active per frame, {sec:.2f} s for {len(target)} frames")
    return out


# ------------------------------------------------------------------------------ contact sheet

def contact_sheet(head, fit, model, style, line, out: Path) -> list[str]:
    from PIL import Image, ImageDraw

    from voice2face.operators import character
    face = template_curves(model, style, line, True)
    ctrl = fit.controls_for_template(face)
    gap = fit.gap_m(ctrl) * 1000
    lab = frame_labels(line["phones"], len(face))
    picks = []
    for s, e, p in line["phones"]:
        f = int(round(0.5 * (s + e) * 30))
        if p in BILABIALS and f < len(face):
            picks.append((f, p))
    picks = picks[:5]
    vow = [int(round(0.5 * (s + e) * 30)) for s, e, p in line["phones"] if p in OPEN_VOWELS]
    picks += [(f, lab[f]) for f in vow[:3] if f < len(face)]
    picks.append((1, "silence"))
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "MATERIAL"
    scene.render.resolution_x = scene.render.resolution_y = 300
    origin = np.array(head.matrix_world) @ np.append(fit.frame.origin, 1.0)  # mouth centre in world space (rest)
    cam_data = bpy.data.cameras.new("sheet")
    cam_data.lens = 85
    cam = bpy.data.objects.new("sheet", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    objs = [head] + character.shared_key_objects(head, fit.rig.key_names)
    tiles, captions = [], []
    tmp = Path(tempfile.mkdtemp(prefix="v2f-sheet-"))
    for f, p in picks:
        for kb_obj in objs:
            for kb in kb_obj.data.shape_keys.key_blocks:
                kb.value = 0.0
        for i, name in enumerate(fit.rig.key_names):
            for kb_obj in objs:
                kbs = kb_obj.data.shape_keys.key_blocks
                if name in kbs:
                    kbs[name].value = float(ctrl[f, i])
        row = []
        for view, (offset, rot) in (("front", ((0, -0.35, 0.0), (np.pi / 2, 0, 0))),
                                    ("profile", ((0.35, 0.0, 0.0), (np.pi / 2, 0, np.pi / 2)))):
            cam.location = (origin[:3] + np.array(offset)).tolist()
            cam.rotation_euler = rot
            path = tmp / f"{f}_{view}.png"
            scene.render.filepath = str(path)
            bpy.ops.render.render(write_still=True)
            row.append(Image.open(path).convert("RGB"))
        tiles.append(row)
        captions.append(f"f{f} /{p}/ gap {gap[f]:+.1f} mm")
    w, h = 300, 300
    sheet = Image.new("RGB", (2 * w, (h + 18) * len(tiles)), "white")
    draw = ImageDraw.Draw(sheet)
    for r, (row, cap) in enumerate(zip(tiles, captions)):
        for c, im in enumerate(row):
            sheet.paste(im, (c * w, r * (h + 18) + 18))
        draw.text((4, r * (h + 18) + 3), cap, fill="black")
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    return captions


def teeth_follow_jaw(head: bpy.types.Object) -> str:
    """Generate Lip Sync on the fitted head for the sample line, as a user clicks it, and compare the jawOpen
    keyed on each mesh that shares the head's keys (teeth, beard) with the head's own."""
    from bpy_extras import anim_utils

    scene = bpy.context.scene
    se = scene.sequence_editor_create()
    se.active_strip = se.strips.new_sound("sample_line", str(ROOT / "samples" / "sample_line.wav"), 1, 1)
    select_only(head)
    with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
        bpy.ops.voice2face.generate_lipsync()

    def jaw(obj):
        ad = obj.data.shape_keys.animation_data
        cb = anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot) if ad and ad.action else None
        fc = cb.fcurves.find('key_blocks["jawOpen"].value') if cb else None
        if fc is None:
            return None
        co = np.empty(2 * len(fc.keyframe_points), np.float32)
        fc.keyframe_points.foreach_get("co", co)
        return co[1::2]

    own = jaw(head)
    out = []
    for obj in bpy.data.objects:
        keys = obj.data.shape_keys if obj.type == "MESH" and obj is not head else None
        if keys is not None and "jawOpen" in keys.key_blocks:
            theirs = jaw(obj)
            out.append(f"{obj.name} " + ("not keyed" if theirs is None else
                                         f"max |jawOpen - head's| {float(np.abs(theirs - own).max()):.1e}"))
    return (f"{len(own)} frames, head jawOpen up to {float(own.max()):.2f}; " + "; ".join(out))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sheet", default=str(ROOT / "data" / "character_fit_sheet.png"))
    ap.add_argument("--quick", action="store_true", help="3 real clips + the sample line")
    ap.add_argument("--heads", default="template,avatar,visemes", help="which heads to fit and score")
    ap.add_argument("--sigma-sweep", action="store_true", help="also refit the avatar at sigma 0, 0.05, 0.3")
    args = ap.parse_args(argv)
    model = cached_bundle(BUNDLED)
    style = choose_style(model, "neutral")
    all_lines = lines(args.quick)
    cache, rows, fits = {}, [], []

    heads = set(args.heads.split(","))
    solvers, sweep, captions, teeth = [], [], [], ""
    fresh_scene()
    rows.append(run_head("template head, keyed by name (today)", None, model, style, all_lines, cache))
    if "template" in heads:
        bpy.ops.voice2face.add_template_head()
        fit, sec = fit_head(bpy.context.scene.objects["V2F_Head"])
        fits.append(("template head, fitted", fit, sec))
        rows.append(run_head("template head, fitted", fit, model, style, all_lines, cache))
    if "avatar" in heads:
        fresh_scene()
        head = import_avatar()
        fit, sec = fit_head(head)
        fits.append(("RPM avatar (52 ARKit keys)", fit, sec))
        rows.append(run_head("RPM avatar, fitted", fit, model, style, all_lines, cache))
        solvers = compare_solvers(fit, all_lines, cache)
        if args.sigma_sweep:
            from voice2face.core.runtime.character_mesh2rig import fit_character
            from voice2face.operators import character as character_op
            rig_model, _ = character_op.gather_rig(bpy.context, head)
            lm = character_op.landmarks_for(rig_model, head)
            for sigma in (0.0, 0.05, 0.3):
                f_s = fit_character(rig_model, lm, sigma=sigma)
                r = run_head(f"sigma {sigma:g}", f_s, model, style, all_lines, cache)
                sweep.append(f"  sigma {sigma:<4g} held-out {f_s.report.held_out_mm:.2f} mm (MLP alone "
                             f"{f_s.report.mlp_only_mm:.2f}), carried speech {f_s.report.transfer_mm:.2f} mm; lines: "
                             f"meet {r['meet_bilabial']:.3f}, agree {r['agree_default']:.3f}, worst cross "
                             f"{r['worst_cross_mm']:.2f} mm")
        captions = contact_sheet(head, fit, model, style, all_lines[-1], Path(args.sheet))
        teeth = teeth_follow_jaw(head)
    if "visemes" in heads:
        fresh_scene()
        head = import_avatar()
        make_viseme_only(head)
        vfit, sec = fit_head(head)
        fits.append(("RPM avatar, viseme-only (15 keys)", vfit, sec))
        rows.append(run_head("RPM avatar viseme-only, fitted", vfit, model, style, all_lines, cache))

    print(f"\nLines: {len(all_lines)} ({', '.join(x['id'] for x in all_lines)}); 30 fps frames scored")
    print("\nFits (on this machine):")
    for name, f, sec in fits:
        r = f.report
        print(f"  {name:36s} {sec:5.1f} s  {len(r.controls):2d} mouth controls, {r.samples} samples, sigma {r.sigma:g}, "
              f"held-out {r.held_out_mm:.2f} mm (MLP alone {r.mlp_only_mm:.2f}), gap {r.held_out_gap_mm:.2f} mm, "
              f"carried speech {r.transfer_mm:.2f} mm (gap {r.transfer_gap_mm:.2f} mm); mouth width "
              f"{f.frame.scale * f.rig.unit_m * 1000:.1f} mm")
    print("\n  head                                   meet p/b/m (transcript) [template]  agree closed (default)  "
          "worst cross  open-vowel median (default / transcript)  worst saturation")
    for r in rows:
        print(f"  {r['head']:38s} {r['meet_bilabial']:6.3f} [{r['meet_bilabial_template']:.3f}]"
              f"{'':18s}{r['agree_default']:6.3f}{'':16s}{r['worst_cross_mm']:5.2f} mm   "
              f"{r['open_vowel_median_mm']:5.1f} / {r['open_vowel_median_transcript_mm']:5.1f} mm{'':22s}"
              f"{r['saturation']:.3f} ({r['saturated']}; worst line {r['saturation_worst_line']:.3f})")
    print(f"\n  frames {rows[0]['frames']}, /p b m/ frames {rows[0]['bilabial_frames']}, speech frames "
          f"{rows[0]['speech_frames']}")
    print("\nSolvers on the avatar, all lines' carried motion (both settings):")
    print("\n".join(solvers))
    if sweep:
        print("\nInput noise sigma of the avatar's Mesh2Rig (each a fresh fit):")
        print("\n".join(sweep))
    if teeth:
        print(f"\nTeeth follow the jaw (the fitted avatar, Generate Lip Sync on the sample line): {teeth}")
    print(f"\nContact sheet {args.sheet}:")
    for c in captions:
        print(f"  {c}")


if __name__ == "__main__":
    main()
