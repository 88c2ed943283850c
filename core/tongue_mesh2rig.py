"""Tongue Mesh2Rig (paper 3.2): least squares on a degree-3 polynomial of the tongue's offsets.

A cubic in every vertex coordinate would have millions of terms, so the offsets are first
projected on their leading principal components; the cubic is fit on those. Outputs are clipped
to the range seen in training because, as the paper found, unclipped cubics reach extreme poses.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np

N_COMPONENTS = 8
DEGREE = 3
RIDGE = 1e-4


def _monomials(n_vars: int, degree: int) -> list[tuple[int, ...]]:
    return [c for d in range(degree + 1) for c in combinations_with_replacement(range(n_vars), d)]


def _poly_features(x: np.ndarray, degree: int) -> np.ndarray:
    cols = [np.prod(x[:, list(m)], axis=1) if m else np.ones(len(x)) for m in _monomials(x.shape[1], degree)]
    return np.stack(cols, axis=1)


@dataclass
class TongueMesh2Rig:
    mean: np.ndarray        # (D,) mean tongue offset
    components: np.ndarray  # (k, D) principal directions, scaled so projections have unit variance
    coef: np.ndarray        # (n_terms, P) polynomial coefficients
    lo: np.ndarray          # (P,) smallest rig value seen in training
    hi: np.ndarray          # (P,) largest

    @classmethod
    def fit(cls, offsets: np.ndarray, rig: np.ndarray, n_components: int = N_COMPONENTS) -> "TongueMesh2Rig":
        """offsets (N, D) tongue mesh offsets, rig (N, P) tongue rig values of the same frames."""
        offsets = offsets.astype(np.float64)
        mean = offsets.mean(0)
        _, s, vt = np.linalg.svd(offsets - mean, full_matrices=False)
        k = min(n_components, len(s))
        components = vt[:k] / (s[:k, None] / np.sqrt(len(offsets)) + 1e-12)
        feats = _poly_features((offsets - mean) @ components.T, DEGREE)
        gram = feats.T @ feats + RIDGE * len(feats) * np.eye(feats.shape[1])
        coef = np.linalg.solve(gram, feats.T @ rig.astype(np.float64))
        return cls(mean, components, coef, rig.min(0), rig.max(0))

    def __call__(self, offsets: np.ndarray) -> np.ndarray:
        proj = (offsets.astype(np.float64) - self.mean) @ self.components.T
        return np.clip(_poly_features(proj, DEGREE) @ self.coef, self.lo, self.hi).astype(np.float32)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {k: np.ascontiguousarray(getattr(self, k), dtype=np.float32)
                for k in ("mean", "components", "coef", "lo", "hi")}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "TongueMesh2Rig":
        k, d = arrays["components"].shape
        n_terms, p = arrays["coef"].shape
        if arrays["mean"].shape != (d,) or len(_monomials(k, DEGREE)) != n_terms:
            raise ValueError(f"tongue Mesh2Rig arrays do not fit together (components {k}x{d}, coef {n_terms}x{p})")
        return cls(*(arrays[k].astype(np.float64) for k in ("mean", "components", "coef", "lo", "hi")))
