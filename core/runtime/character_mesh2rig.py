"""The character's Mesh2Rig (paper 3.2) and its training on samples of the character's rig.

torch lives here, apart from `character_fit` (numpy: rig model, landmarks, mouth frame, carrier,
sampling), so the add-on's panels and landmark tools load without torch.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from .character_fit import (
    GAP_PAIRS,
    LANDMARKS,
    CharacterFitError,
    Landmarks,
    MouthFrame,
    RigModel,
    _check_expressive,
    close_some,
    feature_weights,
    features,
    lip_gaps,
    mouth_controls,
    mouth_frame,
    orient_opener,
    restrict,
    rig_fingerprint,
    sample_controls,
    solve_controls,
    speechlike_template_values,
    template_carrier,
)


def torch_rig(rig: RigModel) -> Callable[[torch.Tensor], torch.Tensor]:
    """The same function in torch (float32), differentiable in the values: (N, C) -> (N, V, 3)."""
    basis = torch.as_tensor(rig.basis, dtype=torch.float32)
    deltas = torch.as_tensor(rig.deltas.reshape(len(rig.key_names), -1), dtype=torch.float32)
    nk, nv = len(rig.key_names), len(rig.basis)
    bones = [(torch.as_tensor(rig.bone_axis[j] / np.linalg.norm(rig.bone_axis[j]), dtype=torch.float32),
              torch.as_tensor(rig.bone_pivot[j], dtype=torch.float32),
              torch.as_tensor(rig.bone_weights[:, j], dtype=torch.float32)[:, None])
             for j in range(len(rig.bone_names))]

    def evaluate(values: torch.Tensor) -> torch.Tensor:
        pts = basis[None] + (values[:, :nk] @ deltas).reshape(-1, nv, 3)
        for j, (axis, pivot, w) in enumerate(bones):
            ang = values[:, nk + j][:, None, None]
            rel = pts - pivot
            cross = torch.cross(axis.expand_as(rel), rel, dim=-1)
            dot = (rel * axis).sum(-1, keepdim=True)
            turned = rel * torch.cos(ang) + cross * torch.sin(ang) + axis * dot * (1 - torch.cos(ang))
            pts = pts + w * (turned + pivot - pts)
        return pts
    return evaluate


class CharacterMesh2Rig(torch.nn.Module):
    """MLP with two hidden layers (paper 3.2): normalized landmark features -> controls in their ranges."""

    def __init__(self, n_in: int, n_out: int, hidden: int = 192):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(n_in, hidden), torch.nn.SiLU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.SiLU(),
                                       torch.nn.Linear(hidden, n_out))
        self.register_buffer("mean", torch.zeros(n_in))
        self.register_buffer("std", torch.ones(n_in))
        self.register_buffer("lo", torch.zeros(n_out))
        self.register_buffer("hi", torch.ones(n_out))

    def forward(self, feats: torch.Tensor, noise: float = 0.0) -> torch.Tensor:
        x = (feats - self.mean) / self.std
        if noise > 0:
            x = x + noise * torch.randn_like(x)
        u = self.net(x).clamp(0.0, 1.0)
        return self.lo + u * (self.hi - self.lo)


CONTACT_MM = 1.0  # lips closer than this "meet" (the measure of DESIGN.md); the carry keeps that line


def carry_gap_mm(gap_mm: np.ndarray, t_rest: float, c_rest: float, ratio: float, contact: bool = True) -> np.ndarray:
    """Template lip gap (mm) -> this head's (mm), increasing and continuous.

    Wide openings scale with the mouths' width `ratio` beyond the rest gaps (template `t_rest` ->
    this head's `c_rest`). The centre gap (`contact`) keeps CONTACT_MM where it is: lips that meet
    on the template meet here and no others, so a template rest gap above the line maps just above
    it on a head whose lips rest closed (they part a little at rest rather than count as sealed). A
    side pair (not `contact`) maps 0 to its own resting contact and rest to rest.
    """
    g = np.asarray(gap_mm, np.float64)
    if contact:
        if t_rest > CONTACT_MM:
            knots = [(0.0, 0.0), (CONTACT_MM, CONTACT_MM), (t_rest, max(c_rest, 1.1 * CONTACT_MM))]
        else:
            knots = [(0.0, 0.0), (t_rest, min(c_rest, CONTACT_MM))]
    else:
        knots = [(0.0, min(c_rest, 0.0)), (max(t_rest, 1e-6), c_rest)]
    xs, ys = np.array(knots).T
    ys = np.maximum.accumulate(ys)
    return np.where(g <= xs[-1], np.interp(g, xs, ys), ys[-1] + ratio * (g - xs[-1]))


@dataclass
class FitReport:
    samples: int
    sigma: float
    seconds: float
    controls: list[str]
    held_out_mm: float          # mean landmark error on held-out rig samples (MLP + solve), millimetres
    held_out_max_mm: float
    held_out_gap_mm: float      # mean |centre gap error| on held-out samples
    mlp_only_mm: float          # the same without the per-frame solve
    transfer_mm: float          # mean landmark error on template speech motion carried over (not all representable)
    transfer_gap_mm: float

    def summary(self) -> str:
        return (f"{len(self.controls)} controls, {self.samples} samples, sigma {self.sigma:g}, "
                f"held-out error {self.held_out_mm:.2f} mm (max {self.held_out_max_mm:.2f}, lip gap "
                f"{self.held_out_gap_mm:.2f} mm), {self.seconds:.1f} s")


@dataclass
class CharacterFit:
    """A fitted character: its rig on the landmarks, frame, Mesh2Rig and what it was fitted on."""

    rig: RigModel               # mouth controls only, landmark vertices only
    landmarks: Landmarks        # indices into rig's vertices
    landmark_vertices: dict[str, np.ndarray]   # indices into the head mesh (what is stored as groups)
    frame: MouthFrame
    rest: np.ndarray            # (L, 3)
    net: CharacterMesh2Rig
    fingerprint: str
    report: FitReport | None = None
    solve_steps: int = 100
    solve_prior: float = 0.05

    def predict(self, feats: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.net(torch.as_tensor(np.asarray(feats), dtype=torch.float32)).double().numpy()

    def solve(self, feats: np.ndarray, steps: int | None = None) -> np.ndarray:
        """Controls for (N, F) target features: Mesh2Rig, then bounded least squares in mesh space.

        The MLP picks a natural mix of controls; a bounded least-squares solve (`steps` FISTA
        iterations per Gauss-Newton step, `character_fit.solve_controls`) then pulls the weighted
        landmark and lip-gap error down, staying near the MLP's mix (prior weight `solve_prior`),
        so gaps the rig can make are made exactly.
        """
        init = self.predict(feats)
        n_steps = self.solve_steps if steps is None else steps
        if n_steps <= 0 or not len(init):
            return init
        return solve_controls(self.rig, self.landmarks, self.frame, self.rest, np.asarray(feats, np.float64), init,
                              self.solve_prior * 1e-3, n_steps)

    def carry(self, template_feats: np.ndarray) -> np.ndarray:
        """Template features -> this head's target features.

        Offsets carry as they are (mouth widths). Lip gaps carry by `carry_gap_mm`: the centre
        keeps the contact line (lips meet here exactly where they meet on the template), wider
        openings scale with the mouth, and the template's lips never cross this head's. The two
        heads' lips rest at different gaps, so the vertical offsets of each gap pair are then
        moved, half each, to agree with the pair's gap: the gap decides.
        """
        f = np.array(template_feats, np.float64)
        tc = template_carrier()
        t_mm = tc.frame.scale * tc.rig.unit_m * 1000.0
        c_mm = self.frame.scale * self.rig.unit_m * 1000.0
        rest_gap = lip_gaps(self.rest[None], self.frame)[0]
        t_rest = lip_gaps(tc.rest[None], tc.frame)[0]
        idx = {n: i for i, n in enumerate(LANDMARKS)}
        up = 1  # offsets are in the frame's axes: (left, up, forward) per landmark
        for k, (u, lo) in enumerate(GAP_PAIRS):
            g = 3 * len(LANDMARKS) + k
            f[:, g] = carry_gap_mm(np.maximum(f[:, g], 0.0) * t_mm, t_rest[k] * t_mm, rest_gap[k] * c_mm,
                                   c_mm / t_mm, contact=(k == 0)) / c_mm
            cu, cl = 3 * idx[u] + up, 3 * idx[lo] + up
            fix = f[:, g] - (rest_gap[k] + f[:, cu] - f[:, cl])
            f[:, cu] += 0.5 * fix
            f[:, cl] -= 0.5 * fix
        return f

    def controls_for_template(self, face_values: np.ndarray, steps: int | None = None) -> np.ndarray:
        """Template rig channel values (N, FACE_CHANNELS) -> this character's control values (N, C)."""
        return self.solve(self.carry(template_carrier().features(face_values)), steps)

    def points(self, controls: np.ndarray) -> np.ndarray:
        return self.landmarks.points(self.rig.evaluate(controls))

    def gap_m(self, controls: np.ndarray) -> np.ndarray:
        """Centre inner-lip gap in metres (the head's real scale) per row of controls."""
        return lip_gaps(self.points(controls), self.frame)[:, 0] * self.frame.scale * self.rig.unit_m


