"""The photogrammetry both stages of the simulator share, and model formation too: projection,
the coplanarity condition, the symmetric relative orientation, intersection.

Rotation vectors (omega, -phi, -kappa) of the bundles as in docs/method.md section 1: the left
bundle (0, -phi1, -kappa1), the right (omega2, -phi2, -kappa2), the base along model x.
"""

from __future__ import annotations

import numpy as np

from ..core.block import noun
from ..core.parameters import FloatArray
from ..core.rotations import rodrigues
from ..errors import InputError


def project(C: np.ndarray, R: np.ndarray, P: np.ndarray, f: float) -> np.ndarray:
    """Image coordinates (n, 2) in mm of points P (n, 3) in photos (C, R) given per row."""
    v: FloatArray = np.einsum("nji,nj->ni", R, P - C)  # R^T (P - C): camera frame
    return -f * v[:, :2] / v[:, 2:3]




def _rays(xy: np.ndarray, rotvec: np.ndarray, f: float) -> FloatArray:
    v = np.column_stack([xy, np.full(len(xy), -f)])
    rays: FloatArray = np.einsum("nij,nj->ni", rodrigues(rotvec), v)
    return rays


def bundle_rotvecs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors of the left (0, -phi1, -kappa1) and right (omega2, -phi2, -kappa2) bundles."""
    zero = np.zeros(theta.shape[0])
    left = np.column_stack([zero, -theta[:, 0], -theta[:, 1]])
    right = np.column_stack([theta[:, 3], -theta[:, 2], -theta[:, 4]])
    return left, right


def coplanarity(theta: np.ndarray, model: np.ndarray, xl: np.ndarray, xr: np.ndarray,
                f: float) -> np.ndarray:
    """Coplanarity misclosure (n,) of every orientation point as a y-parallax in mm.

    f (n_L - n_R) with the tangents n = r_y / r_z of the left and right rays in the model frame
    (base along x), i.e. f det[b, r_L, r_R] / (r_Lz r_Rz) with b = (1, 0, 0).
    """
    left, right = bundle_rotvecs(theta)
    rl, rr = _rays(xl, left[model], f), _rays(xr, right[model], f)
    # det[b, rl, rr] with b = (1, 0, 0), scaled to a y-parallax in mm at the image
    return f * (rl[:, 1] * rr[:, 2] - rl[:, 2] * rr[:, 1]) / (rl[:, 2] * rr[:, 2])


def coplanarity_jacobian(theta: np.ndarray, model: np.ndarray, xl: np.ndarray, xr: np.ndarray,
                         f: float, h: float = 1e-7) -> np.ndarray:
    """Derivatives (n, 5) of :func:`coplanarity` by the model's 5 angles (mm/rad), central
    differences with step ``h`` rad."""
    Jc = np.empty((model.size, 5))
    for j in range(5):
        step = np.zeros(5)
        step[j] = h
        Jc[:, j] = (coplanarity(theta + step, model, xl, xr, f)
                    - coplanarity(theta - step, model, xl, xr, f)) / (2 * h)
    return Jc


def relative_orientation(model: np.ndarray, xl: np.ndarray, xr: np.ndarray, f: float,
                         n_models: int, iterations: int = 15,
                         weight: np.ndarray | None = None) -> np.ndarray:
    """Symmetric relative orientation (M, 5) of every model by Gauss-Newton on coplanarity.

    ``model`` (n,) the model of each orientation point, ``xl``, ``xr`` (n, 2) its left and right
    image coordinates in mm, ``weight`` (n,) optional weights of the y-parallaxes (1/mm^2; equal
    weights without).  Starts from zero angles; all models at once.
    """
    seen = np.bincount(model, minlength=n_models)
    if (seen < 6).any():  # five unknowns per model: fewer points leave it undetermined
        bad = np.flatnonzero(seen < 6)
        raise InputError(f"simulated {noun(bad.size, 'model')} {', '.join(map(str, bad[:5] + 1))} "
                         f"{'has' if bad.size == 1 else 'have'} fewer than 6 "
                         "points seen in both photos; the attitudes or positions scatter the photos "
                         "too much for the overlap: lower flight.attitude_sd or flight.position_sd, "
                         "or raise flight.forward_overlap")
    theta = np.zeros((n_models, 5))
    w = np.ones(model.size) if weight is None else np.asarray(weight, dtype=float)
    for _ in range(iterations):
        F = coplanarity(theta, model, xl, xr, f)
        Jc = coplanarity_jacobian(theta, model, xl, xr, f)
        N = np.zeros((n_models, 5, 5))
        np.add.at(N, model, w[:, None, None] * Jc[:, :, None] * Jc[:, None, :])
        g = np.zeros((n_models, 5))
        np.add.at(g, model, (w * F)[:, None] * Jc)
        d = -np.linalg.solve(N, g[..., None])[..., 0]
        theta = theta + d
        if np.abs(d).max() < 1e-13:
            break
    return theta


def intersect(theta: np.ndarray, model: np.ndarray, xl: np.ndarray, xr: np.ndarray, f: float,
              b: float, y_convention: str) -> np.ndarray:
    """Model coordinates (n, 3) by intersection: Z = b/(m_L - m_R), X = m_L Z, Y as set."""
    left, right = bundle_rotvecs(theta)
    rl, rr = _rays(xl, left[model], f), _rays(xr, right[model], f)
    mL, nL = rl[:, 0] / rl[:, 2], rl[:, 1] / rl[:, 2]
    mR, nR = rr[:, 0] / rr[:, 2], rr[:, 1] / rr[:, 2]
    Z = b / (mL - mR)
    Y = nL * Z if y_convention == "left" else (nL + nR) / 2 * Z
    return np.column_stack([mL * Z, Y, Z])


def ro_errors(theta_est: np.ndarray, theta_true: np.ndarray) -> np.ndarray:
    """Orientation errors (M, 5) in the model's parameters: Delta R = R_est R_true^T per bundle
    as rotation vector (omega, -phi, -kappa), the left bundle's omega (a rotation of the whole
    model about the base) taken off the right bundle's."""
    le, re_ = bundle_rotvecs(theta_est)
    lt, rt = bundle_rotvecs(theta_true)
    dl = _rotvec_of(rodrigues(le) @ rodrigues(lt).transpose(0, 2, 1))
    dr = _rotvec_of(rodrigues(re_) @ rodrigues(rt).transpose(0, 2, 1))
    return np.column_stack([-dl[:, 1], -dl[:, 2], -dr[:, 1], dr[:, 0] - dl[:, 0], -dr[:, 2]])


def _rotvec_of(Rm: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(Rm, axis1=1, axis2=2) - 1) / 2, -1, 1))
    axis = np.stack([Rm[:, 2, 1] - Rm[:, 1, 2], Rm[:, 0, 2] - Rm[:, 2, 0],
                     Rm[:, 1, 0] - Rm[:, 0, 1]], axis=1)
    s = np.sin(angle)
    k = np.where(s[:, None] > 1e-15, angle[:, None] / (2 * np.where(s > 1e-15, s, 1.0))[:, None], 0.5)
    rotvec: FloatArray = axis * k
    return rotvec
