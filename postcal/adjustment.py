"""The independent-model block adjustment, plain or self-calibrating (docs/method.md section 6).

Observation equation of model point P in model k (3 components, ground frame, centred)::

    X_P = c_k + t_k + s_k Q_k (x_kP - G_kP u - c_k) + v_kP

with x_kP the model coordinates as read (already placed near the ground by an earlier
adjustment, so they serve as linearisation point), c_k the model's centroid, t_k, Q_k, s_k its
similarity (shift, rotation, scale), G_kP = R_k J_kP the ground Jacobian of the deformation and u
the deformation parameters (absent in the plain adjustment).  Control: X_P = X_ref + v for every
controlled coordinate.  Gauss-Newton on the increments (dt, dw, dl) per model, dX per point and du,
rotations composed (Q <- exp([dw]x) Q).

The normal equations are sparse: the point blocks are diagonal and eliminated first (Schur
complement), the reduced model system (banded along strips, coupled across strips) is factorised
with SuperLU, and the few deformation columns are eliminated last into a K x K system
(:class:`~postcal.estimation.Normals`), which the estimator shared with the direct method solves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import ComputationError
from .estimation import Normals


@dataclass(frozen=True)
class Control:
    """Reference coordinates of control and check points (control.csv)."""

    source: str  # file name for messages
    point_ids: np.ndarray  # (c,) point ids (str)
    xyz: np.ndarray  # (c, 3) reference coordinates, m
    sd: np.ndarray  # (c, 3) sd of each coordinate, m; NaN: that coordinate is not controlled


@dataclass(frozen=True)
class Observations:
    """The rows of a (sub-)block that enter an adjustment, in local numbering, centred."""

    rows: np.ndarray  # (n,) rows of the block
    model: np.ndarray  # (n,) local model index 0..M-1
    point: np.ndarray  # (n,) local point index 0..P-1
    x: np.ndarray  # (n, 3) model coordinates as read, centred, m
    n_models: int
    point_ids: np.ndarray  # (P,) block point index of each local point
    ctrl_xyz: np.ndarray  # (P, 3) reference coordinates (centred), NaN where not controlled
    ctrl_w: np.ndarray  # (P, 3) weights 1/sd^2 of the control, 0 where not controlled
    w: np.ndarray  # (3,) weights 1/sd^2 of a model coordinate in X, Y, Z
    centre: np.ndarray  # (3,) block centroid subtracted from every coordinate
    datum: str  # "control" or "free"


@dataclass
class State:
    """Similarity of every model and coordinates of every point (centred)."""

    t: np.ndarray  # (M, 3) shift, m
    Q: np.ndarray  # (M, 3, 3) rotation
    s: np.ndarray  # (M,) scale
    c: np.ndarray  # (M, 3) centroid of each model's rows, m
    X: np.ndarray  # (P, 3) points, m

    def place(self, obs: Observations, y: np.ndarray) -> np.ndarray:
        """S_k(y) for every row: the model coordinates y moved by their model's similarity."""
        k = obs.model
        return self.c[k] + self.t[k] + self.s[k, None] * np.einsum(
            "nij,nj->ni", self.Q[k], y - self.c[k])


@dataclass(frozen=True)
class Reduced:
    """Normal equations after eliminating points and models: those of u, and the back-substitution."""

    normals: Normals  # in the u columns given (K or K x groups)
    lu: object  # SuperLU factor of the model system
    N_mu: np.ndarray  # (7M_free, k) coupling of models and u
    b_m: np.ndarray  # (7M_free,) reduced right-hand side of the models
    N_ap: sp.csr_matrix  # coupling of (models, u) with points
    b_p: np.ndarray  # (3P,) point right-hand side
    d_p: np.ndarray  # (3P,) diagonal point normal matrix
    free: np.ndarray  # indices of the model unknowns that are not fixed by the datum


