"""Data-parallel training under torchrun: two CPU ranks (gloo) end with the same weights, rank 0's checkpoint;
the training command itself on two ranks."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

RUN = """
import sys
import numpy as np
import torch
import torch.distributed as dist
from test_models_training import (CVAETrainConfig, FaceMesh2Rig, Mesh2RigTrainConfig, small_cvae,
                                  synthetic_utterances, train_cvae, train_face_mesh2rig)
from voice2face.core.training.train import distributed

out = sys.argv[1]
dist.init_process_group("gloo")
rank, world = distributed()
torch.manual_seed(rank)  # different initial weights on each rank: DDP must start both from rank 0's
model = small_cvae()
init = {k: v.clone() for k, v in model.state_dict().items()}
cfg = CVAETrainConfig(steps=6, chunks=2, chunk_frames=8)
hist = train_cvae(model, synthetic_utterances(), "face", cfg, f"{out}/cvae.pt")
resumed = small_cvae()  # a finished stage again: every rank restores the checkpoint, no step is left
train_cvae(resumed, synthetic_utterances(), "face", cfg, f"{out}/cvae.pt")
rig = np.random.default_rng(0).uniform(0, 1, size=(200, 5)).astype(np.float32)
m2r = FaceMesh2Rig(10, 5, hidden=16)
train_face_mesh2rig(m2r, np.tile(rig, 2), rig, Mesh2RigTrainConfig(steps=5, batch=32), f"{out}/m2r.pt")
torch.save({"init": init, "final": model.state_dict(), "resumed": resumed.state_dict(), "hist": hist,
            "m2r": m2r.state_dict()}, f"{out}/rank{rank}.pt")
dist.destroy_process_group()
"""


def test_two_ranks_train_in_lockstep(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(RUN)
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script), str(tmp_path)], env=env, timeout=120, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    ckpt = torch.load(tmp_path / "cvae.pt", weights_only=True)
    assert ckpt["step"] == 6 and len(ckpt["rng"]) == 2  # every rank's RNG state, for resuming
    assert r0["hist"] != r1["hist"]  # each rank drew its own chunks
    for k, w in r0["final"].items():
        for other in (r1["final"][k], ckpt["model"][k], r0["resumed"][k], r1["resumed"][k]):
            assert torch.equal(w, other), k
    assert not torch.equal(r0["init"]["dec_out.weight"], r1["init"]["dec_out.weight"])
    assert not torch.equal(r0["init"]["dec_out.weight"], r0["final"]["dec_out.weight"])
    assert all(torch.equal(w, r1["m2r"][k]) for k, w in r0["m2r"].items())
    assert np.isfinite(r0["hist"]).all()


@pytest.mark.skipif(shutil.which("festival") is None, reason="festival is not installed (apt-get install festival)")
def test_the_training_command_runs_under_torchrun(tmp_path):
    """The one training command on two ranks at toy size: one bundle with every preset, written by
    rank 0 after the other rank has stopped with the data-parallel stages."""
    from voice2face.core.corpus.coarticulation import STYLE_PRESETS
    from voice2face.weights_io.bundle import load_bundle
    work = tmp_path / "train"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "voice2face.core.training.cli", "--work", str(work), "--minutes", "6", "--real", "",
                           "--face-steps", "3", "--tongue-steps", "3", "--m2r-steps", "3", "--preset-steps", "2"],
                          env=env, timeout=600, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("bundle written") == 1
    model = load_bundle(work / "bundle")
    assert set(model.presets) == {"neutral", *STYLE_PRESETS}
