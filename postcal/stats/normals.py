"""Normal equations and their solution on the subspace the data determine (docs/method.md
section 5, what is estimable).

Everything works on normal equations N = A^T P A, n = A^T P l of the *base* parameters, so one
Jacobian serves every parameterisation (u_base = T u, N_T = T^T N T) and every method (the direct
fit of discrepancies, the self-calibrating adjustment).

Estimability is judged on the column-scaled normal matrix S = D N_T D, D = diag(N_T)^-1/2: its
eigenvalues are the squared singular values of the column-equilibrated design, and a direction
whose singular value is below ``tol`` times the largest is not determined by the data.  The
stacked forms solve S groups (e.g. strips) in one parameterisation by batched eigenvalue
problems; :class:`Pieces` gathers the tie-pair rows of many groups for one pass over them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.parameters import FloatArray, Parameterisation, base_names
from ..results.solution import Estimate as Estimate  # re-exported: the record of an estimate


@dataclass(frozen=True)
class Normals:
    """Normal equations of one group of observations, in base parameters."""

    N: np.ndarray  # (K, K) A^T P A
    n: np.ndarray  # (K,) A^T P l
    lPl: float  # l^T P l
    n_obs: int  # number of scalar observations
    # (K, K) the normal matrix with the a priori weights, where N carries estimated variance
    # components: what is estimable is judged on it, so that a variance factor (which may
    # collapse on noise-free data) cannot change the parameter set; None: N itself
    N_rank: np.ndarray | None = None

    @property
    def rank_matrix(self) -> np.ndarray:
        return self.N if self.N_rank is None else self.N_rank

    def __add__(self, other: Normals) -> Normals:
        both = self.N_rank is not None or other.N_rank is not None
        return Normals(self.N + other.N, self.n + other.n, self.lPl + other.lPl,
                       self.n_obs + other.n_obs,
                       self.rank_matrix + other.rank_matrix if both else None)

    def __sub__(self, other: Normals) -> Normals:
        both = self.N_rank is not None or other.N_rank is not None
        return Normals(self.N - other.N, self.n - other.n, self.lPl - other.lPl,
                       self.n_obs - other.n_obs,
                       self.rank_matrix - other.rank_matrix if both else None)


def normals(Aw: np.ndarray, lw: np.ndarray) -> Normals:
    """Normal equations of whitened rows."""
    return Normals(Aw.T @ Aw, Aw.T @ lw, float(lw @ lw), int(lw.size))


def eliminate(neq: Normals, keep: int) -> Normals:
    """The normal equations of the first ``keep`` unknowns with the others (nuisance unknowns
    u2) eliminated: N11 - N12 N22^+ N21, n1 - N12 N22^+ n2, l'Pl - n2' N22^+ n2, and as many
    observations fewer as u2 has determined directions (they use that redundancy).

    N22^+ is the pseudo-inverse on the diagonally scaled N22 (directions below 1e-10 of its
    largest eigenvalue are numerically absent; for a positive semi-definite N the columns of
    N21 lie in the range of N22, so the complement is the exact one).  N_rank is reduced with
    its own blocks."""
    if neq.N.shape[0] == keep:
        return neq

    def pinv22(N: np.ndarray) -> tuple[np.ndarray, int]:
        N22 = N[keep:, keep:]
        d = np.sqrt(np.clip(np.diag(N22), 0.0, None))
        s = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
        ev, vec = np.linalg.eigh(N22 * s[:, None] * s[None, :])
        big = ev > 1e-10 * max(float(ev.max(initial=0.0)), 1e-300)
        inv = (vec[:, big] / ev[big]) @ vec[:, big].T
        return inv * s[:, None] * s[None, :], int(big.sum())

    P, r = pinv22(neq.N)
    N12, n2 = neq.N[:keep, keep:], neq.n[keep:]
    N = neq.N[:keep, :keep] - N12 @ P @ N12.T
    n = neq.n[:keep] - N12 @ (P @ n2)
    lPl = neq.lPl - float(n2 @ P @ n2)
    N_rank = None
    if neq.N_rank is not None:
        Pr, _ = pinv22(neq.N_rank)
        R12 = neq.N_rank[:keep, keep:]
        N_rank = neq.N_rank[:keep, :keep] - R12 @ Pr @ R12.T
        N_rank = 0.5 * (N_rank + N_rank.T)
    return Normals(0.5 * (N + N.T), n, lPl, neq.n_obs - r, N_rank)


def scaled_spectrum(N: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending, clipped at 0) and eigenvectors of diag(s) N diag(s)."""
    ev, vec = np.linalg.eigh(N * scale[:, None] * scale[None, :])
    return np.clip(ev, 0, None), vec


