"""Template head and rig function: geometry sanity, lip behaviour, and Blender == numpy rig."""
import numpy as np
import pytest
from voice2face.core.head import channels, rig
from voice2face.core.head.template_head import (
    CLOSE_SEAL_JAW,
    active_vertices,
    fingerprint,
    template_head,
)

HEAD = template_head()


def _values(**kw) -> np.ndarray:
    v = np.zeros(len(channels.FACE_CHANNELS))
    for name, x in kw.items():
        v[channels.FACE_CHANNELS.index(name)] = x
    return v


def _lip_gap(values: np.ndarray) -> float:
    """Largest distance between paired centre vertices of the upper and lower lip (metres)."""
    verts = rig.face_vertices(values, dtype=np.float64)[0]
    return float(np.linalg.norm(verts[HEAD.vertex_groups["lip_upper_center"]]
                                - verts[HEAD.vertex_groups["lip_lower_center"]], axis=1).max())


def test_sizes_and_groups():
    assert 2000 <= len(HEAD.face_basis) <= 6000
    assert 100 <= len(HEAD.tongue_basis) <= 600
    assert 0.2 < HEAD.height < 0.27
    assert HEAD.face_deltas.shape == (len(channels.FACE_SHAPE_KEYS), len(HEAD.face_basis), 3)
    assert HEAD.tongue_deltas.shape == (len(channels.TONGUE_CHANNELS), len(HEAD.tongue_basis), 3)
    for name in ("lip_upper_center", "lip_lower_center", "jaw"):
        assert len(HEAD.vertex_groups[name]) > 0
    assert HEAD.face_counts.sum() == len(HEAD.face_indices)
    assert 0.0 <= HEAD.jaw_weights.min() and HEAD.jaw_weights.max() <= 1.0


def test_mesh_is_consistently_oriented():
    """No edge is walked twice in the same direction: smooth normals don't flip across the mouth seam."""
    for flat, counts in ((HEAD.face_indices, HEAD.face_counts), (HEAD.tongue_face_indices, HEAD.tongue_face_counts)):
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        edges = [(flat[s + k], flat[s + (k + 1) % c]) for s, c in zip(starts, counts) for k in range(c)]
        assert len(set(edges)) == len(edges)


def test_lip_gap_rest_open_and_sealed():
    assert 0.0005 <= _lip_gap(_values()) <= 0.003
    assert _lip_gap(_values(jawOpen=1.0)) >= 0.015
    for jaw in (0.3, 0.4, 0.5):
        assert _lip_gap(_values(jawOpen=jaw, mouthClose=jaw / CLOSE_SEAL_JAW)) <= 0.001
    assert _lip_gap(_values(jawOpen=0.4, mouthClose=0.8, mouthPressLeft=0.5, mouthPressRight=0.5)) <= 0.001
    assert _lip_gap(_values(mouthPressLeft=1.0, mouthPressRight=1.0)) <= 0.001


def test_every_channel_moves_something_and_stays_local():
    act = set(active_vertices().tolist())
    for name, delta in zip(channels.FACE_SHAPE_KEYS, HEAD.face_deltas):
        moved = np.nonzero(np.abs(delta).max(1) > 1e-5)[0]
        assert len(moved) > 0, name
        assert set(moved.tolist()) <= act, name
        assert np.abs(delta).max() < 0.02, name
    for name, delta in zip(channels.TONGUE_CHANNELS, HEAD.tongue_deltas):
        assert np.abs(delta).max() > 1e-3, name
    assert len(act) < len(HEAD.face_basis)
    opened = rig.face_vertices(_values(jawOpen=1.0))[0]
    assert np.abs(opened - HEAD.face_basis).max(1)[HEAD.jaw_weights == 0].max() < 1e-6
    lower = HEAD.vertex_groups["lip_lower_center"]
    assert (opened[lower, 2] < HEAD.face_basis[lower, 2] - 0.01).all()  # positive jaw rotation opens downwards


def test_offsets_match_vertices_and_fingerprint_is_stable():
    values = np.random.default_rng(0).uniform(0, 1, (7, len(channels.FACE_CHANNELS)))
    full = rig.face_vertices(values, dtype=np.float64)
    offsets = rig.face_offsets(values, dtype=np.float64)
    act = active_vertices()
    np.testing.assert_allclose(offsets, (full[:, act] - HEAD.face_basis[act]).reshape(7, -1), atol=1e-12)
    np.testing.assert_allclose(np.delete(full, act, axis=1), np.broadcast_to(np.delete(HEAD.face_basis, act, 0), (7, len(HEAD.face_basis) - len(act), 3)))
    assert rig.face_vertices(values[0]).shape == (1, len(HEAD.face_basis), 3)
    fp = fingerprint()
    assert len(fp) == 16 and int(fp, 16) >= 0
    template_head.cache_clear()
    fingerprint.cache_clear()
    try:
        assert fingerprint() == fp
    finally:
        template_head.cache_clear()
        fingerprint.cache_clear()


def _evaluated(obj, depsgraph) -> np.ndarray:
    ev = obj.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    co = np.zeros(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    return co.reshape(-1, 3)


def test_blender_matches_numpy_rig():
    bpy = pytest.importorskip("bpy")
    from voice2face.operators.blender_head import build_template_head

    bpy.ops.wm.read_factory_settings(use_empty=True)
    head, tongue, rig_obj = build_template_head(bpy.context)
    assert bpy.context.view_layer.objects.active == head and head.select_get()
    assert {b.name for b in rig_obj.data.bones} == {"head", channels.JAW_BONE}
    rng = np.random.default_rng(1)
    for _ in range(3):
        face = rng.uniform(0, 1, len(channels.FACE_CHANNELS))
        tongue_values = rng.uniform(0, 1, len(channels.TONGUE_CHANNELS))
        for name, x in zip(channels.FACE_CHANNELS, face):
            if name != channels.JAW_CHANNEL:
                head.data.shape_keys.key_blocks[name].value = x
        for name, x in zip(channels.TONGUE_CHANNELS, tongue_values):
            tongue.data.shape_keys.key_blocks[name].value = x
        rig_obj.pose.bones[channels.JAW_BONE].rotation_euler.x = face[0] * channels.JAW_MAX_ANGLE
        depsgraph = bpy.context.evaluated_depsgraph_get()
        tol = 1e-4 * HEAD.height
        got_head = _evaluated(head, depsgraph)
        assert np.abs(got_head - rig.face_vertices(face, dtype=np.float64)[0]).max() < tol
        got_tongue = _evaluated(tongue, depsgraph)
        assert np.abs(got_tongue - rig.tongue_vertices(face, tongue_values, dtype=np.float64)[0]).max() < tol
