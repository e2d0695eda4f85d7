"""Whitening of correlated tie pairs: 3 x 3 Cholesky factors and their inverses in closed
form, and the rows of each pair multiplied by the inverse factor of its covariance.
"""

from __future__ import annotations

import numpy as np


def cholesky3(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of a stack (g, 3, 3) of positive definite matrices, in closed
    form (np.linalg.cholesky loops in C per matrix: many times slower for 3 x 3 stacks)."""
    out = np.zeros_like(a)
    with np.errstate(invalid="ignore", divide="ignore"):
        l00 = np.sqrt(a[:, 0, 0])
        l10, l20 = a[:, 1, 0] / l00, a[:, 2, 0] / l00
        l11 = np.sqrt(a[:, 1, 1] - l10 * l10)
        l21 = (a[:, 2, 1] - l20 * l10) / l11
        l22 = np.sqrt(a[:, 2, 2] - l20 * l20 - l21 * l21)
    if not (np.isfinite(l22).all() and (l22 > 0).all() and (l11 > 0).all() and (l00 > 0).all()):
        raise np.linalg.LinAlgError("a pair covariance is not positive definite")
    out[:, 0, 0], out[:, 1, 0], out[:, 2, 0] = l00, l10, l20
    out[:, 1, 1], out[:, 2, 1], out[:, 2, 2] = l11, l21, l22
    return out


def inverse_lower3(c: np.ndarray) -> np.ndarray:
    """Inverses of a stack (g, 3, 3) of lower triangular matrices, in closed form."""
    out = np.zeros_like(c)
    i00, i11, i22 = 1.0 / c[:, 0, 0], 1.0 / c[:, 1, 1], 1.0 / c[:, 2, 2]
    out[:, 0, 0], out[:, 1, 1], out[:, 2, 2] = i00, i11, i22
    out[:, 1, 0] = -c[:, 1, 0] * i00 * i11
    out[:, 2, 1] = -c[:, 2, 1] * i11 * i22
    out[:, 2, 0] = (c[:, 1, 0] * c[:, 2, 1] - c[:, 1, 1] * c[:, 2, 0]) * i00 * i11 * i22
    return out


def pair_whitening(V: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F (g, 3, 3) with F Sigma_p F^T = I and its inverse, the Cholesky factor of
    Sigma_p = sum_k s_k V[k, p] (V: (3, g, 3, 3))."""
    sigma = s[0] * V[0] + s[1] * V[1] + s[2] * V[2]
    chol = cholesky3(sigma)
    return inverse_lower3(chol), chol


def whiten_pairs(F: np.ndarray, Aw: np.ndarray, lw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows (3 per pair) multiplied pair by pair by F (g, 3, 3)."""
    g = F.shape[0]
    A = (F @ Aw.reshape(g, 3, -1)).reshape(3 * g, -1)
    l = (F @ lw.reshape(g, 3, 1)).reshape(-1)
    return A, l