def reference_eigenvalue(N: np.ndarray, f: float) -> float:
    """Largest eigenvalue of the base normal matrix in tangent units.

    Singular values are judged against this one reference, not against the largest of the
    subset in hand: a lone weak parameter must not look well determined because it is alone.
    """
    rows = (N.shape[0] - 5) // 2
    base = Parameterisation.of(base_names(rows), rows)
    return float(scaled_spectrum(N, base.tangent_scale(f))[0][-1])


def relative_singular_values(ev: np.ndarray, top: float | None = None) -> np.ndarray:
    """Singular values of the scaled design relative to ``top`` (default: the largest)."""
    if top is None:
        top = ev[-1] if ev.size else 0.0
    return np.sqrt(ev / top) if top > 0 else np.zeros_like(ev)


def solve_normals(neq: Normals, param: Parameterisation, f: float, tol: float) -> Estimate:
    """Solve the normal equations of ``param`` on the subspace the data determine.

    The columns are scaled to tangent units (rad; p/f for p terms) so that the singular values
    compare like with like; directions below ``tol`` times the largest are left undetermined
    (pseudo-inverse), and a parameter with a component along them is not estimable.
    """
    T = param.T
    NT, nT = T.T @ neq.N @ T, T.T @ neq.n
    d = param.tangent_scale(f)
    Nr = neq.rank_matrix
    ev, vec = scaled_spectrum(T.T @ Nr @ T, d)
    sv = relative_singular_values(ev, reference_eigenvalue(Nr, f))
    keep = sv > tol
    V = vec[:, keep]
    if neq.N_rank is None:
        Qs = (V / ev[keep]) @ V.T  # pseudo-inverse of the scaled matrix
    else:  # the inverse of N on the subspace that the a priori normals determine
        M = V.T @ (NT * d[:, None] * d[None, :]) @ V
        Qs = V @ np.linalg.solve(M, V.T) if V.size else np.zeros((d.size, d.size))
    Q = Qs * d[:, None] * d[None, :]
    values = Q @ nT
    # a parameter is estimable if it has no share in the undetermined directions: the norm of
    # its unit vector projected on them (scaled space).  Linearising at the deformed
    # coordinates leaves shares of the order of the parameters (1e-4); a real share is > 0.1.
    share = np.sqrt((vec[:, ~keep] ** 2).sum(axis=1))
    estimable = (share < 0.02) & (np.diag(T.T @ Nr @ T) > 0)
    null = np.where(np.abs(vec[:, ~keep]) < 0.02, 0.0, vec[:, ~keep]) * d[:, None]
    return Estimate(param, values, Q, estimable, int(keep.sum()), null, sv,
                    strength(vec, sv, keep, estimable))


def strength(vec: np.ndarray, sv: np.ndarray, keep: np.ndarray, estimable: np.ndarray) -> np.ndarray:
    """How well each parameter is determined, as a relative singular value: s_i = (sum_j
    V_ij^2 / s_j^2)^-1/2 over the determined directions j (V the eigenvectors, s their relative
    singular values): the singular value of the direction a parameter lies in, the harmonic
    mean where it shares several; 0 where it is not estimable.  ``...`` leading axes allowed."""
    inv = np.where(keep, 1.0 / np.where(keep & (sv > 0), sv, 1.0) ** 2, 0.0)
    total = (vec ** 2 * inv[..., None, :]).sum(axis=-1)
    out: FloatArray = np.where(estimable & (total > 0), 1.0 / np.sqrt(np.where(total > 0, total, 1.0)), 0.0)
    return out


def residual_ss(neq: Normals, est: Estimate) -> float:
    """v^T P v = l^T P l - u^T n (normal-equation form; clipped at zero)."""
    return max(neq.lPl - float(est.values @ (est.param.T.T @ neq.n)), 0.0)


