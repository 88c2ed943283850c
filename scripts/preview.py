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


def setup_camera(scene, head: bpy.types.Object) -> None:
    """An orthographic close-up facing the mouth (the head looks toward -Y): nose tip to chin."""
    corners = np.array([head.matrix_world @ v.co for v in head.data.vertices])
    lo, hi = corners.min(0), corners.max(0)
    group = head.vertex_groups.get("lip_upper_center")
    if group is not None:
        lips = np.array([head.matrix_world @ v.co for v in head.data.vertices
                         if any(g.group == group.index for g in v.groups)])
        centre = lips.mean(0)
    else:
        centre = np.array([0.0, lo[1], lo[2] + 0.3 * (hi[2] - lo[2])])
    cam_data = bpy.data.cameras.new("V2F_PreviewCam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 0.45 * (hi[2] - lo[2])
    cam = bpy.data.objects.new("V2F_PreviewCam", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (centre[0], lo[1] - 0.5, centre[2] + 0.02 * (hi[2] - lo[2]))
    cam.rotation_euler = (np.pi / 2, 0.0, 0.0)
    scene.camera = cam
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "MATERIAL"
    scene.render.resolution_x = scene.render.resolution_y = 256
    scene.render.film_transparent = False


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
