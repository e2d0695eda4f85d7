"""Variance components of the rigorous method, with the exact covariance of the image noise.

The rigorous adjustment weights each model's coordinates with a split of the image-noise
covariance that keeps its normal equations sparse (:mod:`postcal.adjustment.stochastic`: the relative-
orientation (RO) error as 5 unknowns per model, the rest point by point).  The split drops the
correlations of the points of one model that remain after the RO error is taken out (the RO
residuals of a model sum to zero against its 5 RO directions).  That barely changes the estimates
or their sd, but it changes the shape of the residuals: estimated beside the image component,
planimetric and height components then take up variance that is not there (a block formed from
photos with 5 um of image noise and nothing else gave 2-3 cm for each).

Here the components are estimated with the exact covariance of each model's coordinates
(:func:`postcal.adjustment.stochastic.exact_covariances`, dense per model), on the rows of a sub-block,
by the iterated best invariant quadratic unbiased estimate (BIQUE, Koch 1999, the REML
equations): with the whitened component matrices V_i, the residual projector R and the
whitened residuals v,

    S s = q,   S_ij = tr(R V_i R V_j),   q_i = v^T V_i v,

solved for the variances s (the components held by the configuration move q to the right-hand
side); a component that would fall below its floor is held at the floor and the others
re-estimated.  Their covariance is 2 S^-1.  The traces are Hutchinson estimates about their
exact part tr(V_i V_j), with random signs drawn per equation from the ids of its model, its
point and its axis (:func:`probe_signs`), never from its position: the estimate does not depend
on the order of the rows, models or strips in the file.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..errors import ComputationError
from ..stats.components import Components
from .adjust import Observations, State
from .normals import whitened_design

N_PROBE = 64  # Hutchinson probes for the traces (at most 64: the bits of one 64-bit hash)
_CONTROL_TAG = 0x636F6E74726F6C  # mixed into the key of a control equation ("control")


def id_keys(ids: np.ndarray) -> np.ndarray:
    """A stable 64-bit key of every id (its text hashed with BLAKE2b): the same in every run,
    process and platform, whatever the position of the id in the file."""
    return np.array([int.from_bytes(hashlib.blake2b(str(i).encode("utf-8", "surrogatepass"),
                                                    digest_size=8).digest(), "little")
                     for i in ids], dtype=np.uint64)


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser of every key (uint64 arithmetic wraps modulo 2^64)."""
    z = np.atleast_1d(z)  # arrays wrap silently; numpy scalars would warn
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    out: np.ndarray = z ^ (z >> np.uint64(31))
    return out


def _combine(a: np.ndarray, b: np.ndarray | int) -> np.ndarray:
    return _mix(np.asarray(a, dtype=np.uint64) ^ _mix(np.asarray(b, dtype=np.uint64)))


def probe_signs(model_key: np.ndarray, point_key: np.ndarray, ctrl_point_key: np.ndarray,
                ctrl_axis: np.ndarray, seed: int = 0, n_probe: int = N_PROBE) -> np.ndarray:
    """The Hutchinson probes: a sign +-1 per equation and probe, drawn from the equation's ids.

    Parameters
    ----------
    model_key, point_key : (n,) uint64
        :func:`id_keys` of the model and of the point of each row; the row's equations are
        its x, y and z (3n, row by row).
    ctrl_point_key : (c,) uint64
        :func:`id_keys` of the point of each control equation (they follow the 3n).
    ctrl_axis : (c,) int
        Its axis (0, 1, 2 for x, y, z).
    seed : int
        Mixed into every key (another seed, other probes).
    n_probe : int
        Probes (columns), at most 64: bit k of the equation's hash is the sign of probe k.

    Returns
    -------
    (3n + c, n_probe) float
        +1 or -1, independent between equations (a 64-bit hash per equation) and the same for
        an equation wherever its row stands in the file.
    """
    row = _combine(model_key, point_key)
    eq = _combine(np.repeat(row, 3), np.tile(np.arange(3, dtype=np.uint64), row.size))
    ctrl = _combine(_combine(ctrl_point_key, _CONTROL_TAG), np.asarray(ctrl_axis, dtype=np.uint64))
    h = _combine(np.concatenate([eq, ctrl]), seed)
    bits = (h[:, None] >> np.arange(n_probe, dtype=np.uint64)[None, :]) & np.uint64(1)
    signs: np.ndarray = 1.0 - 2.0 * bits.astype(float)
    return signs


