"""Image noise of blocks formed from one measurement per photo and point (``postcal form``).

A model formed from photos L and R uses one measurement of every point in each photo; the next
model of the strip uses the same measurements of photo R again (as its left photo).  The image
noise of a shared photo therefore enters both models: their intersected coordinates of the same
points and both relative orientations (RO).  :mod:`postcal.adjustment.stochastic` treats the noise of every
model as its own; this module propagates the noise of the photo measurements themselves.

Measurement j (photo p, point P) has the tangent errors e_j = (dm, dn) in ground-horizontal axes
(sd sigma_t = image_sd / f each, independent; the image x and y errors divided by f, near-
vertical photos).  In model k, whose left or right photo is p, they are the tangent errors
R2_k^T e_j of that ray (R2_k the horizontal part of the model's axes).  With the intersection
Jacobian A (3 x 4), the RO columns C = A J_t and the y-parallax design b of
:mod:`postcal.adjustment.stochastic`, row i = (model k, point P) moves by

    dX_i = R_k (A_i E_i e + C_i rho_k),   rho_k = -N_k^-1 sum_{Q in k} b_Q s^T E_Q e,

E_i picking the two measurements of row i (left, right) and s^T = (0, 1, 0, -1) their
y-parallax.  J (3n x 2m, sparse: a row loads the measurements of its model's two photos) gives
the photo-level covariance of the block, Cov(dX) = sigma_t^2 J J^T: the rows of two models that
share a photo are correlated (through the shared measurements of their common points and
through both ROs).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..core.block import IMAGE_SD_COLUMN, Block
from ..core.geometry import Geometry
from ..stats.normals import Normals
from .adjust import Observations, State
from .normals import whitened_design
from .stochastic import intersection_jacobian, parallax_design, tangent_jacobian


@dataclass(frozen=True)
class PhotoNoise:
    """The photo measurements of a block's rows and their propagation (per unit sigma_t)."""

    photo: np.ndarray  # (m,) photo id of each measurement (str)
    point: np.ndarray  # (m,) block point index of each measurement
    J: sp.csr_matrix  # (3n, 2m) row coordinates (ground, m) by the tangent errors (rad)

    def covariance(self, rows: np.ndarray | None = None) -> sp.csr_matrix:
        """sigma_t^-2 Cov of the coordinates of ``rows`` (all rows: None), (3r, 3r), m^2."""
        J = self.J
        if rows is not None:
            eq = (3 * np.asarray(rows)[:, None] + np.arange(3)).ravel()
            J = J[eq]
        out: sp.csr_matrix = (J @ J.T).tocsr()
        return out




def formed_from_photos(block: Block) -> bool:
    """The block was formed from one measurement per photo and point (``postcal form`` wrote
    the column :data:`~postcal.core.block.IMAGE_SD_COLUMN`): two models whose pc rows name the same photo share its
    measurements."""
    return IMAGE_SD_COLUMN in block.table.column_names


def model_photos(block: Block) -> tuple[np.ndarray, np.ndarray]:
    """(M,) left and (M,) right photo id of every model: the point ids of its pc rows."""
    pid = block.point_ids[block.row_point]
    return pid[block.left_pc_row].astype(str), pid[block.right_pc_row].astype(str)


