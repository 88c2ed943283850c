"""Fitted characters: a `CharacterFit` <-> safetensors (tensors) + JSON (everything else).

Three carriers of the same content: bytes (`to_bytes`/`from_bytes`, what the .blend stores on the
head as an ID property), a file pair `<stem>.json` + `<stem>.safetensors` (`save_fit`/`load_fit`,
for sharing a fit between files), both validated on the way in, because a file is something a
user can hand us: a bad file raises `CharacterFileError` naming the file and the field.
The JSON carries the rig's fingerprint, so a fit made on another rig (or before the rig changed)
is detected (`CharacterFit.fingerprint` vs `rig_fingerprint` of the head now).
"""
from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ..core.runtime.character_fit import LANDMARKS, Landmarks, MouthFrame, RigModel
from ..core.runtime.character_mesh2rig import CharacterFit, CharacterMesh2Rig, FitReport

FORMAT = "voice2face-character-fit"
FORMAT_VERSION = 1


class CharacterFileError(ValueError):
    """A fitted-character file or property that cannot be used; says which and why."""


def _meta_and_tensors(fit: CharacterFit) -> tuple[dict, dict[str, torch.Tensor]]:
    r = fit.rig
    t = {
        "rig.basis": r.basis, "rig.deltas": r.deltas, "rig.key_range": r.key_range,
        "rig.bone_pivot": r.bone_pivot, "rig.bone_axis": r.bone_axis, "rig.bone_weights": r.bone_weights,
        "rig.bone_range": r.bone_range, "frame.origin": fit.frame.origin, "frame.axes": fit.frame.axes,
        "rest": fit.rest,
    }
    tensors = {k: torch.as_tensor(np.ascontiguousarray(v, np.float64)) for k, v in t.items()}
    for n in LANDMARKS:
        tensors[f"landmark.{n}"] = torch.as_tensor(np.ascontiguousarray(fit.landmarks.vertices[n], np.int64))
        tensors[f"head_vertices.{n}"] = torch.as_tensor(np.ascontiguousarray(fit.landmark_vertices[n], np.int64))
    for k, v in fit.net.state_dict().items():
        tensors[f"net.{k}"] = v.detach().float().contiguous()
    meta = {
        "format": FORMAT, "version": FORMAT_VERSION, "fingerprint": fit.fingerprint,
        "key_names": list(r.key_names), "bone_names": list(r.bone_names), "unit_m": float(r.unit_m),
        "frame_scale": float(fit.frame.scale), "opener": int(fit.landmarks.opener),
        "landmark_source": dict(fit.landmarks.source), "hidden": int(fit.net.net[0].out_features),
        "solve_steps": int(fit.solve_steps), "solve_prior": float(fit.solve_prior),
        "report": None if fit.report is None else vars(fit.report),
    }
    return meta, tensors


def to_bytes(fit: CharacterFit) -> str:
    """One JSON string holding the metadata and the safetensors bytes (base64): an ID property's value."""
    meta, tensors = _meta_and_tensors(fit)
    return json.dumps({"meta": meta, "safetensors": base64.b64encode(st_save(tensors)).decode("ascii")})


def from_bytes(text: str, where: str = "the head's fit property") -> CharacterFit:
    try:
        doc = json.loads(text)
        raw = base64.b64decode(doc["safetensors"], validate=True)
    except (ValueError, KeyError, TypeError) as err:
        raise CharacterFileError(f"{where}: not a Voice2Face character fit ({err}); fit the character again") from err
    return _build(doc.get("meta"), _load_tensors(raw, where), where)


