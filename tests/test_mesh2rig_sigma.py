"""bench/mesh2rig_sigma.py (paper Table 3): a row per σ, training helps, reruns reuse the checkpoints."""

import numpy as np
from voice2face.bench import mesh2rig_sigma as bench
from voice2face.core.head import channels, rig
from voice2face.core.runtime.models import FaceMesh2Rig


def _synthetic(n=240, seed=0):
    rng = np.random.default_rng(seed)
    values = (rng.uniform(0, 1, (n, len(channels.FACE_CHANNELS))) * (rng.uniform(size=(n, 1)) < 0.9)).astype(np.float32)
    off = rig.face_offsets(values)
    scale = float(np.sqrt(np.mean(off ** 2)))
    return (off / scale).astype(np.float32), values, scale


def test_sigma_table_rows_training_and_resume(tmp_path):
    x, y, scale = _synthetic()
    pbm = np.zeros(len(x), bool)
    pbm[::4] = True
    sets = {"gt": bench.EvalSet(x, scale, y, pbm)}
    logs = []
    rows = bench.sigma_table(x, y, sets, [0.0, 0.5], steps=120, work=tmp_path, batch=64, log=logs.append)
    assert [r.sigma for r in rows] == [0.0, 0.5]
    assert len(list(tmp_path.glob("*.pt"))) == 2
    s0 = rows[0].scores["gt"][0]
    untrained = bench.evaluate(FaceMesh2Rig(x.shape[1], y.shape[1]), sets["gt"])
    rest = bench.evaluate(None, sets["gt"])
    assert s0.mesh_mse_mm2 < 0.5 * untrained.mesh_mse_mm2
    assert s0.mesh_mse_mm2 < 0.5 * rest.mesh_mse_mm2
    assert s0.rig_mse is not None and s0.gap_err_mm is not None and s0.gap_err_mm >= 0
    # the rest pose reproduces the mean squared offset: the mesh MSE is in mm² of the input
    assert np.isclose(rest.mesh_mse_mm2, np.mean((x.astype(np.float64) * scale) ** 2) * 1e6, rtol=1e-4)

    n_logs = len(logs)
    again = bench.sigma_table(x, y, sets, [0.0, 0.5], steps=120, work=tmp_path, batch=64, log=logs.append)
    assert [r.scores["gt"][0] for r in again] == [r.scores["gt"][0] for r in rows]
    assert len(logs) == n_logs, "a rerun must load the finished nets, not train again"
