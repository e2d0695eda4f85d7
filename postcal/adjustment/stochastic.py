"""The stochastic model of plotter output: image noise through the relative orientation.

A model's coordinates are computed from the image coordinates of its two photos, with a relative
orientation (RO) estimated from the y-parallaxes of those same points.  Image noise therefore
reaches the model coordinates twice: directly through the intersection, and through the RO
estimate, which moves every point of the model coherently.  With the vertical-photo
approximation and the model geometry (tangents m, n, height h, t = h^2/b) of
:mod:`postcal.core.geometry`, for a point P of model k with tangent errors e_P = (dm_L, dn_L, dm_R,
dn_R) (sd sigma_t = image_sd / f each, independent):

    dX_P = A_P e_P + C_P rho_k

with A_P (3 x 4) the intersection (dh = t (dm_R - dm_L), dX = h dm_L + m_L dh, dY as the Y
convention, dZ = dh), C_P = A_P J_t the RO columns of the deformation Jacobian, and the RO error
rho_k = -(B^T B)^-1 B^T eps (5), eps_P = s^T e_P = dn_L - dn_R the y-parallax error, B the rows
d(n_L - n_R)/d rho = (-m_L n_L, -m_L, m_R n_R, 1 + n_R^2, m_R).

The dense 3n x 3n covariance of a model is split exactly into a per-model part and a per-point
part by conditioning on rho_k (Cov(rho) = 2 sigma_t^2 N^-1, N = B^T B, h_P = b_P^T N^-1 b_P):

    dX_P = L_P rho_k + r_P,   L_P = C_P - a_P b_P^T / 2,   a_P = A_P s,
    Cov(r_P) = sigma_t^2 (A_P A_P^T - (h_P / 2) a_P a_P^T)

rho_k enters the adjustment as 5 unknowns per model with the prior weight N / (2 sigma_t^2), so
the normal equations keep their structure (points 3 x 3, models banded); the cross-covariances
of the r_P of one model (of the order of the RO hat matrix off-diagonals) are neglected.
Everything is in the ground frame (rotated by the model's R) and per unit sigma_t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.geometry import Geometry

S = np.array([0.0, 1.0, 0.0, -1.0])  # the y-parallax n_L - n_R of the tangent errors


@dataclass(frozen=True)
class ImageNoise:
    """Image-noise propagation of every row of a block, per unit tangent sd (sigma_t = 1)."""

    R: np.ndarray  # (n, 3, 3) covariance of the independent part r_P, ground frame, m^2 per sigma_t^2
    L: np.ndarray  # (n, 3, 5) loading of the RO error rho of the row's model, m per rad
    W: np.ndarray  # (M, 5, 5) prior weight of rho per model for sigma_t = 1: N / 2
    usable: np.ndarray  # (M,) the model has >= 6 points: its RO is overdetermined


def intersection_jacobian(mL: np.ndarray, nL: np.ndarray, mR: np.ndarray, nR: np.ndarray,
                          h: np.ndarray, t: np.ndarray, y_convention: str) -> np.ndarray:
    """A (n, 3, 4): model coordinates (m) by the tangent errors (dm_L, dn_L, dm_R, dn_R)."""
    n = mL.size
    A = np.zeros((n, 3, 4))
    A[:, 0, 0], A[:, 0, 2] = h - mL * t, mL * t  # dX = h dm_L + m_L dh
    A[:, 2, 0], A[:, 2, 2] = -t, t  # dZ = dh = t (dm_R - dm_L)
    if y_convention == "left":
        A[:, 1, 0], A[:, 1, 2], A[:, 1, 1] = -nL * t, nL * t, h
    else:  # the mean of both rays
        nm = 0.5 * (nL + nR)
        A[:, 1, 0], A[:, 1, 2] = -nm * t, nm * t
        A[:, 1, 1] = A[:, 1, 3] = 0.5 * h
    return A


def parallax_design(mL: np.ndarray, nL: np.ndarray, mR: np.ndarray, nR: np.ndarray) -> np.ndarray:
    """B (n, 5): the y-parallax n_L - n_R by the RO errors (phi1, kappa1, phi2, omega2, kappa2)."""
    out: np.ndarray = np.column_stack([-mL * nL, -mL, mR * nR, 1 + nR ** 2, mR])
    return out


def tangent_jacobian(mL: np.ndarray, nL: np.ndarray, mR: np.ndarray, nR: np.ndarray) -> np.ndarray:
    """J_t (n, 4, 5): tangent changes by the RO errors (phi1, kappa1, phi2, omega2, kappa2)."""
    J = np.zeros((mL.size, 4, 5))
    J[:, 0, 0], J[:, 0, 1] = -(1 + mL ** 2), nL
    J[:, 1, 0], J[:, 1, 1] = -mL * nL, -mL
    J[:, 2, 2], J[:, 2, 3], J[:, 2, 4] = -(1 + mR ** 2), -mR * nR, nR
    J[:, 3, 2], J[:, 3, 3], J[:, 3, 4] = -mR * nR, -(1 + nR ** 2), -mR
    return J


def image_noise(geom: Geometry, row_model: np.ndarray, n_models: int,
                y_convention: str) -> ImageNoise:
    """The propagation of image noise for every row (projection centres: zero)."""
    act = geom.active
    A = intersection_jacobian(geom.mL, geom.nL, geom.mR, geom.nR, geom.h, geom.t, y_convention)
    A[~act] = 0.0
    B = parallax_design(geom.mL, geom.nL, geom.mR, geom.nR) * act[:, None]
    N = np.zeros((n_models, 5, 5))
    np.add.at(N, row_model, B[:, :, None] * B[:, None, :])
    count = np.bincount(row_model, weights=act.astype(float), minlength=n_models)
    usable = count >= 6
    # a model without an overdetermined RO: its RO error is not modelled (zero loading)
    eye = np.eye(5) * (np.trace(N, axis1=1, axis2=2).max(initial=1.0) or 1.0)
    Ninv = np.linalg.inv(np.where(usable[:, None, None], N, eye))
    hat = np.einsum("ni,nij,nj->n", B, Ninv[row_model], B)
    a = A @ S  # (n, 3)
    C = A @ tangent_jacobian(geom.mL, geom.nL, geom.mR, geom.nR)
    L = C - 0.5 * a[:, :, None] * B[:, None, :]
    L[~usable[row_model]] = 0.0
    hat = np.where(usable[row_model], hat, 0.0)
    Rm = A @ A.transpose(0, 2, 1) - 0.5 * hat[:, None, None] * a[:, :, None] * a[:, None, :]
    Rot = geom.R[row_model]
    R_ground = Rot @ Rm @ Rot.transpose(0, 2, 1)
    L_ground = Rot @ L
    W = np.where(usable[:, None, None], 0.5 * N, 0.0)
    return ImageNoise(0.5 * (R_ground + R_ground.transpose(0, 2, 1)), L_ground, W, usable)


def model_covariance(noise: ImageNoise, rows: np.ndarray, model: int) -> np.ndarray:
    """The full (3n, 3n) covariance of the rows of one model per unit sigma_t (for tests):
    block-diagonal r parts plus L (2 N^-1) L^T."""
    L = noise.L[rows].reshape(-1, 5)
    W = noise.W[model]
    prior = np.linalg.inv(W) if noise.usable[model] else np.zeros((5, 5))
    out: np.ndarray = L @ prior @ L.T
    for i, r in enumerate(rows):
        out[3 * i:3 * i + 3, 3 * i:3 * i + 3] += noise.R[r]
    return out


def exact_covariances(geom: Geometry, row_model: np.ndarray, rows: np.ndarray,
                      y_convention: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The exact covariance of the model coordinates of ``rows`` within each of their models,
    per unit sigma_t^2, ground frame: [(positions into ``rows``, (3n, 3n) covariance), ...].

    With dX_P = A_P e_P + C_P rho and rho = -N^-1 sum_Q b_Q s^T e_Q (the RO of every active row
    of the model, also those not in ``rows``), for rows P, Q of one model:

        Cov(dX_P, dX_Q) = d_PQ A_P A_P^T - a_P b_P^T N^-1 C_Q^T - C_P N^-1 b_Q a_Q^T
                          + 2 C_P N^-1 C_Q^T,

    whose diagonal blocks are those of the split (:func:`image_noise`); the off-diagonal blocks
    are what the split neglects (about the RO hat matrix).  Projection centres: zero.
    """
    act = geom.active
    mL, nL, mR, nR = geom.mL, geom.nL, geom.mR, geom.nR
    all_rows = np.flatnonzero(act)
    B_all = parallax_design(mL, nL, mR, nR)
    N = np.zeros((int(row_model.max()) + 1 if row_model.size else 0, 5, 5))
    np.add.at(N, row_model[all_rows], B_all[all_rows, :, None] * B_all[all_rows, None, :])
    count = np.bincount(row_model[all_rows], minlength=N.shape[0])
    rows = np.asarray(rows)
    A = intersection_jacobian(mL[rows], nL[rows], mR[rows], nR[rows], geom.h[rows], geom.t[rows],
                              y_convention)
    A[~act[rows]] = 0.0
    Rot = geom.R[row_model[rows]]
    Ag = Rot @ A  # (n, 3, 4)
    Cg = Ag @ tangent_jacobian(mL[rows], nL[rows], mR[rows], nR[rows])  # (n, 3, 5)
    ag = Ag @ S  # (n, 3)
    B = B_all[rows] * act[rows, None]
    out = []
    models = row_model[rows]
    order = np.argsort(models, kind="stable")
    bounds = np.flatnonzero(np.diff(models[order])) + 1
    for pos in np.split(order, bounds):
        if pos.size == 0:
            continue
        k, n = int(models[pos[0]]), pos.size
        cov = np.zeros((n, 3, n, 3))
        cov[np.arange(n), :, np.arange(n), :] = Ag[pos] @ Ag[pos].transpose(0, 2, 1)
        if count[k] >= 6:  # an overdetermined RO: its error is modelled
            Ninv = np.linalg.inv(N[k])
            C = Cg[pos].reshape(3 * n, 5)
            U = (ag[pos, :, None] * B[pos, None, :]).reshape(3 * n, 5)
            cross = U @ Ninv @ C.T
            cov = cov.reshape(3 * n, 3 * n) + 2 * C @ Ninv @ C.T - cross - cross.T
        out.append((pos, cov.reshape(3 * n, 3 * n)))
    return out
