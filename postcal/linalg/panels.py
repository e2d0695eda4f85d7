"""Dense building blocks of the sub-block factorisation (:mod:`postcal.linalg.subblocks`): a
sparse triangular factor held as dense supernodal panels, with its triangular solves, and the
Cholesky factor of a block-tridiagonal matrix, with its solves and its selected inverse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from .ordering import SingularError, concat_ranges
from .supernodes import Supernodes

__all__ = ["BlockTridiagonal", "Panels"]


@dataclass(frozen=True)
class Panels:
    """The first ``bounds[-1]`` columns of a lower triangular factor L (n rows) as dense panels.

    Supernode s holds the columns bounds[s] ... bounds[s + 1] - 1 (w of them) and the m rows
    ``rows[roff[s]:roff[s + 1]]`` (ascending, its own columns first); its panel is the
    (m, w) block of L there, stored column after column in ``data[doff[s]:doff[s + 1]]`` (the
    upper triangle of its diagonal block zero).  The rows may run past the columns: the part of
    L below them (L_BI of a sub-block whose boundary is eliminated after it).
    """

    bounds: np.ndarray
    rows: np.ndarray
    roff: np.ndarray
    data: np.ndarray
    doff: np.ndarray
    n: int

    @classmethod
    def from_csc(cls, indptr: np.ndarray, indices: np.ndarray, data: np.ndarray,
                 ncols: int) -> Panels:
        """Panels of columns 0 ... ncols - 1 of the lower triangular CSC factor (rows ascending,
        the diagonal first, as CHOLMOD gives it): runs of columns whose patterns nest (column
        j + 1's is column j's without row j)."""
        n = indptr.size - 1
        cnt = np.diff(indptr[:ncols + 1])
        second = np.full(ncols, -1, dtype=np.int64)
        has = cnt > 1
        second[has] = indices[indptr[:ncols][has] + 1]
        joins = (cnt[1:] == cnt[:-1] - 1) & (second[:-1] == np.arange(1, ncols))
        bounds = np.r_[0, np.flatnonzero(~joins) + 1, ncols].astype(np.int64) if ncols else \
            np.zeros(1, dtype=np.int64)
        first = bounds[:-1]
        w = np.diff(bounds)
        m = cnt[first]
        roff = np.r_[0, np.cumsum(m)].astype(np.int64)
        rows = indices[concat_ranges(indptr[first], indptr[first] + m)].astype(np.int64)
        doff = np.r_[0, np.cumsum(w * m)].astype(np.int64)
        flat = np.zeros(int(doff[-1]))
        for s in range(w.size):  # a supernode at a time: no index array of every entry
            ws, ms, c0 = int(w[s]), int(m[s]), int(first[s])
            panel_t = flat[doff[s]:doff[s + 1]].reshape(ws, ms)  # row k: column k of the panel
            panel_t[np.arange(ms)[None, :] >= np.arange(ws)[:, None]] = \
                data[indptr[c0]:indptr[c0 + ws]]
        return cls(bounds, rows, roff, flat, doff, n)

    @property
    def nbytes(self) -> int:
        return int(self.data.nbytes + self.rows.nbytes)

    def panel(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows (m,) and the (m, w) panel of supernode s (a view)."""
        w = int(self.bounds[s + 1] - self.bounds[s])
        rows = self.rows[self.roff[s]:self.roff[s + 1]]
        return rows, self.data[self.doff[s]:self.doff[s + 1]].reshape(w, rows.size).T

    def diagonal(self) -> np.ndarray:
        """The diagonal of L in the panels' columns."""
        ncols = int(self.bounds[-1])
        s = np.repeat(np.arange(self.bounds.size - 1), np.diff(self.bounds))
        k = np.arange(ncols) - self.bounds[s]
        m = np.diff(self.roff)[s]
        out: np.ndarray = self.data[self.doff[s] + k * m + k]
        return out

    def forward(self, X: np.ndarray) -> None:
        """X <- L^-1 X in place on the panels' columns (X (n, k)): the rows below them get
        X_B - L_BI Y_I."""
        for s in range(self.bounds.size - 1):
            c0, c1 = int(self.bounds[s]), int(self.bounds[s + 1])
            rows, P = self.panel(s)
            Y, info = lapack.dtrtrs(P[:c1 - c0], X[c0:c1], lower=1)
            if info:
                raise SingularError(f"triangular solve failed (info {info})")
            X[c0:c1] = Y
            if rows.size > c1 - c0:
                X[rows[c1 - c0:]] -= P[c1 - c0:] @ Y

    def backward(self, X: np.ndarray) -> None:
        """X <- L^-T X in place on the panels' columns, the rows below them (X_B) given."""
        for s in range(self.bounds.size - 2, -1, -1):
            c0, c1 = int(self.bounds[s]), int(self.bounds[s + 1])
            rows, P = self.panel(s)
            if rows.size > c1 - c0:
                X[c0:c1] -= P[c1 - c0:].T @ X[rows[c1 - c0:]]
            Y, info = lapack.dtrtrs(P[:c1 - c0], X[c0:c1], lower=1, trans=1)
            if info:
                raise SingularError(f"triangular solve failed (info {info})")
            X[c0:c1] = Y

    def supernodes(self, perm: np.ndarray) -> Supernodes:
        """The panels as :class:`Supernodes` for Takahashi's recurrences, with one more
        supernode for the rows below the panels (columns ncols ... n - 1, all of them: its
        block of N^-1 is given to :func:`takahashi` as a seed)."""
        ncols = int(self.bounds[-1])
        last = self.bounds.size - 1
        tail = np.arange(ncols, self.n)

        def rows(s: int) -> np.ndarray:
            return tail if s == last else self.panel(s)[0]

        def block(s: int) -> np.ndarray:
            if s == last:
                raise ValueError("the boundary's block of N^-1 is a seed, not a panel")
            return np.ascontiguousarray(self.panel(s)[1])

        bounds = np.r_[self.bounds, self.n] if self.n > ncols else self.bounds
        return Supernodes(bounds, rows, block, perm)