def photo_noise(block: Block, geom: Geometry, y_convention: str) -> PhotoNoise:
    """The propagation of the photo measurements' noise to every row (pc rows: zero).

    A model with fewer than 6 points has no overdetermined RO: only its intersection term.
    """
    act = geom.active
    rows = np.flatnonzero(act)
    k = block.row_model[rows]
    left, right = model_photos(block)
    # the measurements: (photo, point) of the left and right ray of every active row
    ph = np.concatenate([left[k], right[k]])
    pt = np.concatenate([block.row_point[rows]] * 2)
    keys = np.char.add(np.char.add(ph.astype(str), "\x00"), pt.astype(str))
    uniq, first, meas = np.unique(keys, return_index=True, return_inverse=True)
    mL, mR = meas[:rows.size], meas[rows.size:]
    n_meas = uniq.size
    A = intersection_jacobian(geom.mL[rows], geom.nL[rows], geom.mR[rows], geom.nR[rows],
                              geom.h[rows], geom.t[rows], y_convention)  # (r, 3, 4)
    Jt = tangent_jacobian(geom.mL[rows], geom.nL[rows], geom.mR[rows], geom.nR[rows])
    C = A @ Jt  # (r, 3, 5)
    B = parallax_design(geom.mL[rows], geom.nL[rows], geom.mR[rows], geom.nR[rows])  # (r, 5)
    M = block.n_models
    N = np.zeros((M, 5, 5))
    np.add.at(N, k, B[:, :, None] * B[:, None, :])
    usable = np.bincount(k, minlength=M) >= 6
    Ninv = np.linalg.inv(np.where(usable[:, None, None], N, np.eye(5)))
    Ninv[~usable] = 0.0
    R = geom.R[k]  # (r, 3, 3) model -> ground
    R2t = geom.R[k][:, :2, :2].transpose(0, 2, 1)  # ground-horizontal -> model tangents
    # direct term: row i by its own two measurements, R_k A_i[:, side] R2_k^T
    Ag = R @ A  # (r, 3, 4)
    direct_L = Ag[:, :, 0:2] @ R2t  # (r, 3, 2)
    direct_R = Ag[:, :, 2:4] @ R2t
    # RO term: row i by the measurements of every row Q of its model:
    # -R_k C_i N_k^-1 b_Q (s_L^T R2^T e_L(Q) + s_R^T R2^T e_R(Q)), s_L = (0, 1), s_R = (0, -1)
    order = np.argsort(k, kind="stable")
    cnt = np.bincount(k, minlength=M)
    start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    ii = np.repeat(order, cnt[k[order]])  # every row i ...
    span = cnt[k[order]]
    offs = np.arange(ii.size) - np.repeat(np.cumsum(span) - span, span)
    qq = order[start[k[ii]] + offs]  # ... with every row Q of its model
    Cg = R @ C  # (r, 3, 5)
    g = -np.einsum("pij,pj->pi", Cg[ii] @ Ninv[k[ii]], B[qq])  # (pairs, 3): by eps_Q
    ny = R2t[:, 1, :]  # (r, 2): dn of a ray in model k by its ground-horizontal tangent errors
    ro_L = g[:, :, None] * ny[qq][:, None, :]  # (pairs, 3, 2) by e of the left ray of Q
    ro_R = -ro_L  # eps = dn_L - dn_R
    eq = 3 * rows[:, None, None] + np.arange(3)[None, :, None]  # (r, 3, 1)
    cols = 2 * np.arange(n_meas)
    parts_r, parts_c, parts_v = [], [], []
    for vals, rr, mm in ((direct_L, np.arange(rows.size), mL), (direct_R, np.arange(rows.size), mR),
                         (ro_L, ii, mL[qq]), (ro_R, ii, mR[qq])):
        parts_r.append(np.broadcast_to(eq[rr], vals.shape).ravel())
        parts_c.append(np.broadcast_to(cols[mm][:, None, None] + np.arange(2)[None, None, :],
                                       vals.shape).ravel())
        parts_v.append(vals.ravel())
    J = sp.csr_matrix((np.concatenate(parts_v), (np.concatenate(parts_r), np.concatenate(parts_c))),
                      shape=(3 * block.kind.size, 2 * n_meas))
    J.sum_duplicates()
    return PhotoNoise(ph[first], pt[first], J)