class _Adam:
    """Adam (Kingma and Ba), enough for these small problems without importing torch.optim
    (whose first use pulls in torch._dynamo: about 6 s inside Blender)."""

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps, self.t = list(params), lr, betas, eps, 0
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        for p, m, v in zip(self.params, self.m, self.v):
            if p.grad is None:
                continue
            m.mul_(b1).add_(p.grad, alpha=1 - b1)
            v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
            step = self.lr * (1 - b2 ** self.t) ** 0.5 / (1 - b1 ** self.t)
            p.addcdiv_(m, v.sqrt().add_(self.eps), value=-step)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None


def _torch_features(pts: torch.Tensor, lm_idx, rest, axes, scale) -> torch.Tensor:
    p = torch.stack([pts[:, i].mean(1) for i in lm_idx], 1)            # (N, L, 3)
    off = ((p - rest) @ axes.T / scale).reshape(len(p), -1)
    pos = {n: i for i, n in enumerate(LANDMARKS)}
    gaps = torch.stack([((p[:, pos[u]] - p[:, pos[lo]]) @ axes[1]) / scale for u, lo in GAP_PAIRS], 1)
    return torch.cat([off, gaps], 1)


def fit_character(rig: RigModel, landmarks: Landmarks, n_samples: int = 24000, sigma: float = 0.05,
                  epochs: int = 40, seed: int = 0, progress: Callable[[float], bool] | None = None) -> "CharacterFit":
    """Train this character's Mesh2Rig on samples of its rig (paper 3.2, with input noise `sigma`).

    `rig` is the whole head (all vertices, all controls); `landmarks` index its vertices.
    `progress(fraction)` is called after every epoch; returning False cancels (CharacterFitError).
    Refuses a rig that cannot open the lips (CharacterFitError).
    """
    fitter = CharacterFitter(rig, landmarks, n_samples, sigma, epochs, seed)
    while not fitter.done:
        fitter.step()
        if progress is not None and progress(fitter.steps_done / fitter.steps_total) is False:
            raise CharacterFitError("Fit to Character was cancelled; the head is unchanged")
    return fitter.result()


