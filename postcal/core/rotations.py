"""Rotations and similarities shared by the adjustment, the simulator and model formation."""

from __future__ import annotations

import numpy as np


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3) (axis times angle, rad):
    R = I + sin(a) [k]x + (1 - cos(a)) [k]x^2."""
    w = np.atleast_2d(w)
    angle = np.linalg.norm(w, axis=1)
    k = w / np.where(angle > 0, angle, 1.0)[:, None]
    Kx = np.zeros((w.shape[0], 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx -= Kx.transpose(0, 2, 1)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    R: np.ndarray = np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)
    return R


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama) dst ~ md + scale Rm (src - ms).

    Returns (scale, Rm (3, 3), ms (3,), md (3,)), ms and md the centroids of src and dst.
    """
    ms, md = src.mean(0), dst.mean(0)
    a, c = src - ms, dst - md
    U, S, Vt = np.linalg.svd(c.T @ a)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    Rm = U @ D @ Vt
    scale = np.trace(np.diag(S) @ D) / (a * a).sum()
    return scale, Rm, ms, md


def rotate(v: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Active rotation of vectors v (n, 3) by one rotation vector (3,) (:func:`rodrigues`)."""
    out: np.ndarray = np.asarray(v, dtype=float) @ rodrigues(np.asarray(rotvec, dtype=float))[0].T
    return out
