"""Previews a person can look at: a Workbench contact sheet of frames across a line, and a curve plot.

Used by the demo; works in `python` with the bpy module and in `blender --background`.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import bpy
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

BILABIALS = ("p", "b", "m")
BILABIAL_SHADE = "#ffd6d6"
PLOTTED = ("jawOpen", "mouthClose", "mouthPressLeft", "mouthFunnel", "mouthPucker", "mouthSmileLeft",
           "tongueTipUp", "tongueBackUp")


def mouth_landmark(head: bpy.types.Object) -> tuple[np.ndarray, float]:
    """(centre, width) of the head's mouth in world space, from its landmarks.

    The centre is the mean of vertex groups `lip_upper_center`/`lip_lower_center` where the head
    has them, else found from the head's own lip shape keys (through its name map, so `_L/_R`
    names and visemes count) and, without those, from its geometry (core.runtime.landmarks).
    """
    from voice2face.core.runtime import landmarks  # the caller has imported the add-on as `voice2face`
    from voice2face.operators import targets
    mw = np.array(head.matrix_world)
    n = len(head.data.vertices)
    basis = np.empty(3 * n, np.float32)
    head.data.vertices.foreach_get("co", basis)
    basis = basis.reshape(n, 3)
    deltas = []
    keys = head.data.shape_keys
    if keys is not None:
        try:
            plan = targets.plan_keys(targets.Character(head, None, None), check_library=False)
            lips = {r.control for r in plan.rows if r.channel in landmarks.LIP_CHANNELS}
        except LookupError:
            lips = set()
        for kb in keys.key_blocks:
            if kb.name in lips:
                co = np.empty(3 * n, np.float32)
                kb.data.foreach_get("co", co)
                ref = np.empty(3 * n, np.float32)
                kb.relative_key.data.foreach_get("co", ref)
                deltas.append((co - ref).reshape(n, 3))
    world = basis @ mw[:3, :3].T + mw[:3, 3]
    try:
        centre, width = landmarks.mouth_from_deltas(world, [d @ mw[:3, :3].T for d in deltas])
    except ValueError:
        centre, width = landmarks.mouth_from_geometry(world)
    groups = [head.vertex_groups.get(g) for g in ("lip_upper_center", "lip_lower_center")]
    if all(g is not None for g in groups):
        index = {g.index for g in groups}
        lips = [i for i, v in enumerate(head.data.vertices) if any(e.group in index for e in v.groups)]
        if lips:
            centre = world[lips].mean(0)
    return centre, width


def setup_camera(scene, head: bpy.types.Object, view: str = "FRONT", distance: float = 1.0) -> bpy.types.Object:
    """An orthographic close-up centred on the mouth (the head looks toward -Y, Blender's front):
    FRONT looks at it from -Y, PROFILE from the head's left (+X). The frame is 2.2 mouth widths (as the lip shapes
    reach them), about nose to chin. Textured materials (an imported avatar's) show their textures."""
    centre, width = mouth_landmark(head)
    cam_data = bpy.data.cameras.new(f"V2F_PreviewCam_{view.lower()}")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 2.2 * width
    cam_data.clip_start, cam_data.clip_end = 0.01, 2 * distance + 1.0
    cam = bpy.data.objects.new(cam_data.name, cam_data)
    scene.collection.objects.link(cam)
    if view == "FRONT":
        cam.location = tuple(centre + np.array([0.0, -distance, 0.0]))
        cam.rotation_euler = (np.pi / 2, 0.0, 0.0)
    elif view == "PROFILE":
        cam.location = tuple(centre + np.array([distance, 0.0, 0.0]))
        cam.rotation_euler = (np.pi / 2, 0.0, np.pi / 2)
    else:
        raise ValueError(f"view is FRONT or PROFILE, not {view!r}")
    scene.camera = cam
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    textured = any(n.type == "TEX_IMAGE" and n.image is not None for slot in head.material_slots
                   if slot.material is not None and slot.material.node_tree is not None
                   for n in slot.material.node_tree.nodes)
    scene.display.shading.color_type = "TEXTURE" if textured else "MATERIAL"
    scene.render.resolution_x = scene.render.resolution_y = 256
    scene.render.film_transparent = False
    return cam


def render_frames(scene, frames: list[int]) -> list[np.ndarray]:
    """Workbench renders of the given scene frames as RGB arrays."""
    out = []
    tmp = Path(tempfile.mkdtemp(prefix="v2f-preview-"))
    for f in frames:
        scene.frame_set(f)
        path = tmp / f"f{f:05d}.png"
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
        out.append(plt.imread(str(path))[..., :3])
    return out


def pick_frames(phones: list[dict], strip_start: int, fps: float, n: int = 24) -> list[tuple[int, str]]:
    """Frames at phone centres: every /p b m/, as many vowels, and the pauses, thinned evenly to n."""
    centres = [(int(round(strip_start + fps * (p["start"] + p["end"]) / 2)), p["phone"]) for p in phones]
    bilabial = [c for c in centres if c[1] in BILABIALS]
    vowels = [c for c in centres if c[1][0] in "aeiou"]
    pauses = [c for c in centres if c[1] == "pau"]
    vowels = vowels[::max(1, len(vowels) // max(1, len(bilabial)))]
    chosen = sorted(set(bilabial + vowels + pauses))
    return [chosen[i] for i in np.linspace(0, len(chosen) - 1, min(n, len(chosen))).round().astype(int)]


def contact_sheet(images: list[np.ndarray], labels: list[str], title: str, path: Path, cols: int = 8) -> Path:
    rows = int(np.ceil(len(images) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2 * cols, 2.25 * rows + 0.4), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, img, label in zip(axes.ravel(), images, labels):
        ax.imshow(img)
        bilabial = any(f"/{b}/" in label for b in BILABIALS)
        ax.set_title(label, fontsize=11, y=-0.14, color="crimson" if bilabial else "black")
    fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def curve_plot(frames: np.ndarray, curves: dict[str, np.ndarray], phones: list[dict], strip_start: int, fps: float,
               title: str, path: Path) -> Path:
    """The main rig curves over the line, /p b m/ segments shaded, phones written along the top."""
    fig, ax = plt.subplots(figsize=(14, 4.5))
    for p in phones:
        a, b = strip_start + fps * p["start"], strip_start + fps * p["end"]
        if p["phone"] in BILABIALS:
            ax.axvspan(a, b, color=BILABIAL_SHADE, lw=0)
        ax.text((a + b) / 2, 1.04, p["phone"], ha="center", fontsize=7, transform=ax.get_xaxis_transform())
    for name in PLOTTED:
        if name in curves:
            ax.plot(frames, curves[name], label=name, lw=1.4)
    ax.set_xlabel(f"scene frame ({fps:g} fps)")
    ax.set_ylabel("rig value")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(loc="upper right", fontsize=8, ncol=4)
    ax.set_title(title, pad=18)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