class _one_thread:
    """Small tensors run fastest on one thread; more threads spin against each other (measured
    5.5 ms vs 35 ms per training step on a loaded 2-core machine)."""

    def __enter__(self):
        self.n = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.n)


class CharacterFitter:
    """The fit in steps (one epoch each), so a UI can show progress and cancel between them.

    Construction samples the rig (random sparse control vectors, sealed lips made on purpose)
    and evaluates the landmarks; `step` trains one epoch; `result` evaluates on held-out samples.
    """

    def __init__(self, rig: RigModel, landmarks: Landmarks, n_samples: int = 24000, sigma: float = 0.05,
                 epochs: int = 40, seed: int = 0):
        self.t0 = time.perf_counter()
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        frame = mouth_frame(rig, landmarks)
        keep = mouth_controls(rig, landmarks, frame)
        if landmarks.opener not in keep:
            keep = np.unique(np.append(keep, landmarks.opener))
        sub, local = restrict(rig.select(keep), landmarks)
        local = Landmarks(local.vertices, local.source, int(np.nonzero(keep == landmarks.opener)[0][0]))
        sub = orient_opener(sub, local, frame)
        _check_expressive(sub, local, frame)
        vals = close_some(sub, local, frame, sample_controls(sub, n_samples, rng, local.opener), rng)
        rest = local.points(sub.basis)
        feats = features(local.points(sub.evaluate(vals)), rest, frame)
        n_val = max(200, n_samples // 20)
        net = CharacterMesh2Rig(feats.shape[1], sub.n_controls)
        net.mean.copy_(torch.as_tensor(feats[n_val:].mean(0), dtype=torch.float32))
        net.std.copy_(torch.as_tensor(feats[n_val:].std(0) + 1e-4, dtype=torch.float32))
        net.lo.copy_(torch.as_tensor(sub.ranges[:, 0], dtype=torch.float32))
        net.hi.copy_(torch.as_tensor(sub.ranges[:, 1], dtype=torch.float32))
        self.fit = CharacterFit(sub, local, {n: landmarks.vertices[n] for n in LANDMARKS}, frame, rest, net,
                                rig_fingerprint(rig))
        self.held_out = (feats[:n_val], vals[:n_val])
        self.train = (torch.as_tensor(feats[n_val:], dtype=torch.float32), torch.as_tensor(vals[n_val:], dtype=torch.float32))
        self.sigma, self.n_samples, self.steps_total, self.steps_done = sigma, len(vals), epochs, 0
        self.opt = _Adam(net.parameters(), lr=2e-3)
        self.evaluate = torch_rig(sub)
        self.loss = float("nan")

    @property
    def done(self) -> bool:
        return self.steps_done >= self.steps_total

    def step(self) -> float:
        """One epoch of training; returns its mean loss."""
        fit, (x_all, y_all) = self.fit, self.train
        lm_idx = [torch.as_tensor(fit.landmarks.vertices[n]) for n in LANDMARKS]
        axes = torch.as_tensor(fit.frame.axes, dtype=torch.float32)
        rest = torch.as_tensor(fit.rest, dtype=torch.float32)
        w = torch.as_tensor(feature_weights(), dtype=torch.float32).sqrt()
        span = (fit.net.hi - fit.net.lo).clamp_min(1e-6)
        self.opt.lr = 2e-3 * 0.5 * (1 + np.cos(np.pi * self.steps_done / self.steps_total))  # cosine decay
        total, batch = 0.0, 512
        fit.net.train()
        with _one_thread():
            perm = torch.randperm(len(x_all))
            for lo in range(0, len(perm), batch):
                idx = perm[lo:lo + batch]
                pred = fit.net(x_all[idx], self.sigma)
                f = _torch_features(self.evaluate(pred), lm_idx, rest, axes, float(fit.frame.scale))
                # mesh-space loss (what the paper evaluates), plus a little rig loss to pick natural mixes
                loss = (((f - x_all[idx]) * w) ** 2).sum(1).mean() + 0.01 * (((pred - y_all[idx]) / span) ** 2).mean()
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
                total += float(loss.detach()) * len(idx)
        fit.net.eval()
        self.steps_done += 1
        self.loss = total / len(x_all)
        return self.loss

    def result(self) -> "CharacterFit":
        feats, vals = self.held_out
        self.fit.report = _evaluate(self.fit, feats, vals, self.sigma, self.n_samples, self.t0)
        return self.fit


def _evaluate(fit: CharacterFit, feats, vals, sigma, n, t0) -> FitReport:
    mm = fit.frame.scale * fit.rig.unit_m * 1000.0
    truth = fit.points(vals)

    def err(ctrl):
        p = fit.points(ctrl)
        lm = np.linalg.norm(p - truth, axis=-1) * fit.rig.unit_m * 1000.0
        gap = np.abs(lip_gaps(p, fit.frame)[:, 0] - lip_gaps(truth, fit.frame)[:, 0]) * mm
        return lm, gap

    lm_mlp, _ = err(fit.predict(feats))
    lm, gap = err(fit.solve(feats))
    tc = template_carrier()
    speech = speechlike_template_values(np.random.default_rng(1), 400)
    tf = fit.carry(tc.features(speech))
    got = features(fit.points(fit.solve(tf)), fit.rest, fit.frame)
    t_err = np.linalg.norm((got[:, :-3] - tf[:, :-3]).reshape(len(tf), -1, 3), axis=-1) * mm
    t_gap = np.abs(got[:, -3] - tf[:, -3]) * mm
    return FitReport(n, sigma, time.perf_counter() - t0, [c for c in fit.rig.control_names],
                     float(lm.mean()), float(lm.max()), float(gap.mean()), float(lm_mlp.mean()),
                     float(t_err.mean()), float(t_gap.mean()))
