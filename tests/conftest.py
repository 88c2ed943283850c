"""Test setup: import the checkout as package `voice2face` and keep Blender's user files in a temp dir."""
import importlib.util
import os
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-test-blender-"))

# test this checkout, whatever checkout the environment links (two clones never import each other's code)
_spec = importlib.util.spec_from_file_location("v2f_checkout", ROOT / "scripts" / "checkout.py")
_checkout = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_checkout)
_checkout.import_checkout()


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def addon():
    """The add-on registered for one test module (`pytestmark = pytest.mark.usefixtures("addon")`)."""
    import voice2face
    voice2face.register()
    yield voice2face
    voice2face.unregister()


@pytest.fixture
def scene():
    """An empty scene at 24 fps, Blender's factory settings otherwise."""
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base = 24, 1.0
    return sc


@pytest.fixture
def tiny_model():
    """A small, untrained model with the template head's real dimensions (for I/O tests, not quality)."""
    return make_tiny_model()


def make_tiny_model(front_end: str = "mfcc_ssc"):
    """`tiny_model` as a plain function, for module-scoped fixtures (one model, one bundle per module);
    `front_end` a speech encoder's name for a model hearing its frames."""
    import numpy as np
    import torch
    from voice2face.core.head import channels, rig, template_head
    from voice2face.core.runtime import features, speech_encoder
    from voice2face.core.runtime.inference import Voice2FaceModel
    from voice2face.core.runtime.models import CVAE, CVAEConfig, FaceMesh2Rig, encoder_config
    from voice2face.core.runtime.tongue_mesh2rig import TongueMesh2Rig

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    small = dict(freq_channels=8, time_channels=8, lstm_hidden=8, fc_hidden=32)
    d_face = rig.face_offsets(np.zeros((1, len(channels.FACE_CHANNELS)))).shape[1]
    tongue_rig = rng.uniform(0, 1, size=(200, len(channels.TONGUE_CHANNELS)))
    tongue_off = (rig.tongue_local_vertices(tongue_rig) - rig.tongue_local_vertices(tongue_rig[:1] * 0)).reshape(200, -1)
    if front_end == "mfcc_ssc":
        face_cfg = CVAEConfig(out_dim=d_face, z_dim=4, **small)
        tongue_cfg = CVAEConfig(out_dim=tongue_off.shape[1], z_dim=2, **small)
    else:
        dim = speech_encoder.ENCODERS[front_end].dim
        face_cfg = encoder_config(d_face, front_end, dim, z_dim=4, **small)
        tongue_cfg = encoder_config(tongue_off.shape[1], front_end, dim, z_dim=2, **small)
    n = face_cfg.n_features
    stats = features.FeatureStats(np.zeros(n, np.float32), np.ones(n, np.float32))
    return Voice2FaceModel(
        CVAE(face_cfg), CVAE(tongue_cfg),
        FaceMesh2Rig(d_face, len(channels.FACE_CHANNELS), hidden=16), TongueMesh2Rig.fit(tongue_off, tongue_rig),
        stats, 0.01, 0.01, template_head.fingerprint(), {"neutral": np.full(4, 0.5, np.float32)}).eval()