def observations(xyz: np.ndarray, row_model: np.ndarray, row_point: np.ndarray,
                 rows: np.ndarray, control: dict[int, tuple[np.ndarray, np.ndarray]],
                 sd: tuple[float, float]) -> Observations:
    """Select the rows that tie (point in two or more models, or controlled) and renumber.

    ``control`` maps block point index -> (reference xyz, sd xyz with NaN = not controlled).
    The datum is "control" when the control fixes a similarity (two planimetric and three
    height coordinates), else "free": the first model is held fixed and the control unused.
    """
    rows = np.asarray(rows)
    pts = row_point[rows]
    n_seen = np.bincount(pts, minlength=int(row_point.max()) + 1)
    controlled = np.zeros(n_seen.size, dtype=bool)
    if control:
        controlled[list(control)] = True
    keep = rows[(n_seen[pts] >= 2) | controlled[pts]]
    if keep.size == 0:
        raise ComputationError("no point is shared by two models or controlled: nothing to adjust")
    model_ids, model = np.unique(row_model[keep], return_inverse=True)
    point_ids, point = np.unique(row_point[keep], return_inverse=True)
    ctrl_xyz = np.full((point_ids.size, 3), np.nan)
    ctrl_sd = np.full((point_ids.size, 3), np.nan)
    for j, p in enumerate(point_ids):
        if p in control:
            ctrl_xyz[j], ctrl_sd[j] = control[p]
    has = np.isfinite(ctrl_sd) & np.isfinite(ctrl_xyz)
    datum = "control" if has[:, :2].all(axis=1).sum() >= 2 and has[:, 2].sum() >= 3 else "free"
    if datum == "free":
        has[:] = False
    centre = xyz[keep].mean(axis=0)
    w_ctrl = np.where(has, 1.0 / np.where(has, ctrl_sd, 1.0) ** 2, 0.0)
    w = 1.0 / np.array([sd[0], sd[0], sd[1]]) ** 2
    return Observations(keep, model, point, xyz[keep] - centre, model_ids.size, point_ids,
                        np.where(has, ctrl_xyz - centre, np.nan), w_ctrl, w, centre, datum)


def initial_state(obs: Observations) -> State:
    """Identity similarities; points at the mean of their model coordinates (or the control)."""
    M, P = obs.n_models, obs.point_ids.size
    cnt = np.bincount(obs.model, minlength=M)[:, None]
    c = np.column_stack([np.bincount(obs.model, obs.x[:, i], M) for i in range(3)]) / cnt
    npt = np.bincount(obs.point, minlength=P)[:, None]
    X = np.column_stack([np.bincount(obs.point, obs.x[:, i], P) for i in range(3)]) / npt
    ctrl = obs.ctrl_w > 0
    X[ctrl] = obs.ctrl_xyz[ctrl]
    return State(np.zeros((M, 3)), np.tile(np.eye(3), (M, 1, 1)), np.ones(M), c, X)


def _design(obs: Observations, state: State, G: np.ndarray | None, group: np.ndarray | None,
            n_groups: int) -> tuple[sp.csr_matrix, np.ndarray, int]:
    """Whitened design [models | u | points] and residuals at ``state`` (u = 0)."""
    n, M, P = obs.model.size, obs.n_models, obs.point_ids.size
    sw = np.sqrt(obs.w)
    g = state.place(obs, obs.x) - state.c[obs.model] - state.t[obs.model]  # s Q (x - c)
    zero, one = np.zeros(n), np.ones(n)
    gx, gy, gz = g.T
    # d(pred)/d(dt, dw, dl): [I, -[g]x, g]
    Am = np.stack([
        np.stack([one, zero, zero, zero, gz, -gy, gx], axis=1),
        np.stack([zero, one, zero, -gz, zero, gx, gy], axis=1),
        np.stack([zero, zero, one, gy, -gx, zero, gz], axis=1)], axis=1) * sw[None, :, None]
    eq = (3 * np.arange(n)[:, None] + np.arange(3)).ravel()  # (3n,)
    rows = [np.repeat(eq, 7)]
    cols = [(7 * obs.model[:, None, None] + np.arange(7)[None, None, :]).repeat(3, axis=1).ravel()]
    data = [Am.ravel()]
    K = 0 if G is None else G.shape[2]
    if G is not None:
        Au = -state.s[obs.model, None, None] * np.einsum("nij,njk->nik", state.Q[obs.model], G)
        Au *= sw[None, :, None]
        rows.append(np.repeat(eq, K))
        cols.append((7 * M + K * group[:, None, None] + np.arange(K)[None, None, :])
                    .repeat(3, axis=1).ravel())
        data.append(Au.ravel())
    n_u = K * n_groups
    rows.append(eq)
    cols.append(7 * M + n_u + (3 * obs.point[:, None] + np.arange(3)).ravel())
    data.append(np.tile(-sw, n))
    A = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(3 * n, 7 * M + n_u + 3 * P))
    r = ((state.place(obs, obs.x) - state.X[obs.point]) * sw).ravel()
    return A, r, n_u


