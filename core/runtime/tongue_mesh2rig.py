"""Tongue Mesh2Rig (paper 3.2): least squares on a degree-3 polynomial of the tongue's offsets.

A cubic in every vertex coordinate would have millions of terms, so the offsets are first
projected on their leading principal components; the cubic is fit on those. Outputs are clipped
to the range seen in training because, as the paper found, unclipped cubics reach extreme poses.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations_with_replacement

import numpy as np

N_COMPONENTS = 8
DEGREE = 3
RIDGE = 1e-4
RANK_TOL = 1e-3  # singular values below this share of the largest are noise
FIT_ROWS = 65536  # frames summed at a time in `fit`


def _monomials(n_vars: int, degree: int) -> list[tuple[int, ...]]:
    return [c for d in range(degree + 1) for c in combinations_with_replacement(range(n_vars), d)]


@lru_cache(maxsize=8)
def _monomial_index(n_vars: int, degree: int) -> tuple[np.ndarray, ...]:
    """Per factor position, the variable of each monomial; n_vars (a column of ones) pads lower degrees."""
    padded = np.array([m + (n_vars,) * (degree - len(m)) for m in _monomials(n_vars, degree)], np.int64)
    return tuple(padded[:, i] for i in range(degree))


def _poly_features(x: np.ndarray, degree: int) -> np.ndarray:
    """(N, n_terms): every monomial of degree <= `degree` of the columns of x, in `_monomials` order."""
    xp = np.concatenate([x, np.ones((len(x), 1), x.dtype)], axis=1)
    idx = _monomial_index(x.shape[1], degree)
    out = xp[:, idx[0]]
    for i in idx[1:]:
        out = out * xp[:, i]
    return out


@dataclass
class TongueMesh2Rig:
    mean: np.ndarray        # (D,) mean tongue offset
    components: np.ndarray  # (k, D) principal directions, scaled so projections have unit variance
    coef: np.ndarray        # (n_terms, P) polynomial coefficients
    lo: np.ndarray          # (P,) smallest rig value seen in training
    hi: np.ndarray          # (P,) largest

    @classmethod
    def fit(cls, offsets: np.ndarray, rig: np.ndarray, n_components: int = N_COMPONENTS) -> "TongueMesh2Rig":
        """offsets (N, D) tongue mesh offsets, rig (N, P) tongue rig values of the same frames.

        Solved from sums over FIT_ROWS rows at a time (the offsets' covariance for the principal
        directions, the normal equations for the cubic), so a corpus' gold frames need no float64 copy
        of the whole (N, D) array: an SVD of it went past 24 GB on the 2026-12-23 corpus."""
        n = len(offsets)
        chunks = [slice(a, min(n, a + FIT_ROWS)) for a in range(0, n, FIT_ROWS)]
        mean = sum(offsets[c].astype(np.float64).sum(0) for c in chunks) / n
        cov = sum((x := offsets[c].astype(np.float64) - mean).T @ x for c in chunks)
        eig, vec = np.linalg.eigh(cov)
        s = np.sqrt(np.maximum(eig[::-1], 0.0))  # the centred offsets' singular values, largest first
        vt = vec[:, ::-1].T
        # only directions the data really spans: scaling a near-zero one to unit variance would
        # turn any noise along it (a cVAE's output always has some) into an extreme pose
        k = min(n_components, int((s > RANK_TOL * s[0]).sum()))
        components = vt[:k] / (s[:k, None] / np.sqrt(n) + 1e-12)
        n_terms = len(_monomials(k, DEGREE))
        gram = RIDGE * n * np.eye(n_terms)
        moment = np.zeros((n_terms, rig.shape[1]))
        for c in chunks:
            feats = _poly_features((offsets[c].astype(np.float64) - mean) @ components.T, DEGREE)
            gram += feats.T @ feats
            moment += feats.T @ rig[c].astype(np.float64)
        coef = np.linalg.solve(gram, moment)
        # rounded to float32 now, as a bundle stores them, so a saved model computes what this one does
        return cls(*(np.float64(np.float32(a)) for a in (mean, components, coef, rig.min(0), rig.max(0))))

    def __call__(self, offsets: np.ndarray) -> np.ndarray:
        return self.from_projection((offsets.astype(np.float64) - self.mean) @ self.components.T)

    def from_projection(self, proj: np.ndarray) -> np.ndarray:
        """The rig values of tongue offsets already projected on `components` (the fast path folds the
        projection into the decoder's output layer)."""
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