class BlockTridiagonal:
    """Cholesky factor of the SPD block-tridiagonal matrix with diagonal blocks D_j and
    sub-diagonal blocks E_j (block row j + 1, block column j):

        L_jj L_jj^T = D_j - L_j,j-1 L_j,j-1^T,   L_j+1,j = E_j L_jj^-T.

    ``D`` and ``E`` are overwritten by the factor.
    """

    def __init__(self, D: list[np.ndarray], E: list[np.ndarray]) -> None:
        self.sizes = np.array([d.shape[0] for d in D], dtype=np.int64)
        self.bounds = np.r_[0, np.cumsum(self.sizes)].astype(np.int64)
        self.Ld: list[np.ndarray] = []
        self.Le: list[np.ndarray] = []
        for j, Dj in enumerate(D):
            if Dj.shape[0] == 0:  # an empty separator (a run not coupled to the next)
                self.Ld.append(Dj)
                if j < len(E):
                    self.Le.append(np.zeros((E[j].shape[0], 0)))
                continue
            if j:
                Dj -= self.Le[j - 1] @ self.Le[j - 1].T
            c, info = lapack.dpotrf(Dj, lower=1, overwrite_a=1, clean=1)
            if info > 0:  # the leading minor of order info is not positive definite
                at = np.array([int(self.bounds[j]) + info - 1])
                raise SingularError("not positive definite (the interface of the sub-blocks)", at)
            self.Ld.append(c)
            if j < len(E):
                x, info = lapack.dtrtrs(c, np.asfortranarray(E[j].T), lower=1)
                self.Le.append(np.ascontiguousarray(x.T))  # E_j L_jj^-T
                E[j] = self.Le[-1]

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.Ld) + sum(a.nbytes for a in self.Le))

    def pivots(self) -> np.ndarray:
        """D of L D L^T: the squared diagonal of each L_jj, block after block."""
        return np.concatenate([np.diag(c) ** 2 for c in self.Ld]) if self.Ld else np.zeros(0)

    def forward(self, R: np.ndarray) -> np.ndarray:
        """Y = L^-1 R (R (n, k))."""
        Y = np.array(R, dtype=float)
        b = self.bounds
        for j, c in enumerate(self.Ld):
            y = Y[b[j]:b[j + 1]]
            if y.size == 0:
                continue
            if j:
                y -= self.Le[j - 1] @ Y[b[j - 1]:b[j]]
            Y[b[j]:b[j + 1]] = lapack.dtrtrs(c, y, lower=1)[0]
        return Y

    def backward(self, Y: np.ndarray) -> np.ndarray:
        """X = L^-T Y."""
        X = np.array(Y, dtype=float)
        b = self.bounds
        for j in range(len(self.Ld) - 1, -1, -1):
            x = X[b[j]:b[j + 1]]
            if x.size == 0:
                continue
            if j + 1 < len(self.Ld):
                x -= self.Le[j].T @ X[b[j + 1]:b[j + 2]]
            X[b[j]:b[j + 1]] = lapack.dtrtrs(self.Ld[j], x, lower=1, trans=1)[0]
        return X

    def inverse(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The blocks of Z = (L L^T)^-1 on the pattern of L: Z_jj and Z_j+1,j (Takahashi's
        recurrences by blocks, from the last: Lbar = L_j+1,j L_jj^-1,
        Z_j+1,j = -Z_j+1,j+1 Lbar, Z_jj = (L_jj L_jj^T)^-1 - Lbar^T Z_j+1,j)."""
        J = len(self.Ld)
        Zd: list[np.ndarray] = [np.zeros((0, 0))] * J
        Ze: list[np.ndarray] = [np.zeros((0, 0))] * max(J - 1, 0)
        for j in range(J - 1, -1, -1):
            if self.Ld[j].shape[0] == 0:
                Zd[j] = self.Ld[j]
                if j + 1 < J:
                    Ze[j] = np.zeros((self.Ld[j + 1].shape[0], 0))
                continue
            Linv, info = lapack.dtrtri(self.Ld[j], lower=1)
            Linv = np.tril(Linv)
            Z = Linv.T @ Linv
            if j + 1 < J:
                Lbar = self.Le[j] @ Linv
                Ze[j] = -(Zd[j + 1] @ Lbar)
                Z -= Lbar.T @ Ze[j]
            Zd[j] = 0.5 * (Z + Z.T)
        return Zd, Ze