@dataclass(frozen=True)
class _Whitened:
    A: sp.csr_matrix  # whitened design: rows of the model coordinates, then the control
    r: np.ndarray  # whitened misclosure at the state
    n_rows: int  # equations of the model coordinates (3n); the control equations follow
    V: tuple[sp.csr_matrix, ...]  # whitened component matrices per unit variance (n_rows square)


def _factors(blocks: list[tuple[np.ndarray, np.ndarray]], var: np.ndarray, n: int,
             exact: np.ndarray, exact_var: float) -> tuple[sp.csr_matrix, tuple[sp.csr_matrix, ...]]:
    """The whitening F (F Sigma F^T = I, per model) and the whitened component matrices; the
    ``exact`` rows (projection centres) have the fixed variance ``exact_var`` and no share in
    the X/Y and Z components."""
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    data: list[list[np.ndarray]] = [[], [], [], []]  # F, then V_xy, V_z, V_image
    for pos, img in blocks:
        eq = (3 * pos[:, None] + np.arange(3)).ravel()
        free = np.repeat(~exact[pos], 3).astype(float)
        d_xy = np.tile([1.0, 1.0, 0.0], pos.size) * free
        d_z = np.tile([0.0, 0.0, 1.0], pos.size) * free
        cov = var[2] * img + np.diag(var[0] * d_xy + var[1] * d_z + exact_var * (1.0 - free))
        try:
            F = np.linalg.inv(np.linalg.cholesky(cov))
        except np.linalg.LinAlgError:
            raise ComputationError("the covariance of a model's coordinates is not positive "
                                   "definite: set model.sd_xy and model.sd_z") from None
        rr, cc = np.meshgrid(eq, eq, indexing="ij")
        rows.append(rr.ravel())
        cols.append(cc.ravel())
        data[0].append(F.ravel())
        for i, Vi in enumerate((np.diag(d_xy), np.diag(d_z), img)):
            data[i + 1].append((F @ Vi @ F.T).ravel())
    ri, ci = np.concatenate(rows), np.concatenate(cols)
    mats = [sp.csr_matrix((np.concatenate(d), (ri, ci)), shape=(3 * n, 3 * n)) for d in data]
    return mats[0], (mats[1], mats[2], mats[3])


def _whitened(obs: Observations, state: State, G: np.ndarray | None,
              blocks: list[tuple[np.ndarray, np.ndarray]], var: np.ndarray,
              exact: np.ndarray, exact_var: float,
              design: tuple[sp.csr_matrix, np.ndarray, int] | None = None) -> _Whitened:
    """The linearised adjustment at ``state`` (similarity per model, points, deformation columns
    ``G``, control) whitened with the exact covariance for the variances ``var``; ``design``:
    the unwhitened design at ``state`` (:func:`postcal.adjustment.normals.whitened_design`, unit weights),
    where the caller keeps it over the rounds (it does not depend on ``var``)."""
    n, M = obs.model.size, obs.n_models
    if design is None:
        design = whitened_design(obs, state, G, np.zeros(n, dtype=int), 1)  # unit weights: unwhitened
    A, r, n_u = design
    F, V = _factors(blocks, var, n, exact, exact_var)
    A_rows, r_rows = F @ A, F @ r
    # the control as observations of the point coordinates
    ctrl = np.flatnonzero(obs.ctrl_w.ravel() > 0)
    w = np.sqrt(obs.ctrl_w.ravel()[ctrl])
    col0 = 7 * M + n_u
    C = sp.csr_matrix((w, (np.arange(ctrl.size), col0 + ctrl)), shape=(ctrl.size, A.shape[1]))
    r_c = w * (state.X.ravel()[ctrl] - np.nan_to_num(obs.ctrl_xyz).ravel()[ctrl])
    A_all = sp.vstack([A_rows, C], format="csr")
    if obs.datum != "control":  # a free datum holds the first model's similarity
        A_all = A_all[:, 7:]
    return _Whitened(A_all, np.concatenate([r_rows, r_c]), 3 * n, V)