@dataclass(frozen=True)
class StackedNormals:
    """Normal equations of S groups (e.g. strips) in one parameterisation, stacked for batched
    solves: what :class:`Normals` holds, with a leading axis of length S."""

    N: np.ndarray  # (S, k, k) T^T N_s T
    n: np.ndarray  # (S, k) T^T n_s
    lPl: np.ndarray  # (S,)
    n_obs: np.ndarray  # (S,)

    @classmethod
    def of(cls, groups: list[Normals], param: Parameterisation) -> StackedNormals:
        T = param.T
        N = np.stack([T.T @ g.N @ T for g in groups])
        n = np.stack([T.T @ g.n for g in groups])
        return cls(N, n, np.array([g.lPl for g in groups], dtype=float),
                   np.array([g.n_obs for g in groups], dtype=int))

    def take(self, which: np.ndarray) -> StackedNormals:
        """The groups ``which`` (index or mask)."""
        return StackedNormals(self.N[which], self.n[which], self.lPl[which], self.n_obs[which])

    def total(self) -> StackedNormals:
        """The sum over the groups, as a stack of one."""
        return StackedNormals(self.N.sum(0)[None], self.n.sum(0)[None], self.lPl.sum(keepdims=True),
                              self.n_obs.sum(keepdims=True))

    def minus(self, total: StackedNormals) -> StackedNormals:
        """For every group the total of the others: total - group (normal equations add)."""
        return StackedNormals(total.N - self.N, total.n - self.n, total.lPl - self.lPl,
                              total.n_obs - self.n_obs)

    def residual_ss(self) -> np.ndarray:
        """Omega_s = l^T P l - n^T N^-1 n of every group, by one batched solve (the groups must
        determine all k parameters; clipped at zero)."""
        if self.N.shape[1] == 0:
            omega: FloatArray = np.maximum(self.lPl, 0.0)
            return omega
        x = np.linalg.solve(self.N, self.n[..., None])[..., 0]
        clipped: FloatArray = np.maximum(self.lPl - (x * self.n).sum(axis=1), 0.0)
        return clipped


# --- the same over a stack of groups (e.g. all strips at once) ----------------------------------

def stacked_reference_eigenvalue(N: np.ndarray, f: float) -> np.ndarray:
    """:func:`reference_eigenvalue` of every matrix of a stack (S, K, K) of base normal
    matrices, by one batched eigenvalue problem."""
    rows = (N.shape[1] - 5) // 2
    b = Parameterisation.of(base_names(rows), rows).tangent_scale(f)
    top: FloatArray = np.linalg.eigvalsh(N * b[:, None] * b[None, :])[:, -1]
    return top


@dataclass(frozen=True)
class StackedEstimate:
    """:func:`solve_normals` of a stack of S normal equations in one parameterisation: what
    :class:`Estimate` holds, with a leading axis of length S."""

    param: Parameterisation
    values: np.ndarray  # (S, k)
    cofactor: np.ndarray  # (S, k, k)
    estimable: np.ndarray  # (S, k) bool
    rank: np.ndarray  # (S,) int
    vectors: np.ndarray  # (S, k, k) eigenvectors of the scaled rank matrix (ascending)
    kept: np.ndarray  # (S, k) bool: the eigenvector is a determined direction
    singular_values: np.ndarray  # (S, k) relative singular values, ascending
    scale: np.ndarray  # (k,) the tangent scale of the parameters

    @property
    def base_values(self) -> np.ndarray:
        """(S, K) base parameter vectors T u."""
        out: FloatArray = self.values @ self.param.T.T
        return out

    @property
    def base_cofactor(self) -> np.ndarray:
        """(S, K, K) T Q T^T."""
        T = self.param.T
        out: FloatArray = T @ self.cofactor @ T.T
        return out

    def base_root(self) -> np.ndarray:
        """(S, K, k) R with R R^T = T Q T^T, from the eigen-decomposition of the cofactor
        in tangent units (well scaled: in base units the p terms are 1e5 times the angles)."""
        d = self.scale
        lam, U = np.linalg.eigh(self.cofactor / (d[:, None] * d[None, :]))
        root: FloatArray = self.param.T @ (d[:, None] * U * np.sqrt(np.clip(lam, 0, None))[:, None, :])
        return root

    def estimate(self, i: int) -> Estimate:
        """Group ``i`` as the :class:`Estimate` :func:`solve_normals` returns."""
        free = self.vectors[i][:, ~self.kept[i]]
        null = np.where(np.abs(free) < 0.02, 0.0, free) * self.scale[:, None]
        return Estimate(self.param, self.values[i], self.cofactor[i], self.estimable[i],
                        int(self.rank[i]), null, self.singular_values[i],
                        strength(self.vectors[i], self.singular_values[i], self.kept[i],
                                 self.estimable[i]))


