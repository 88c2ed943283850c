"""Build the template head, tongue and jaw armature in Blender from `core.template_head` data.

The result must evaluate to exactly what `core.rig` computes: shape keys on the meshes, then an
Armature modifier with a static `head` bone and a `jaw` bone whose local X is the rig's jaw axis.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core.head.channels import FACE_SHAPE_KEYS, JAW_BONE, TONGUE_CHANNELS
from ..core.head.template_head import MATERIALS, TemplateHead, template_head

ROOT_BONE = "head"
HEAD_NAME, TONGUE_NAME, RIG_NAME = "V2F_Head", "V2F_Tongue", "V2F_Rig"

_COLOURS = {  # viewport colours, which Workbench shows with color_type = 'MATERIAL'
    "skin": (0.80, 0.58, 0.47, 1.0),
    "lip": (0.70, 0.36, 0.34, 1.0),
    "mouth": (0.12, 0.03, 0.03, 1.0),
    "teeth": (0.93, 0.91, 0.85, 1.0),
    "eye": (0.95, 0.95, 0.95, 1.0),
    "iris": (0.15, 0.09, 0.05, 1.0),
    "tongue": (0.78, 0.36, 0.40, 1.0),
}


def _material(name: str) -> bpy.types.Material:
    mat = bpy.data.materials.get(f"V2F_{name}") or bpy.data.materials.new(f"V2F_{name}")
    mat.diffuse_color = _COLOURS[name]
    return mat


def _mesh_object(context, name: str, verts: np.ndarray, faces: list[list[int]], mats: np.ndarray,
                 mat_names: tuple[str, ...]) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts.tolist(), [], faces)
    for m in mat_names:
        mesh.materials.append(_material(m))
    mesh.polygons.foreach_set("material_index", mats.astype(np.int32))
    mesh.shade_smooth()
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    context.scene.collection.objects.link(obj)
    return obj


def _add_shape_keys(obj: bpy.types.Object, basis: np.ndarray, names: tuple[str, ...], deltas: np.ndarray) -> None:
    obj.shape_key_add(name="Basis", from_mix=False)
    for name, delta in zip(names, deltas):
        kb = obj.shape_key_add(name=name, from_mix=False)
        kb.data.foreach_set("co", (basis + delta).astype(np.float32).ravel())
        kb.slider_min, kb.slider_max, kb.value = 0.0, 1.0, 0.0


def _add_group(obj: bpy.types.Object, name: str, weights: np.ndarray) -> None:
    """Vertex group with per-vertex weights; zero weights are left out of the group."""
    group = obj.vertex_groups.new(name=name)
    for w in np.unique(weights[weights > 0.0]):
        group.add(np.nonzero(weights == w)[0].tolist(), float(w), "REPLACE")


def _build_rig(context, head: TemplateHead) -> bpy.types.Object:
    """Armature with a static root `head` and the `jaw` bone; needs edit mode, restores object mode."""
    rig = bpy.data.objects.new(RIG_NAME, bpy.data.armatures.new(RIG_NAME))
    context.scene.collection.objects.link(rig)
    view_layer = context.view_layer
    for obj in view_layer.objects:
        obj.select_set(False)
    view_layer.objects.active = rig
    rig.select_set(True)
    with context.temp_override(active_object=rig, object=rig, selected_objects=[rig], selected_editable_objects=[rig]):
        bpy.ops.object.mode_set(mode="EDIT")
        bones = rig.data.edit_bones
        root = bones.new(ROOT_BONE)
        root.head, root.tail = head.root_bone_head.tolist(), head.root_bone_tail.tolist()
        jaw = bones.new(JAW_BONE)
        jaw.head, jaw.tail, jaw.roll = head.jaw_pivot.tolist(), head.jaw_bone_tail.tolist(), head.jaw_bone_roll
        jaw.parent = root
        bpy.ops.object.mode_set(mode="OBJECT")
    for bone in rig.pose.bones:
        bone.rotation_mode = "XYZ"
    local_x = np.array(rig.data.bones[JAW_BONE].matrix_local.col[0][:3])
    if not np.allclose(local_x, head.jaw_axis, atol=1e-5):
        raise RuntimeError(f"jaw bone local X {local_x} differs from the rig's jaw axis {head.jaw_axis}")
    return rig


def _skin(obj: bpy.types.Object, rig: bpy.types.Object, jaw_weights: np.ndarray) -> None:
    """Groups for both bones: the Armature modifier normalizes weights over the groups of a vertex."""
    _add_group(obj, JAW_BONE, jaw_weights)
    _add_group(obj, ROOT_BONE, 1.0 - jaw_weights)
    mod = obj.modifiers.new("V2F_Armature", "ARMATURE")
    mod.object = rig
    mod.use_vertex_groups = True
    mod.use_bone_envelopes = False
    obj.parent = rig


def build_template_head(context) -> tuple[bpy.types.Object, bpy.types.Object, bpy.types.Object]:
    """Create V2F_Head, V2F_Tongue and V2F_Rig in the scene; V2F_Head ends up active and selected."""
    head = template_head()
    rig = _build_rig(context, head)

    head_obj = _mesh_object(context, HEAD_NAME, head.face_basis, head.face_lists(), head.face_materials, MATERIALS)
    _add_shape_keys(head_obj, head.face_basis, FACE_SHAPE_KEYS, head.face_deltas)
    for name in ("lip_upper_center", "lip_lower_center"):
        _add_group(head_obj, name, np.isin(np.arange(len(head.face_basis)), head.vertex_groups[name]).astype(float))
    _skin(head_obj, rig, head.jaw_weights)

    tongue_obj = _mesh_object(context, TONGUE_NAME, head.tongue_basis, head.tongue_face_lists(),
                              head.tongue_face_materials, ("tongue",))
    _add_shape_keys(tongue_obj, head.tongue_basis, TONGUE_CHANNELS, head.tongue_deltas)
    _skin(tongue_obj, rig, np.ones(len(head.tongue_basis)))

    for obj in context.view_layer.objects:
        obj.select_set(False)
    head_obj.select_set(True)
    context.view_layer.objects.active = head_obj
    return head_obj, tongue_obj, rig