class _Solver:
    """Least squares of a whitened system: the normal matrix factorised once.  The columns are
    equilibrated first (an angle moves a point by ~1e3 m, one um of x-parallax by ~1e-2 m: the
    raw normal matrix would span 1e10 and more), and the deformation columns get a small ridge
    (directions the block cannot estimate stay at zero)."""

    def __init__(self, sys_: _Whitened, n_u: int, first_u: int) -> None:
        A = sys_.A
        norm = np.sqrt(np.asarray(A.multiply(A).sum(axis=0)).ravel())
        A = A @ sp.diags(1.0 / np.where(norm > 0, norm, 1.0))
        N = (A.T @ A).tocsc()
        ridge = np.zeros(N.shape[0])
        ridge[first_u:first_u + n_u] = 1e-9
        self.A = A.tocsr()
        self.lu = splu((N + sp.diags(ridge)).tocsc())

    def fit(self, r: np.ndarray) -> np.ndarray:
        """The residuals A x + r of the least-squares x."""
        out: np.ndarray = self.A @ self.lu.solve(-(self.A.T @ r)) + r
        return out

    def hat(self, X: np.ndarray) -> np.ndarray:
        """H X = A N^-1 A^T X."""
        out: np.ndarray = self.A @ self.lu.solve(np.asarray(self.A.T @ X))
        return out


def _pad(X: sp.csr_matrix | np.ndarray, n_all: int) -> np.ndarray:
    out = np.zeros((n_all,) + X.shape[1:])
    out[:X.shape[0]] = X
    return out