def reduce(obs: Observations, state: State, G: np.ndarray | None = None,
           group: np.ndarray | None = None, n_groups: int = 1) -> Reduced:
    """Form the normal equations at ``state`` and eliminate the points, then the models.

    ``G`` (n, 3, K) is the ground Jacobian of the deformation of every row of ``obs`` and
    ``group`` (n,) the parameter group of each row (e.g. its strip), giving K x n_groups columns.
    """
    A, r, n_u = _design(obs, state, G, group if group is not None else np.zeros(obs.model.size,
                                                                                 dtype=int), n_groups)
    M, P = obs.n_models, obs.point_ids.size
    na = 7 * M + n_u
    N = (A.T @ A).tocsr()
    b = -(A.T @ r)
    dX = (state.X - np.nan_to_num(obs.ctrl_xyz)).ravel()  # control residuals X - X_ref
    wc = obs.ctrl_w.ravel()
    d_p = N.diagonal()[na:] + wc
    b_p = b[na:] - wc * dX
    N_ap = N[:na, na:]
    N_red = (N[:na, :na] - N_ap @ sp.diags(1.0 / d_p) @ N_ap.T).tocsc()
    b_red = b[:na] - N_ap @ (b_p / d_p)
    free = np.arange(7 * M) if obs.datum == "control" else np.arange(7, 7 * M)
    N_mm = N_red[free][:, free]
    try:
        # N_mm is symmetric positive definite once the datum is fixed: no pivoting, and the
        # models in their natural order (strip by strip, flight order) make it banded, with a
        # band of one strip's models: the factorisation grows linearly with the number of
        # strips (SuperLU's default COLAMD order was slower and grew faster; make bench times it)
        lu = spla.splu(N_mm.tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError as exc:  # exactly singular
        raise ComputationError(f"the block adjustment is singular ({exc}): a model is not tied "
                               "to the rest, or the control does not fix the datum") from None
    _check_rank(lu, N_mm.diagonal(), free)
    b_m = b_red[free]
    lPl = float(r @ r + (wc * dX * dX).sum() - b_p @ (b_p / d_p) - b_m @ lu.solve(b_m))
    n_obs = 3 * obs.model.size + int((wc > 0).sum()) - 3 * P - free.size
    if n_u:
        N_mu = N_red[free][:, 7 * M:].toarray()
        X = lu.solve(N_mu)
        N_u = N_red[7 * M:, 7 * M:].toarray() - N_mu.T @ X
        b_u = b_red[7 * M:] - N_mu.T @ lu.solve(b_m)
    else:
        N_mu, N_u, b_u = np.zeros((free.size, 0)), np.zeros((0, 0)), np.zeros(0)
    return Reduced(Normals(0.5 * (N_u + N_u.T), b_u, lPl, n_obs), lu, N_mu, b_m, N_ap, b_p, d_p,
                   free)


def _check_rank(lu, diag: np.ndarray, free: np.ndarray, tol: float = 1e-14) -> None:
    """A (numerically) zero pivot: a model whose position is not fixed by its ties.

    Each pivot is compared with the diagonal of its own unknown (the scales of shifts, rotations
    and scale differ by orders of magnitude): a determined unknown keeps a fair share of it.
    """
    piv = np.abs(lu.U.diagonal()) / np.maximum(np.abs(diag[lu.perm_c]), 1e-300)
    weak = np.flatnonzero(piv < tol)
    if weak.size:
        cols = free[lu.perm_c[weak]]
        models = sorted(set((cols // 7).tolist()))
        raise ComputationError(
            f"the block adjustment is singular: {len(models)} model(s) not fixed by their tie "
            "points (fewer than three well-spread points shared with the rest, or the control "
            "does not fix the datum); local model number(s) "
            f"{', '.join(map(str, models[:5]))}")


def back_substitute(red: Reduced, du: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """Model increments (M, 7) and point increments (P, 3) for a given du."""
    dm_free = red.lu.solve(red.b_m - red.N_mu @ du) if red.free.size else np.zeros(0)
    da = np.zeros(7 * M + du.size)
    da[red.free] = dm_free
    da[7 * M:] = du
    dp = (red.b_p - red.N_ap.T @ da) / red.d_p
    return da[:7 * M].reshape(M, 7), dp.reshape(-1, 3)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (M, 3, 3) of rotation vectors (M, 3)."""
    angle = np.linalg.norm(w, axis=1)
    k = w / np.where(angle > 0, angle, 1.0)[:, None]
    Kx = np.zeros((w.shape[0], 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx -= Kx.transpose(0, 2, 1)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def update(state: State, dm: np.ndarray, dp: np.ndarray) -> State:
    """Apply increments: shift, composed rotation, scale, points."""
    return State(state.t + dm[:, :3], _rodrigues(dm[:, 3:6]) @ state.Q, state.s * (1 + dm[:, 6]),
                 state.c, state.X + dp)


def iterate(obs: Observations, state: State | None = None, max_iter: int = 20,
            tol: float = 1e-7, G: np.ndarray | None = None) -> tuple[State, Reduced, int, bool]:
    """Plain adjustment (u = 0) to convergence: the largest change below ``tol`` times the
    block extent.  Returns the state, the reduced system at it (with the deformation columns
    ``G`` if given: one factorisation saved), iterations and convergence."""
    state = state or initial_state(obs)
    extent = max(float(np.ptp(obs.x, axis=0).max()), 1.0)
    for it in range(1, max_iter + 1):
        red = reduce(obs, state)
        dm, dp = back_substitute(red, np.zeros(0), obs.n_models)
        state = update(state, dm, dp)
        change = max(np.abs(dm[:, :3]).max(initial=0), np.abs(dp).max(initial=0),
                     extent * np.abs(dm[:, 3:]).max(initial=0))
        if change < tol * extent:
            return state, reduce(obs, state, G), it, True
    return state, reduce(obs, state, G), max_iter, False


# --- the adjustment of a whole block -------------------------------------------------------------


def control_map(block, control: Control | None, settings) -> tuple[dict, dict]:
    """Control observations and check references by block point index.

    Points of kind control are observations; points of kind check only evaluate.  Default sd
    from ``settings`` (config.adjustment) where control.csv has no sd columns; an empty sd
    means not controlled.
    """
    from .reading import KIND_CHECK, KIND_CONTROL

    if control is None:
        return {}, {}
    index = {pid: i for i, pid in enumerate(block.point_ids)}
    kind_of = np.full(block.point_ids.size, -1)
    kind_of[block.row_point[block.kind == KIND_CHECK]] = KIND_CHECK
    kind_of[block.row_point[block.kind == KIND_CONTROL]] = KIND_CONTROL
    default = np.array([settings.control_sd_xy, settings.control_sd_xy, settings.control_sd_z])
    ctrl, check = {}, {}
    for pid, xyz, sd in zip(control.point_ids, control.xyz, control.sd):
        p = index.get(pid)
        if p is None:
            continue
        sd = np.where(np.isnan(sd), default, sd)
        sd = np.where(np.isinf(sd), np.nan, sd)
        if kind_of[p] == KIND_CONTROL:
            ctrl[p] = (xyz, sd)
        elif kind_of[p] == KIND_CHECK:
            check[p] = xyz
    return ctrl, check


def adjust_block(block, control: Control | None, config, rows: np.ndarray | None = None):
    """Plain independent-model adjustment of ``block`` (or of its ``rows``).

    Returns an :class:`~postcal.results.AdjustResult` with the transformed model coordinates of
    every row, residuals, adjusted points, sigma0 and the check-point RMSE.
    """
    from .results import AdjustResult

    settings = config.adjustment
    ctrl, check = control_map(block, control, settings)
    rows = np.arange(block.kind.size) if rows is None else rows
    obs = observations(block.xyz, block.row_model, block.row_point, rows, ctrl,
                       (settings.sd_xy, settings.sd_z))
    state, red, it, converged = iterate(obs, None, settings.max_iterations, settings.tolerance)
    return AdjustResult.build(block, obs, state, red, it, converged, ctrl, check)


def transformed_rows(block, obs: Observations, state: State) -> np.ndarray:
    """Every row of the block moved by its model's similarity (rows of models outside the
    adjustment unchanged)."""
    out = block.xyz.copy()
    local = np.full(block.n_models, -1)
    local[np.unique(block.row_model[obs.rows])] = np.arange(obs.n_models)
    rows = np.flatnonzero(local[block.row_model] >= 0)
    k = local[block.row_model[rows]]
    y = block.xyz[rows] - obs.centre
    out[rows] = (state.c[k] + state.t[k] + state.s[k, None] *
                 np.einsum("nij,nj->ni", state.Q[k], y - state.c[k])) + obs.centre
    return out