def photo_normals(obs: Observations, state: State, G: np.ndarray, noise: PhotoNoise,
                  sigma_t: float, sd: tuple[float, float], exact: np.ndarray,
                  exact_sd: float) -> Normals:
    """Normal equations of the deformation parameters with the photo-level image noise.

    The model coordinates of the rows of ``obs`` are observed as

        x_i = S_k(X_P) - G_i u + sigma_t J_i e + eps_i,   e ~ N(0, I),

    with S_k the similarity of model k, J the propagation of the photo measurements
    (:func:`photo_noise`, per unit tangent sd), e the tangent errors of every measurement in
    units of sigma_t and eps the independent part of a model coordinate (sd ``sd`` = (X/Y, Z) in
    m; ``exact_sd`` for the ``exact`` rows, the projection centres).  The measurement errors are
    unknowns with the prior e = 0 + v (unit weight): eliminating them weights the rows with the
    inverse of sigma_t^2 J J^T + Cov(eps), the covariance in which the models that share a photo
    are correlated.  The similarities, the points and e are eliminated (sparse LU of their
    normal matrix); what remains are the normal equations of u at ``state`` (u = 0).

    Parameters
    ----------
    obs : the rows (their numbering, control and datum; its weights and image-noise fields are
        not used).
    state : the linearisation point (similarities and points; its RO errors are not used).
    G : (n, 3, K) ground Jacobian of the deformation parameters of the rows.
    noise : the photo measurements of the block (:func:`photo_noise`).
    sigma_t : sd of an image coordinate divided by the focal length, rad.
    """
    n, M = obs.model.size, obs.n_models
    K = G.shape[2]
    unit = replace(obs, w=np.ones(3), ro_L=None, ro_W=None, img_cov=None)
    plain = replace(state, z=None)
    A, r, _ = whitened_design(unit, plain, G, np.zeros(n, dtype=int), 1)  # unit weights: unwhitened
    eq = (3 * obs.rows[:, None] + np.arange(3)).ravel()
    Je = sigma_t * noise.J[eq]
    keep = np.flatnonzero(np.asarray(abs(Je).sum(axis=0)).ravel() > 0)  # measurements used
    Je = Je[:, keep]
    m = keep.size
    w = np.where(np.repeat(exact, 3), 1.0 / exact_sd, np.tile(1.0 / np.array([sd[0], sd[0], sd[1]]), n))
    Wr = sp.diags(w)
    ctrl = np.flatnonzero(obs.ctrl_w.ravel() > 0)
    n_cols = A.shape[1]
    wc = np.sqrt(obs.ctrl_w.ravel()[ctrl])
    C = sp.csr_matrix((wc, (np.arange(ctrl.size), n_cols - 3 * obs.point_ids.size + ctrl)),
                      shape=(ctrl.size, n_cols))
    r_c = wc * (state.X.ravel()[ctrl] - np.nan_to_num(obs.ctrl_xyz).ravel()[ctrl])
    Afull = sp.vstack([sp.hstack([Wr @ A, Wr @ Je]), sp.hstack([C, sp.csr_matrix((ctrl.size, m))]),
                       sp.hstack([sp.csr_matrix((m, n_cols)), sp.identity(m)])], format="csc")
    rfull = np.concatenate([w * r, r_c, np.zeros(m)])
    first_u = 7 * M
    cols = np.arange(Afull.shape[1])
    fixed = 0 if obs.datum == "control" else 7
    is_u = (cols >= first_u) & (cols < first_u + K)
    rest = cols[(cols >= fixed) & ~is_u]
    ucols = cols[is_u]
    Ar, Au = Afull[:, rest], Afull[:, ucols]
    # equilibrated columns: shifts, rotations and measurement errors differ by orders of magnitude
    norm = np.sqrt(np.asarray(Ar.multiply(Ar).sum(axis=0)).ravel())
    D = sp.diags(1.0 / np.where(norm > 0, norm, 1.0))
    Ars = (Ar @ D).tocsc()
    lu = splu((Ars.T @ Ars).tocsc())
    Nru = np.asarray((Ars.T @ Au).todense())
    br = -(Ars.T @ rfull)
    X = lu.solve(np.column_stack([Nru, br]))
    Nuu = np.asarray((Au.T @ Au).todense())
    bu = -(Au.T @ rfull)
    N_u = Nuu - Nru.T @ X[:, :K]
    n_u = bu - Nru.T @ X[:, K]
    lPl = float(rfull @ rfull - br @ X[:, K])
    n_obs = 3 * n + ctrl.size - 3 * obs.point_ids.size - (7 * M - fixed)
    return Normals(0.5 * (N_u + N_u.T), n_u, lPl, n_obs)