def _bique(sys_: _Whitened, solver: _Solver, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """S (3 x 3) and q (3) of the BIQUE equations at the current weights; ``g``: the probes
    (:func:`probe_signs`, one row per equation)."""
    n_all, n_rows = sys_.A.shape[0], sys_.n_rows
    v = solver.fit(sys_.r)[:n_rows]
    q = np.array([float(v @ (Vi @ v)) for Vi in sys_.V])
    Rg = g - solver.hat(g)
    X = [_pad(Vi @ g[:n_rows], n_all) for Vi in sys_.V]
    RX = [Xj - solver.hat(Xj) for Xj in X]
    VRg = [_pad(Vi @ Rg[:n_rows], n_all) for Vi in sys_.V]
    S = np.empty((3, 3))
    for i, Vi in enumerate(sys_.V):
        for j, Vj in enumerate(sys_.V):
            exact = float(Vi.multiply(Vj.T).sum())  # tr(V_i V_j)
            S[i, j] = exact + float(np.einsum("ij,ij->", VRg[i], RX[j]) - np.einsum(
                "ij,ij->", X[i], X[j])) / g.shape[1]
    return 0.5 * (S + S.T), q


def _solve_components(S: np.ndarray, q: np.ndarray, var: np.ndarray, estimate: np.ndarray,
                      floor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """s from S s = q for the estimated components (the others held), none below its floor
    (those held at it); returns the variances and the mask of the free ones."""
    free = estimate.copy()
    new = var.copy()
    for _ in range(3):
        held = ~free
        s = new.copy()
        if free.any():
            rhs = q[free] - S[np.ix_(free, held)] @ s[held]
            s[free] = np.linalg.solve(S[np.ix_(free, free)], rhs)
        low = free & (s < floor)
        if not low.any():
            return s, free
        new = np.where(low, floor, s)
        free = free & ~low
    return np.maximum(new, floor), free


def estimate(obs: Observations, state: State, G: np.ndarray | None,
             blocks: list[tuple[np.ndarray, np.ndarray]], start: tuple[float, float, float],
             estimate: tuple[bool, bool, bool], floor: tuple[float, float, float],
             exact: np.ndarray | None = None, exact_sd: float = 0.0,
             max_iter: int = 12, tol: float = 0.01, seed: int = 0,
             ids: tuple[np.ndarray, np.ndarray] | None = None) -> Components:
    """The variance components (sd) of the model coordinates by iterated BIQUE.

    Parameters
    ----------
    obs : Observations
        The rows with unit weights and no image-noise fields (:func:`postcal.adjustment.adjust.
        observations` with sd (1, 1)): only their design is used.
    state : State
        A converged state of the rigorous adjustment: the linearisation point (its RO errors
        are not used: the exact covariance holds them).
    G : (n, 3, K) array or None
        Ground Jacobian of the deformation parameters of the rows (estimated alongside).
    blocks : list
        :func:`postcal.adjustment.stochastic.exact_covariances` of the rows (per unit sigma_t^2).
    start : (3,) float
        Starting sd (m, m, sigma_t in rad); the components not estimated keep theirs.
    estimate : (3,) bool
        Which of xy, z, image are estimated.
    floor : (3,) float
        The smallest sd of each (noise-free data would drive them to zero).
    exact : (n,) bool or None
        Rows without an error of their own (projection centres): the sd ``exact_sd`` (m), no
        share in the X/Y and Z components (noise-free rows in them would pull them down).
    seed : int
        Of the Hutchinson probes.
    ids : (model ids, point ids) or None
        The ids (str) of the local models (``obs.n_models``) and points (``obs.point_ids``):
        the probes are drawn per id (:func:`probe_signs`), so that the components do not
        depend on the order of the rows; None: the local indices stand for the ids.

    Returns
    -------
    Components
        The variances s_i^2 (m^2, m^2, rad^2: ``factor`` is the sd), which were estimated and
        which of them are free, and per component the effective redundancy 2 s_i^2 / Var(s_i)
        (so that :meth:`Components.sd_of_sd` gives sd(s_i)^(1/2) by the delta method); 0 for a
        component held at its floor or given.
    """
    est = np.array(estimate, dtype=bool)
    var = np.array(start, dtype=float) ** 2
    low = np.asarray(floor, dtype=float) ** 2
    var = np.where(est, np.maximum(var, low), var)
    exact_rows = np.zeros(obs.model.size, dtype=bool) if exact is None else np.asarray(exact)
    keys = _keys(obs, ids)
    blocks = _in_key_order(blocks, _combine(keys[0], keys[1][obs.point]))
    run = _Rounds(obs, state, G, blocks, low, max_iter, tol, _probes(obs, keys, seed), exact_rows,
                  exact_sd ** 2)
    if est[2] and est[:2].any():
        # the image component alone first: from a free start the iteration can settle where
        # the image component is at its floor and a model component holds its variance
        var, _, _ = run(np.where(est & (np.arange(3) < 2), low, var), est & (np.arange(3) == 2))
    var, free, S = run(var, est)
    for _ in range(2):  # a component not significant (s_i < 2 sd(s_i)) is held at its floor
        sd_var = np.zeros(3)
        if free.any():
            sd_var[free] = np.sqrt(np.abs(np.diag(2.0 * np.linalg.inv(S[np.ix_(free, free)]))))
        # so is one within twice its floor's sd: near the floor sd(s_i) shrinks with s_i (the
        # information grows as 1/s_i^2), and the test alone keeps a component that is zero
        floored = free & (var < 4.0 * low)
        weak = free & (var < 2.0 * sd_var)
        if not (weak | floored).any():
            break
        if not (weak & ~floored).any():
            # only components at their floor already: held there, the others stay as they are
            # (moving a variance by less than three floors does not move them; no new round)
            var, free = np.where(floored, low, var), free & ~floored
            break
        var, free, S = run(np.where(weak | floored, low, var), free & ~(weak | floored))
    redundancy = np.zeros(3)
    if free.any():
        cov = 2.0 * np.linalg.inv(S[np.ix_(free, free)])
        redundancy[free] = 2.0 * var[free] ** 2 / np.diag(cov)
    return Components(var, redundancy, estimated=est, free=free, iterations=run.rounds)


def _keys(obs: Observations, ids: tuple[np.ndarray, np.ndarray] | None
          ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`id_keys` of the model and the point of every row of ``obs`` (None: the local
    indices)."""
    if ids is None:
        model_key = np.arange(obs.n_models, dtype=np.uint64)
        point_key = np.arange(obs.point_ids.size, dtype=np.uint64)
    else:
        model_key, point_key = id_keys(ids[0]), id_keys(ids[1])
    return model_key[obs.model], point_key


def _probes(obs: Observations, keys: tuple[np.ndarray, np.ndarray], seed: int) -> np.ndarray:
    """:func:`probe_signs` of the equations of ``obs`` (model rows, then the control)."""
    row_model_key, point_key = keys
    ctrl = np.flatnonzero(obs.ctrl_w.ravel() > 0)  # as _whitened orders the control equations
    return probe_signs(row_model_key, point_key[obs.point], point_key[ctrl // 3], ctrl % 3, seed,
                       N_PROBE)


def _in_key_order(blocks: list[tuple[np.ndarray, np.ndarray]], row_key: np.ndarray
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each covariance block with its rows in the order of their keys.  The whitening of a
    block is its Cholesky factor's inverse, which mixes each equation with those before it:
    in file order, the whitened equations that the probes sign would depend on the order of
    the rows within a model."""
    out = []
    for pos, cov in blocks:
        order = np.argsort(row_key[pos], kind="stable")
        eq = (3 * order[:, None] + np.arange(3)).ravel()
        out.append((pos[order], cov[np.ix_(eq, eq)]))
    return out


class _Rounds:
    """Rounds of the BIQUE iteration for a given set of estimated components."""

    def __init__(self, obs: Observations, state: State, G: np.ndarray | None,
                 blocks: list[tuple[np.ndarray, np.ndarray]], low: np.ndarray, max_iter: int,
                 tol: float, probes: np.ndarray, exact: np.ndarray, exact_var: float) -> None:
        self.obs, self.state, self.G, self.blocks = obs, state, G, blocks
        self.exact, self.exact_var = exact, exact_var
        self.low, self.max_iter, self.tol, self.probes = low, max_iter, tol, probes
        self.n_u = 0 if G is None else G.shape[2]
        self.first_u = 7 * obs.n_models - (0 if obs.datum == "control" else 7)
        self.rounds = 0  # over all calls
        # the design at the state, unweighted: the same in every round (only the weights move)
        self.design = whitened_design(obs, state, G, np.zeros(obs.model.size, dtype=int), 1)

    def __call__(self, var: np.ndarray, est: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Iterate from ``var`` to convergence: the variances, the free ones, the last S."""
        free, S = est, np.eye(3)
        for _ in range(self.max_iter):
            self.rounds += 1
            sys_ = _whitened(self.obs, self.state, self.G, self.blocks, var, self.exact,
                             self.exact_var, self.design)
            # the same probes in every round: the iteration is then a fixed map and converges
            S, q = _bique(sys_, _Solver(sys_, self.n_u, self.first_u), self.probes)
            new, free = _solve_components(S, q, var, est, self.low)
            # converged when no variance moves by more than tol of its value or of its own sd
            # (a component at the floor moves by a large share of a tiny value)
            prec = np.zeros(3)
            if free.any():
                prec[free] = np.sqrt(np.abs(np.diag(2.0 * np.linalg.inv(S[np.ix_(free, free)]))))
            change = (np.abs(new - var) / np.maximum(np.maximum(new, var), prec)).max()
            var = new
            if change < self.tol:
                break
        return var, free, S