def save_fit(fit: CharacterFit, stem: str | Path) -> tuple[Path, Path]:
    """Write `<stem>.json` and `<stem>.safetensors`; returns both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    meta, tensors = _meta_and_tensors(fit)
    js, st = stem.with_suffix(".json"), stem.with_suffix(".safetensors")
    st.write_bytes(st_save(tensors))
    js.write_text(json.dumps(meta, indent=1))
    return js, st


def load_fit(path: str | Path) -> CharacterFit:
    """Read a fit from `<stem>.json` (or the `.safetensors` beside it)."""
    p = Path(path)
    js, st = p.with_suffix(".json"), p.with_suffix(".safetensors")
    for f in (js, st):
        if not f.is_file():
            raise CharacterFileError(f"{f}: missing (a fitted character is a .json and a .safetensors side by side)")
    try:
        meta = json.loads(js.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise CharacterFileError(f"{js}: not valid JSON ({err})") from err
    return _build(meta, _load_tensors(st.read_bytes(), str(st)), str(js))


def _load_tensors(raw: bytes, where: str) -> dict[str, torch.Tensor]:
    try:
        return st_load(raw)
    except (SafetensorError, ValueError, RuntimeError) as err:
        raise CharacterFileError(f"{where}: the tensors are not a valid safetensors file ({err})") from err


def _field(meta: dict, key: str, kind, where: str):
    if not isinstance(meta, dict) or key not in meta:
        raise CharacterFileError(f"{where}: field '{key}' is missing")
    value = meta[key]
    if not isinstance(value, kind):
        raise CharacterFileError(f"{where}: field '{key}' should be {getattr(kind, '__name__', kind)}, "
                                 f"got {type(value).__name__}")
    return value


def _tensor(t: dict, key: str, where: str, shape: tuple | None = None) -> np.ndarray:
    if key not in t:
        raise CharacterFileError(f"{where}: tensor '{key}' is missing")
    a = t[key].numpy()
    if shape is not None and (a.ndim != len(shape) or any(s not in (-1, d) for s, d in zip(shape, a.shape))):
        raise CharacterFileError(f"{where}: tensor '{key}' has shape {tuple(a.shape)}, expected {shape}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise CharacterFileError(f"{where}: tensor '{key}' holds NaN or infinite values")
    return a


def _build(meta, t: dict[str, torch.Tensor], where: str) -> CharacterFit:
    if _field(meta, "format", str, where) != FORMAT:
        raise CharacterFileError(f"{where}: field 'format' is '{meta['format']}', not '{FORMAT}'")
    if _field(meta, "version", int, where) > FORMAT_VERSION:
        raise CharacterFileError(f"{where}: field 'version' is {meta['version']}; this add-on reads up to "
                                 f"{FORMAT_VERSION}: update Voice2Face")
    keys = _field(meta, "key_names", list, where)
    bones = _field(meta, "bone_names", list, where)
    k, b = len(keys), len(bones)
    basis = _tensor(t, "rig.basis", where, (-1, 3))
    v = len(basis)
    rig = RigModel(basis, _tensor(t, "rig.deltas", where, (k, v, 3)), keys, _tensor(t, "rig.key_range", where, (k, 2)),
                   bones, _tensor(t, "rig.bone_pivot", where, (b, 3)), _tensor(t, "rig.bone_axis", where, (b, 3)),
                   _tensor(t, "rig.bone_weights", where, (v, b)), _tensor(t, "rig.bone_range", where, (b, 2)),
                   float(_field(meta, "unit_m", (int, float), where)))
    local, head = {}, {}
    for n in LANDMARKS:
        local[n] = _tensor(t, f"landmark.{n}", where, (-1,)).astype(np.int64)
        head[n] = _tensor(t, f"head_vertices.{n}", where, (-1,)).astype(np.int64)
        if not len(local[n]) or local[n].min() < 0 or local[n].max() >= v:
            raise CharacterFileError(f"{where}: tensor 'landmark.{n}' indexes outside the rig's {v} vertices")
    src = _field(meta, "landmark_source", dict, where)
    lm = Landmarks(local, {str(a): str(c) for a, c in src.items()}, int(_field(meta, "opener", int, where)))
    frame = MouthFrame(_tensor(t, "frame.origin", where, (3,)), _tensor(t, "frame.axes", where, (3, 3)),
                       float(_field(meta, "frame_scale", (int, float), where)))
    rest = _tensor(t, "rest", where, (len(LANDMARKS), 3))
    net_state = {key[4:]: val for key, val in t.items() if key.startswith("net.")}
    n_in = 3 * len(LANDMARKS) + 3
    net = CharacterMesh2Rig(n_in, k + b, int(_field(meta, "hidden", int, where)))
    try:
        net.load_state_dict(net_state)
    except RuntimeError as err:
        raise CharacterFileError(f"{where}: the Mesh2Rig tensors (net.*) do not fit {k + b} controls: {err}") from err
    net.eval()
    report = meta.get("report")
    try:
        rep = FitReport(**report) if isinstance(report, dict) else None
    except TypeError as err:
        raise CharacterFileError(f"{where}: field 'report' is malformed ({err})") from err
    return CharacterFit(rig, lm, head, frame, rest, net, str(_field(meta, "fingerprint", str, where)), rep,
                        int(_field(meta, "solve_steps", int, where)), float(_field(meta, "solve_prior", (int, float), where)))