def stacked_solve_normals(N: np.ndarray, n: np.ndarray, param: Parameterisation, f: float,
                          tol: float, N_rank: np.ndarray | None = None) -> StackedEstimate:
    """:func:`solve_normals` of a stack of base normal equations N (S, K, K), n (S, K) (with
    ``N_rank`` (S, K, K): the a priori normal matrices that decide what is determined, as
    :attr:`Normals.N_rank`), all groups in one parameterisation, by batched eigenvalue
    problems and solves.  The same numbers as one :func:`solve_normals` per group (rounding
    aside)."""
    T = param.T
    k = T.shape[1]
    d = param.tangent_scale(f)
    NT, nT = T.T @ N @ T, n @ T
    Nr = N if N_rank is None else N_rank
    ev, vec = np.linalg.eigh((T.T @ Nr @ T) * d[:, None] * d[None, :])
    ev = np.clip(ev, 0, None)
    top = stacked_reference_eigenvalue(Nr, f)
    with np.errstate(invalid="ignore", divide="ignore"):
        sv = np.where(top[:, None] > 0, np.sqrt(ev / np.where(top > 0, top, 1.0)[:, None]), 0.0)
    keep = sv > tol
    V = vec * keep[:, None, :]  # the undetermined directions zeroed
    if N_rank is None:
        inv = np.where(keep, 1.0 / np.where(keep, ev, 1.0), 0.0)
        Qs = (V * inv[:, None, :]) @ V.transpose(0, 2, 1)
    else:  # the inverse of N on the subspace that the a priori normals determine
        M = V.transpose(0, 2, 1) @ (NT * d[:, None] * d[None, :]) @ V
        M = M + np.eye(k)[None] * ~keep[:, :, None]  # identity on the zeroed directions
        Qs = V @ np.linalg.solve(M, V.transpose(0, 2, 1))
    Q = Qs * d[:, None] * d[None, :]
    values = (Q @ nT[..., None])[..., 0]
    share = np.sqrt(((vec * ~keep[:, None, :]) ** 2).sum(axis=2))
    estimable = (share < 0.02) & (np.diagonal(T.T @ Nr @ T, axis1=1, axis2=2) > 0)
    return StackedEstimate(param, values, Q, estimable, keep.sum(axis=1), vec, keep, sv, d)


def hat_diagonal(Aw: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """h_ii = a_i Q a_i^T for every whitened row (the redundancy is 1 - h_ii)."""
    # the row-wise sum over K by einsum: 1.5x faster than (Aw @ Q * Aw).sum(axis=1)
    h: FloatArray = np.einsum("ij,ij->i", Aw @ Q, Aw)
    return h


# --- tie-pair rows of many groups, gathered in padded pieces ------------------------------------

PIECE_PAIRS = 32_768  # tie pairs (padded) gathered at once: about 10 MB of rows at K = 11


@dataclass(frozen=True)
class Pieces:
    """Groups of tie pairs (each a contiguous range, or an index array) cut into pieces of at
    most :data:`PIECE_PAIRS` padded pairs: each piece a few groups' pairs side by side
    (``index`` (c, m), -1 padding) or a part of one large group."""

    n_groups: int
    pieces: tuple[tuple[np.ndarray, np.ndarray], ...]  # (group of each row (c,), index (c, m))

    @classmethod
    def of(cls, groups: list[np.ndarray]) -> Pieces:
        out: list[tuple[np.ndarray, np.ndarray]] = []
        batch: list[int] = []
        width = 0

        def flush() -> None:
            nonlocal batch, width
            if batch:
                idx = np.full((len(batch), width), -1, dtype=np.intp)
                for j, g in enumerate(batch):
                    idx[j, :groups[g].size] = groups[g]
                out.append((np.array(batch, dtype=np.intp), idx))
            batch, width = [], 0

        for g, pairs in enumerate(groups):
            if pairs.size > PIECE_PAIRS:
                flush()
                for a in range(0, pairs.size, PIECE_PAIRS):
                    out.append((np.array([g], dtype=np.intp), pairs[None, a:a + PIECE_PAIRS]))
                continue
            if (len(batch) + 1) * max(width, pairs.size) > PIECE_PAIRS:
                flush()
            batch.append(g)
            width = max(width, pairs.size)
        flush()
        return cls(len(groups), tuple(out))


def gather(Aw3: np.ndarray, lw3: np.ndarray,
           index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows (c, m, 3, K), discrepancies (c, m, 3) and mask (c, m) of a piece (padding 0)."""
    mask = index >= 0
    safe = np.where(mask, index, 0)
    A = Aw3[safe]
    L = lw3[safe]
    if not mask.all():
        A[~mask] = 0.0
        L[~mask] = 0.0
    return A, L, mask
