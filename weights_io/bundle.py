"""Model bundles: a folder with `manifest.json` (everything but tensors) and `model.safetensors`.

Loading validates every part and names the file and the problem, because a bundle is a file a
user can hand us: pickles (torch.save files) are refused outright, never unpickled.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..core.head import channels
from ..core.head.template_head import active_vertices, fingerprint, template_head
from ..core.runtime import features, speech_encoder
from ..core.runtime.files import VERSION_KEY, FileFormatError, JsonObject, read_json_file, write_atomic
from ..core.runtime.inference import Voice2FaceModel
from ..core.runtime.models import CVAE, CVAEConfig, FaceMesh2Rig
from ..core.runtime.tongue_mesh2rig import TongueMesh2Rig
from . import BUNDLED, MANIFEST

FORMAT = "voice2face-bundle"
VERSION = 1  # written as "version"; bundles from before read as "format_version" (the bundled one)
TENSORS = "model.safetensors"


class BundleError(FileFormatError):
    """A model bundle that cannot be used; the message says which file and why."""


def save_bundle(model: Voice2FaceModel, folder: str | Path, training: dict | None = None) -> Path:
    """Write the model to `folder` (created); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = _tensors(model)
    manifest = {
        "format": FORMAT,
        VERSION_KEY: VERSION,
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
    write_atomic(folder / MANIFEST, json.dumps(manifest, indent=1).encode())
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
    """Load and validate a bundle folder; raises BundleError naming the file, the field and the problem."""
    folder = Path(folder)
    if not folder.is_dir():
        raise BundleError(f"{folder}: {'is a file' if folder.exists() else 'does not exist'}; a Voice2Face bundle "
                          f"is a folder with {MANIFEST} and {TENSORS}")
    manifest = _read_manifest(folder / MANIFEST)
    face_cfg, tongue_cfg = _cvae_config(manifest, "face_cvae"), _cvae_config(manifest, "tongue_cvae")
    m2r = manifest.object("face_m2r")
    # in_dim and n_channels are checked against the template head below, before any layer exists
    m2r_cfg = {"in_dim": m2r.integer("in_dim", lo=1), "n_channels": m2r.integer("n_channels", lo=1),
               "hidden": m2r.integer("hidden", lo=1, hi=MAX_WIDTH)}
    _check_dims(manifest, face_cfg, tongue_cfg, m2r_cfg)
    if tongue_cfg.front_end != face_cfg.front_end:
        raise manifest.fail("tongue_cvae", f"hears {tongue_cfg.front_end} but the face cVAE hears {face_cfg.front_end}; "
                                           "both must hear the same speech features")
    st = manifest.object("feature_stats")
    stats = features.FeatureStats(st.numbers("mean", face_cfg.n_features), st.numbers("std", face_cfg.n_features))
    if not np.all(stats.std > 0):
        raise st.fail("std", "holds zero or negative deviations")
    scales = [manifest.number(k, lo=0.0) for k in ("face_offset_scale", "tongue_offset_scale")]
    if min(scales) <= 0:
        raise manifest.fail("face_offset_scale" if scales[0] <= 0 else "tongue_offset_scale", "should be positive")
    bundled = manifest.object("presets", {})
    presets = {k: bundled.numbers(k, face_cfg.z_dim) for k in bundled.keys()}
    tensors = _read_tensors(folder / TENSORS)
    where = str(folder / TENSORS)
    face, tongue, face_m2r = CVAE(face_cfg), CVAE(tongue_cfg), FaceMesh2Rig(**m2r_cfg)
    for name, module in (("face", face), ("tongue", tongue), ("face_m2r", face_m2r)):
        _load_module(module, name, tensors, where)
    try:
        tongue_m2r = TongueMesh2Rig.from_arrays(
            {k: tensors[f"tongue_m2r.{k}"].numpy() for k in ("mean", "components", "coef", "lo", "hi")})
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        raise BundleError(f"{where}: tongue Mesh2Rig tensors missing or mismatched ({e})") from e
    model = Voice2FaceModel(face, tongue, face_m2r, tongue_m2r, stats, scales[0], scales[1],
                            manifest.string("template_fingerprint"), presets).eval()
    model.weights_fingerprint = _hash_tensors(tensors)
    model.preset_corrections = _read_corrections(manifest, presets)
    return model


MAX_WIDTH = 4096  # layer widths: a bigger number is a damaged manifest, and would allocate gigabytes first


def _cvae_config(manifest: JsonObject, key: str) -> CVAEConfig:
    """A cVAE's layer sizes, each a whole number in range (checked before any layer is allocated)."""
    cfg = manifest.object(key)
    known = {f.name: f for f in dataclasses.fields(CVAEConfig)}
    unknown = sorted(set(cfg.keys()) - set(known))
    if unknown:
        raise cfg.fail(unknown[0], f"is not a {key} setting (they are {', '.join(known)}); re-export the bundle")
    sizes = {name: f for name, f in known.items() if name != "front_end"}
    values = {name: cfg.integer(name, lo=1, hi=None if name == "out_dim" else MAX_WIDTH) if name in cfg or f.default is dataclasses.MISSING
              else f.default for name, f in sizes.items()}
    front_end = cfg.string("front_end", "mfcc_ssc")
    heard = {"mfcc_ssc": features.N_FEATURES, **{k: e.dim for k, e in speech_encoder.ENCODERS.items()}}
    if front_end not in heard:
        raise cfg.fail("front_end", f"is {front_end!r}, a speech encoder this add-on does not carry (it hears "
                                    f"{', '.join(heard)}); use a bundle trained on one of those")
    if values["n_features"] != heard[front_end]:
        raise cfg.fail("n_features", f"is {values['n_features']}; this add-on's {front_end} gives {heard[front_end]} "
                                     "speech features")
    return CVAEConfig(front_end=front_end, **values)


def _read_corrections(manifest: JsonObject, presets: dict) -> dict:
    """Optional per-preset rig corrections (core.latent.RigCorrection) of bundled presets."""
    from ..core.runtime.style import RigCorrection
    out = {}
    n = len(channels.FACE_CHANNELS)
    for k, c in manifest.object("preset_corrections", {}).objects():
        if k not in presets:
            raise c.fail(None, f"corrects preset '{k}', which the bundle does not have")
        out[k] = RigCorrection(c.numbers("gain", n), c.numbers("bias", n))
    return out


def _check_dims(manifest: JsonObject, face: CVAEConfig, tongue: CVAEConfig, m2r: dict) -> None:
    """The networks must produce exactly the template head's moving vertices."""
    d_face = 3 * len(active_vertices())
    d_tongue = 3 * len(template_head().tongue_basis)
    for key, got, want in (("face_cvae.out_dim", face.out_dim, d_face),
                           ("tongue_cvae.out_dim", tongue.out_dim, d_tongue),
                           ("face_m2r.in_dim", m2r["in_dim"], d_face),
                           ("face_m2r.n_channels", m2r["n_channels"], len(channels.FACE_CHANNELS))):
        if got != want:
            raise manifest.fail(key, f"is {got}; the template head needs {want}")


def _read_manifest(path: Path) -> JsonObject:
    manifest = read_json_file(path, FORMAT, VERSION, "Voice2Face bundle manifest", BundleError,
                              hint="restore or re-export the bundle")
    for key, want in (("face_channels", list(channels.FACE_CHANNELS)),
                      ("tongue_channels", list(channels.TONGUE_CHANNELS))):
        if manifest.strings(key) != want:
            raise manifest.fail(key, "differs from this add-on's template rig")
    if manifest.string("template_fingerprint") != fingerprint():
        raise manifest.fail("template_fingerprint", f"is {manifest.get('template_fingerprint')!r}: the bundle was "
                            f"trained on another template head (this add-on's is {fingerprint()!r})")
    return manifest


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise BundleError(f"{path}: missing; a Voice2Face bundle is a folder with {MANIFEST} and {TENSORS}")
    with open(path, "rb") as f:
        head = f.read(16)
    # safetensors: an 8-byte header length, then the JSON header; its first byte can be 0x80 too
    if head[8:9] != b"{" and (head[:1] == b"\x80" or head[:2] == b"PK"):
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
_cache_lock = threading.Lock()  # the warm-up thread and a click may ask at once: one loads, the other waits


def cached_bundle(folder: str | Path = BUNDLED) -> Voice2FaceModel:
    """load_bundle, loaded once per process while the files are unchanged (a model per line is slow)."""
    folder = Path(folder).resolve()
    stamp = tuple((folder / f).stat().st_mtime_ns if (folder / f).exists() else 0 for f in (MANIFEST, TENSORS))
    key = (str(folder), stamp)
    with _cache_lock:
        if key not in _cache:
            _cache.clear()
            _cache[key] = load_bundle(folder)
        return _cache[key]
