"""The free datum held where the ties leave a hinge (docs/method.md section 6.6).

Strips joined by tie points on one line (flat terrain, one row of points in the sidelap) can
turn about that line: the free datum (the first model held fixed) does not fix that turn, and
the data determine it only through the noise.  The junction is a hinge: an edge of the graph of
the strips that is a bridge (the strips fall apart without it) and whose shared points, the
projection centres aside, lie on one line.  Its far side is the part without the first model.

Each hinge is held by its own angle, at the block's own coordinates: one model of the far side
next to the line (the one nearest the middle of the line) keeps its roll about the line,

    a^T dw_k = 0,                                                              (1)

a the line's direction and dw_k the rotation increment of model k.  The condition is local (one
model's three rotation unknowns), so it is imposed exactly on the reduced model system S without
touching its sparsity: with Pi_k = I - q q^T (q = a on the rotation unknowns of model k, 0
elsewhere; several conditions on one model orthonormalised),

    S' = Pi S Pi + s0 q q^T,     x = Pi S'^-1 Pi b,

which is the solution of S x = b on (1) (s0, a pivot of the size of the diagonal along q, keeps
S' positive definite; the held direction takes no part in Pi S Pi).  Nothing is
solved per hinge and the factor of S' is as well conditioned as a block without hinges.

Why the angle and not the turn of the whole far side (the condition before 0.3): that turn mixes
the shifts of the far side (metres, times their distance from the line) with its rotations
(radians), so holding it held the far side's mean shift along the turn and let the far side roll
about its own middle; a 100-strip block then rolled up by 0.6 rad in its plain adjustment, and
the held solve through the factor of S itself cancelled (S is nearly singular along the turns).
Measured against that condition where it converged (docs/validation.md section 7): the same
scatter and bias of every parameter over 12 seeds of 16 strips, estimates within 0.13 of their sd
on single blocks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..linalg.sparse import Factor
from .adjust import Observations, initial_state
from .geometry_checks import COLLINEAR  # one rule for "the shared points lie on a line"

__all__ = ["Hinge", "HeldFactor", "Hold", "WINDOW", "find_hinges", "hold_for"]

# a junction's shared points are tested for a line over windows of this many consecutive points
# (about five models of a strip with one row of sidelap points)
WINDOW = 11


@dataclass(frozen=True)
class Hinge:
    """A junction of two strips (local strip numbers) that can turn about its line."""

    near: int  # the strip on the side of the first model
    far: int  # the strip beyond the line
    direction: np.ndarray  # (3,) unit vector along the line
    point: np.ndarray  # (3,) a point on it (the middle of the shared points, centred frame), m
    far_side: np.ndarray  # (M,) bool: the models beyond the line
    holder: int  # the far-side model whose roll about the line is held
    n_points: int  # the shared points on the line


def find_hinges(obs: Observations) -> list[Hinge]:
    """The hinges of a free datum, found on the block's own coordinates (the start of every
    iteration: the datum stays the same while the adjustment moves)."""
    if obs.datum != "free" or obs.strip is None or obs.ground is None:
        return []
    strip, ground = obs.strip, obs.ground
    state = initial_state(obs)
    # (point, strip) once each, for the ground points seen in two strips or more
    ps = np.unique(np.column_stack([obs.point[ground], strip[obs.model[ground]]]), axis=0)
    n_of = np.bincount(ps[:, 0], minlength=obs.point_ids.size)[ps[:, 0]]
    ps = ps[n_of >= 2]
    pairs, owners = _strip_pairs(ps)
    if not pairs:
        return []
    n_strips = int(strip.max()) + 1
    root = int(strip[0])
    parent, entry, leave, low = _dfs(n_strips, pairs, root)
    out = []
    pos = state.c + state.t  # (M, 3) position of each model
    for (s, t), mine in zip(pairs, owners):
        child = t if parent[t] == s else s if parent[s] == t else -1
        if child < 0 or len(mine) < 2 or low[child] <= entry[parent[child]]:
            continue  # not a tree edge, one point, or the strips are joined elsewhere as well
        X = state.X[np.asarray(mine)]
        line = _on_a_line(X)
        if line is None:
            continue
        inside = (entry[strip] >= entry[child]) & (entry[strip] <= leave[child])  # the subtree
        q = X.mean(axis=0)
        on_line = np.isin(obs.point, np.asarray(mine)) & ground & inside[obs.model]
        cand = np.unique(obs.model[on_line])
        holder = int(cand[np.argmin(np.linalg.norm(pos[cand] - q, axis=1))])
        # the direction of the line where the holder is (a long line may bend)
        a = line(pos[holder])
        out.append(Hinge(parent[child], child, a, q, inside, holder, len(mine)))
    return out


def _on_a_line(X: np.ndarray) -> Callable[[np.ndarray], np.ndarray] | None:
    """Whether the points X (n, 3) lie on one line, straight over every WINDOW consecutive
    points (the second principal extent within COLLINEAR of the first): a row of tie points
    that a block's own deformation bends over tens of kilometres is still a hinge, a row
    across relief is not.  Returns the line's direction near a position, or None."""
    if X.shape[0] < 2:
        return None
    d = X - X.mean(axis=0)
    _, sv, vt = np.linalg.svd(d, full_matrices=False)
    if sv[0] <= 0:
        return None
    along = d @ vt[0]
    order = np.argsort(along, kind="stable")
    starts = np.arange(0, max(X.shape[0] - WINDOW, 0) + 1, max(WINDOW // 2, 1))
    dirs, mids = [], []
    for s0 in starts:
        W = X[order[s0:s0 + WINDOW]]
        e = W - W.mean(axis=0)
        _, sw, vw = np.linalg.svd(e, full_matrices=False)
        if sw[0] <= 0 or (sw.size > 1 and sw[1] > COLLINEAR * sw[0]):
            return None
        dirs.append(vw[0] * np.sign(vw[0] @ vt[0]))
        mids.append(W.mean(axis=0))
    D, C = np.array(dirs), np.array(mids)

    def direction(p: np.ndarray) -> np.ndarray:
        out: np.ndarray = D[int(np.argmin(np.linalg.norm(C - p, axis=1)))]
        return out

    return direction


def _strip_pairs(ps: np.ndarray) -> tuple[list[tuple[int, int]], list[list[int]]]:
    """The pairs of strips that share ground points, and those points: from (point, strip)
    rows sorted by point."""
    pts, start = np.unique(ps[:, 0], return_index=True)
    stop = np.append(start[1:], ps.shape[0])
    shared: dict[tuple[int, int], list[int]] = {}
    two = (stop - start) == 2  # the common case, vectorised
    a, b = ps[start[two], 1], ps[start[two] + 1, 1]
    key = np.column_stack([np.minimum(a, b), np.maximum(a, b)])
    keys, inverse = np.unique(key, axis=0, return_inverse=True)
    order = np.argsort(inverse.ravel(), kind="stable")
    bounds = np.searchsorted(inverse.ravel()[order], np.arange(keys.shape[0] + 1))
    for g, (s, t) in enumerate(keys.tolist()):
        shared[(s, t)] = pts[two][order[bounds[g]:bounds[g + 1]]].tolist()
    for i in np.flatnonzero(~two):  # points of three strips or more, rare
        ts = sorted(ps[start[i]:stop[i], 1].tolist())
        for x in range(len(ts)):
            for y in range(x + 1, len(ts)):
                shared.setdefault((ts[x], ts[y]), []).append(int(pts[i]))
    pairs = sorted(shared)
    return pairs, [shared[p] for p in pairs]


def _dfs(n: int, pairs: list[tuple[int, int]], root: int
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Parent, entry number, last entry number of the subtree and low link of every strip in a
    depth-first tree of the strip graph from ``root`` (iterative; strips not reached: entry -1).
    The tree edge (parent[v], v) is a bridge where low[v] > entry[parent[v]] (Tarjan)."""
    adj: list[list[int]] = [[] for _ in range(n)]
    for s, t in pairs:
        adj[s].append(t)
        adj[t].append(s)
    parent = np.full(n, -1)
    entry = np.full(n, -1)
    leave = np.full(n, -1)
    low = np.full(n, -1)
    clock = 0
    entry[root] = low[root] = clock
    stack = [(root, iter(adj[root]))]
    while stack:
        u, it = stack[-1]
        for v in it:
            if entry[v] < 0:
                clock += 1
                entry[v] = low[v] = clock
                parent[v] = u
                stack.append((v, iter(adj[v])))
                break
            if v != parent[u]:
                low[u] = min(low[u], entry[v])
        else:
            leave[u] = clock
            stack.pop()
            if stack:
                p = stack[-1][0]
                low[p] = min(low[p], low[u])
    return parent, entry, leave, low


@dataclass(frozen=True)
class Hold:
    """The conditions (1) of every hinge on the free model unknowns: for each held model its
    projector Pi_k and its fill s0 Q Q^T (nm x nm), and where its unknowns start."""

    hinges: tuple[Hinge, ...]
    models: np.ndarray  # (H,) local model of each held block
    start: np.ndarray  # (H,) first free unknown of each held model
    Q: tuple[np.ndarray, ...]  # (nm, c) orthonormal condition vectors of each held model
    nm: int
    fixed: int = 0  # the similarity unknowns held (7 per held model)

    @property
    def count(self) -> int:
        """Conditions imposed: one per hinge, one per similarity unknown held."""
        return len(self.hinges) + self.fixed

    def projectors(self) -> np.ndarray:
        """(H, nm, nm) Pi_k = I - Q Q^T."""
        eye = np.eye(self.nm)
        return np.stack([eye - q @ q.T for q in self.Q])

    def project(self, B: np.ndarray) -> np.ndarray:
        """Pi B for a vector or matrix over the free unknowns (a copy)."""
        out = np.array(B, dtype=float, copy=True)
        M = out.reshape(out.shape[0], -1)
        for s, q in zip(self.start, self.Q):
            rows = slice(int(s), int(s) + self.nm)
            M[rows] -= q @ (q.T @ M[rows])
        return out

    def system(self, N: sp.spmatrix) -> sp.csc_matrix:
        """S' = Pi S Pi + s0 Q Q^T (the same sparsity as S)."""
        n = N.shape[0]
        rows, cols, vals = [np.arange(n)], [np.arange(n)], [np.ones(n)]
        frows, fcols, fvals = [], [], []
        diag = N.diagonal()
        idx = np.arange(self.nm)
        for s, q in zip(self.start, self.Q):
            block = int(s) + idx
            P = -(q @ q.T)  # Pi - I on the block
            ii, jj = np.meshgrid(block, block, indexing="ij")
            rows.append(ii.ravel())
            cols.append(jj.ravel())
            vals.append(P.ravel())
            # a pivot of the size of the diagonal along each held direction
            s0 = np.maximum((q * q).T @ diag[block], 1e-300)
            frows.append(ii.ravel())
            fcols.append(jj.ravel())
            fvals.append(((q * s0) @ q.T).ravel())
        Pi = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(n, n))
        fill = sp.csr_matrix((np.concatenate(fvals), (np.concatenate(frows), np.concatenate(fcols))),
                             shape=(n, n))
        held: sp.csc_matrix = (Pi @ N @ Pi + fill).tocsc()
        held.sort_indices()
        return held


def hold_for(obs: Observations, hinges: list[Hinge], first_free: int) -> Hold | None:
    """The conditions (1) of ``hinges`` on the free unknowns (those from ``first_free`` on), and
    the similarity (7 unknowns) of every model in ``obs.held_models`` held at 0 (the datum of
    each strip without control where the strips are adjusted together)."""
    held = obs.held_models if obs.held_models is not None else np.zeros(0, dtype=int)
    if not hinges and held.size == 0 and not obs.control_holds:
        return None
    nm = obs.n_model_unknowns
    by_model: dict[int, list[np.ndarray]] = {}
    for h in hinges:
        g = np.zeros(nm)
        g[3:6] = h.direction
        by_model.setdefault(h.holder, []).append(g)
    if obs.control_holds:  # the directions the control leaves: held on the middle model
        k = _middle_model(obs)
        for kind, axis, _ in obs.control_holds:
            g = np.zeros(nm)
            if kind == "scale":
                g[6] = 1.0
            else:
                g[3:6] = axis
            by_model.setdefault(k, []).append(g)
    for k in held.tolist():
        by_model.setdefault(int(k), []).extend(np.eye(nm)[:7])
    models = np.array(sorted(by_model))
    Q = tuple(np.linalg.qr(np.column_stack(by_model[int(k)]))[0] for k in models)
    return Hold(tuple(hinges), models, nm * models - first_free, Q, nm,
                7 * int(held.size) + len(obs.control_holds))


def _middle_model(obs: Observations) -> int:
    """The model nearest the middle of the block (its rows' centroid; the lowest index on a
    tie): a rotation of the whole block turns every model alike, so one holds it."""
    M = obs.n_models
    cnt = np.maximum(np.bincount(obs.model, minlength=M), 1)
    c = np.column_stack([np.bincount(obs.model, obs.x[:, i], M) for i in range(3)]) / cnt[:, None]
    return int(np.argmin(np.linalg.norm(c[:, :2], axis=1)))


class HeldFactor(Factor):
    """The factor of S' (:meth:`Hold.system`): solutions of S x = b on the conditions (1)."""

    def __init__(self, base: Factor, hold: Hold) -> None:
        super().__init__(base.ordering, base._diag, base.pivots(), base.solve)
        self.info = base.info
        self._base = base
        self._hold = hold

    def solve(self, B: np.ndarray) -> np.ndarray:
        return self._hold.project(self._base.solve(self._hold.project(B)))

    def quadratic(self, B: np.ndarray) -> np.ndarray:
        return self._base.quadratic(self._hold.project(np.asarray(B, dtype=float)))

    def inverse_sets(self, U: np.ndarray) -> np.ndarray:
        """Blocks of the held inverse Pi S'^-1 Pi (the held models' unknowns projected; a set
        that holds only part of a held model's unknowns takes held solves)."""
        U = np.asarray(U, dtype=np.int64)
        out = self._base.inverse_sets(U)
        h = self._hold
        P = h.projectors()
        for j, s in enumerate(h.start.tolist()):
            own = np.arange(s, s + h.nm)
            hit = np.isin(U, own)
            for i in np.flatnonzero(hit.any(axis=1)):
                pos = [int(np.flatnonzero(U[i] == u)[0]) if (U[i] == u).any() else -1 for u in own]
                if min(pos) < 0:
                    out[i] = self._inverse_by_solves(U[i:i + 1])[0]
                    continue
                W = np.eye(U.shape[1])
                W[np.ix_(pos, pos)] = P[j]
                out[i] = W @ out[i] @ W.T
        return out
