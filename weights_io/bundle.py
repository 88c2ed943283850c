"""Model bundles: a folder with `manifest.json` (everything but tensors) and `model.safetensors`.

Loading validates every part and names the file and the problem, because a bundle is a file a
user can hand us: pickles (torch.save files) are refused outright, never unpickled.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..core.head import channels
from ..core.head.template_head import active_vertices, fingerprint, template_head
from ..core.runtime import features
from ..core.runtime.inference import Voice2FaceModel
from ..core.runtime.models import CVAE, CVAEConfig, FaceMesh2Rig
from ..core.runtime.tongue_mesh2rig import TongueMesh2Rig

FORMAT = "voice2face-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
TENSORS = "model.safetensors"
BUNDLED = Path(__file__).resolve().parent / "bundled"


class BundleError(ValueError):
    """A model bundle that cannot be used; the message says which file and why."""


def save_bundle(model: Voice2FaceModel, folder: str | Path, training: dict | None = None) -> Path:
    """Write the model to `folder` (created); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = _tensors(model)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "face_cvae": model.face.cfg.to_dict(),
        "tongue_cvae": model.tongue.cfg.to_dict(),
        "face_m2r": model.face_m2r.config(),
        "feature_stats": model.stats.to_dict(),
        "face_channels": list(channels.FACE_CHANNELS),
        "tongue_channels": list(channels.TONGUE_CHANNELS),
        "template_fingerprint": model.fingerprint,
        "face_offset_scale": model.face_scale,
        "tongue_offset_scale": model.tongue_scale,
        "presets": {k: [float(x) for x in v] for k, v in model.presets.items()},
        "preset_corrections": {k: {"gain": [float(x) for x in c.gain], "bias": [float(x) for x in c.bias]}
                               for k, c in model.preset_corrections.items()},
        "training": training or {},
    }
    tmp = folder / (TENSORS + ".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(folder / TENSORS)
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return folder


def _tensors(model: Voice2FaceModel) -> dict[str, torch.Tensor]:
    tensors = {f"{name}.{k}": v.detach().contiguous().float()
               for name, module in (("face", model.face), ("tongue", model.tongue), ("face_m2r", model.face_m2r))
               for k, v in module.state_dict().items()}
    tensors.update({f"tongue_m2r.{k}": torch.from_numpy(v) for k, v in model.tongue_m2r.to_arrays().items()})
    return tensors


def _hash_tensors(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().float().contiguous()
        h.update(f"{name}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def model_fingerprint(model: Voice2FaceModel) -> str:
    """Short hex sha256 of the model's weights (every tensor of the bundle, names and values).

    Style presets carry it: a z means nothing to another decoder. It is computed when a bundle
    is loaded (and cached on the model object), so a re-saved bundle with the same weights keeps
    its fingerprint while any retraining changes it.
    """
    fp = getattr(model, "weights_fingerprint", None)
    if fp is None:
        fp = _hash_tensors(_tensors(model))
        model.weights_fingerprint = fp
    return fp


def load_bundle(folder: str | Path = BUNDLED) -> Voice2FaceModel:
    """Load and validate a bundle folder; raises BundleError naming the file and the problem."""
    folder = Path(folder)
    manifest = _read_manifest(folder / MANIFEST)
    tensors = _read_tensors(folder / TENSORS)
    where = str(folder / TENSORS)
    try:
        face = CVAE(CVAEConfig(**manifest["face_cvae"]))
        tongue = CVAE(CVAEConfig(**manifest["tongue_cvae"]))
        face_m2r = FaceMesh2Rig(**manifest["face_m2r"])
        stats = features.FeatureStats.from_dict(manifest["feature_stats"])
    except (TypeError, KeyError, ValueError) as e:
        raise BundleError(f"{folder / MANIFEST}: bad architecture entry ({e}); re-export the bundle") from e
    _check_dims(folder / MANIFEST, face, tongue, face_m2r)
    for name, module in (("face", face), ("tongue", tongue), ("face_m2r", face_m2r)):
        _load_module(module, name, tensors, where)
    try:
        tongue_m2r = TongueMesh2Rig.from_arrays(
            {k: tensors[f"tongue_m2r.{k}"].numpy() for k in ("mean", "components", "coef", "lo", "hi")})
    except (KeyError, ValueError) as e:
        raise BundleError(f"{where}: tongue Mesh2Rig tensors missing or mismatched ({e})") from e
    presets = {k: np.asarray(v, np.float32) for k, v in manifest.get("presets", {}).items()}
    for k, v in presets.items():
        if v.shape != (face.cfg.z_dim,):
            raise BundleError(f"{folder / MANIFEST}: preset '{k}' has {v.size} values, the model's latent has "
                              f"{face.cfg.z_dim}")
    model = Voice2FaceModel(face, tongue, face_m2r, tongue_m2r, stats, float(manifest["face_offset_scale"]),
                            float(manifest["tongue_offset_scale"]), manifest["template_fingerprint"],
                            presets).eval()
    model.weights_fingerprint = _hash_tensors(tensors)
    model.preset_corrections = _read_corrections(folder / MANIFEST, manifest, presets)
    return model


def _read_corrections(path: Path, manifest: dict, presets: dict) -> dict:
    """Optional per-preset rig corrections (core.latent.RigCorrection) of bundled presets."""
    from ..core.runtime.style import RigCorrection
    out = {}
    n = len(channels.FACE_CHANNELS)
    for k, v in (manifest.get("preset_corrections") or {}).items():
        try:
            gain, bias = np.asarray(v["gain"], np.float32), np.asarray(v["bias"], np.float32)
        except (TypeError, KeyError, ValueError) as e:
            raise BundleError(f"{path}: preset_corrections['{k}'] is malformed ({e})") from e
        if k not in presets or gain.shape != (n,) or bias.shape != (n,) or not np.all(np.isfinite(gain + bias)):
            raise BundleError(f"{path}: preset_corrections['{k}'] needs a preset of that name and {n} finite "
                              "gains and offsets")
        out[k] = RigCorrection(gain, bias)
    return out


def _check_dims(path: Path, face: CVAE, tongue: CVAE, face_m2r: FaceMesh2Rig) -> None:
    """The networks must produce exactly the template head's moving vertices."""
    d_face = 3 * len(active_vertices())
    d_tongue = 3 * len(template_head().tongue_basis)
    for what, got, want in (("face cVAE output", face.cfg.out_dim, d_face),
                            ("tongue cVAE output", tongue.cfg.out_dim, d_tongue),
                            ("face Mesh2Rig input", face_m2r.in_dim, d_face),
                            ("face Mesh2Rig output", face_m2r.n_channels, len(channels.FACE_CHANNELS))):
        if got != want:
            raise BundleError(f"{path}: {what} has {got} values, the template head needs {want}")


def _read_manifest(path: Path) -> dict:
    if not path.is_file():
        raise BundleError(f"{path}: missing; a Voice2Face bundle is a folder with {MANIFEST} and {TENSORS}")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{path}: not valid JSON ({e}); the file is damaged, restore or re-export it") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise BundleError(f"{path}: not a Voice2Face bundle manifest (format should be '{FORMAT}')")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise BundleError(f"{path}: bundle format version {manifest.get('format_version')!r} is not supported "
                          f"(this add-on reads version {FORMAT_VERSION}); update the add-on or re-export")
    for key, want in (("face_channels", list(channels.FACE_CHANNELS)),
                      ("tongue_channels", list(channels.TONGUE_CHANNELS))):
        if manifest.get(key) != want:
            raise BundleError(f"{path}: the bundle's {key} differ from this add-on's template rig")
    if manifest.get("template_fingerprint") != fingerprint():
        raise BundleError(f"{path}: trained on another template head (fingerprint "
                          f"{manifest.get('template_fingerprint')!r}, this add-on's is {fingerprint()!r})")
    return manifest


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise BundleError(f"{path}: missing; a Voice2Face bundle is a folder with {MANIFEST} and {TENSORS}")
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:1] == b"\x80" or head[:2] == b"PK":
        raise BundleError(f"{path}: is a pickle / torch.save file; Voice2Face only loads safetensors "
                          "(pickles can run code). Convert it with safetensors.torch.save_file")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise BundleError(f"{path}: damaged safetensors file ({e}); restore or re-export the bundle") from e


def _load_module(module: torch.nn.Module, name: str, tensors: dict[str, torch.Tensor], where: str) -> None:
    want = module.state_dict()
    got = {k[len(name) + 1:]: v for k, v in tensors.items() if k.startswith(name + ".")}
    missing = sorted(set(want) - set(got))
    if missing:
        raise BundleError(f"{where}: {name} is missing tensors {missing[:3]}{'…' if len(missing) > 3 else ''}")
    for k, v in want.items():
        if got[k].shape != v.shape:
            raise BundleError(f"{where}: {name}.{k} has shape {tuple(got[k].shape)}, "
                              f"the manifest's architecture needs {tuple(v.shape)}")
    module.load_state_dict({k: got[k] for k in want})


_cache: dict[tuple, Voice2FaceModel] = {}


def cached_bundle(folder: str | Path = BUNDLED) -> Voice2FaceModel:
    """load_bundle, loaded once per process while the files are unchanged (a model per line is slow)."""
    folder = Path(folder).resolve()
    stamp = tuple((folder / f).stat().st_mtime_ns if (folder / f).exists() else 0 for f in (MANIFEST, TENSORS))
    key = (str(folder), stamp)
    if key not in _cache:
        _cache.clear()
        _cache[key] = load_bundle(folder)
    return _cache[key]
