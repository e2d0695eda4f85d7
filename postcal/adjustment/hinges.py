"""The free datum held on the block's own coordinates where the ties leave a hinge
(docs/method.md section 6.6).

Strips joined by tie points on one line (flat terrain, one row of points in the sidelap) can
turn about that line: the free datum (the first model held fixed) does not fix that turn, and
the data determine it only through the noise (a 2-strip block of the model-level simulator
turned its second strip by 0.036 rad, the Gauss-Newton steps shrank by a factor 0.64 per
iteration and stopped at 20).  Since the block file is in the ground frame already, the turn is
held at the block's own coordinates: for every hinge a linear condition c^T dm = 0 on the model
increments (c the turn of the far side of the line: dw_k = a, dt_k = a x (p_k - q) for its
models k, a the line's direction, q a point on it, p_k the model's position), imposed on the
reduced model system S by

    S_c^-1 = S^-1 - S^-1 C (C^T S^-1 C)^-1 C^T S^-1,

which the factor of S gives with one solve per hinge (:class:`HeldFactor`).  Everything that
solves with the factor (the steps, the normal equations of the deformation, the redundancy
numbers of the control) sees the held system.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..linalg.sparse import Factor
from .adjust import Observations, State
from .geometry_checks import COLLINEAR  # one rule for "the shared points lie on a line"
from .normals import Reduced

__all__ = ["HeldFactor", "hinge_modes", "hold_hinges"]



class HeldFactor(Factor):
    """A factor of S with linear conditions C^T x = 0 on its solutions (S_c^-1 above)."""

    def __init__(self, base: Factor, C: np.ndarray) -> None:
        super().__init__(base.ordering, base._diag, base.pivots(), base.solve)
        self._base = base
        self._SC = base.solve(C)  # S^-1 C (n, h)
        self._G = np.linalg.inv(C.T @ self._SC)  # (C^T S^-1 C)^-1
        self._C = C

    def solve(self, B: np.ndarray) -> np.ndarray:
        X = self._base.solve(B)
        corr = self._SC @ (self._G @ (self._C.T @ X))
        out: np.ndarray = X - (corr if X.ndim == 2 else corr.ravel())
        return out

    def quadratic(self, B: np.ndarray) -> np.ndarray:
        B = np.asarray(B, dtype=float)
        Q = self._base.quadratic(B)
        W = self._SC.T @ B  # C^T S^-1 B
        out: np.ndarray = Q - W.T @ self._G @ W
        sym: np.ndarray = 0.5 * (out + out.T)
        return sym


def hinge_modes(obs: Observations, state: State) -> np.ndarray:
    """(7 M or 12 M, h) the turn of the far side of every hinge in the model unknowns.

    Two strips are hinged where the points they share (projection centres aside) lie on one
    line and the strips joined through them fall apart without it (a bridge of the graph of
    the strips); the far side is the part without the first model (the free datum's fixed one).
    """
    M, nm = obs.n_models, obs.n_model_unknowns
    assert obs.strip is not None and obs.ground is not None
    strip, ground = obs.strip, obs.ground
    # the strips of each point: (point, strip) once each, and the strip pairs of a point
    ps = np.unique(np.column_stack([obs.point[ground], strip[obs.model[ground]]]), axis=0)
    n_of = np.bincount(ps[:, 0], minlength=obs.point_ids.size)[ps[:, 0]]
    ps = ps[n_of >= 2]  # the points of two strips or more (sorted by point)
    n_of = n_of[n_of >= 2]
    two = ps[n_of == 2].reshape(-1, 2, 2)  # the common case: a point of two strips
    shared: dict[tuple[int, int], list[int]] = {}
    keys, inverse = np.unique(two[:, :, 1], axis=0, return_inverse=True)
    for g, (s, t) in enumerate(keys.tolist()):
        shared[(s, t)] = two[inverse.ravel() == g, 0, 0].tolist()
    more = ps[n_of > 2]
    for p in np.unique(more[:, 0]).tolist():  # points of three strips or more, rare
        ts = more[more[:, 0] == p, 1].tolist()
        for i in range(len(ts)):
            for j in range(i + 1, len(ts)):
                shared.setdefault((ts[i], ts[j]), []).append(p)
    edges = set(shared)
    modes = []
    sides: set[bytes] = set()  # the far sides already held
    pos = state.c + state.t  # (M, 3) position of each model
    for (s, t), mine in shared.items():
        if len(mine) < 2:
            continue
        X = state.X[np.asarray(mine)]
        d = X - X.mean(axis=0)
        _, sv, vt = np.linalg.svd(d, full_matrices=False)
        if sv[0] <= 0 or (sv.size > 1 and sv[1] > COLLINEAR * sv[0]):
            continue
        near = _reachable(int(strip[0]), edges - {(s, t)})
        if s in near and t in near:
            continue  # the strips are joined elsewhere as well: no hinge
        far = ~np.isin(strip, list(near))
        if far.tobytes() in sides or not far.any():
            continue
        sides.add(far.tobytes())
        a, q = vt[0], X.mean(axis=0)  # the line: its direction and a point on it
        e = np.zeros((M, nm))
        e[far, :3] = np.cross(a, pos[far] - q)
        e[far, 3:6] = a
        modes.append(e.ravel())
    return np.column_stack(modes) if modes else np.zeros((nm * M, 0))


def _reachable(start: int, edges: set[tuple[int, int]]) -> set[int]:
    """The strips joined to ``start`` by ``edges`` (pairs of strips)."""
    seen, todo = {start}, [start]
    while todo:
        u = todo.pop()
        for a, b in edges:
            for x, y in ((a, b), (b, a)):
                if x == u and y not in seen:
                    seen.add(y)
                    todo.append(y)
    return seen


def hold_hinges(obs: Observations, state: State, red: Reduced) -> Reduced:
    """``red`` with every hinge of a free datum held at the block's own coordinates (its factor
    a :class:`HeldFactor`; each held turn is a datum condition, not an unknown: one observation
    less is subtracted from the redundancy per hinge)."""
    if obs.datum != "free" or red.free.size == 0 or obs.strip is None:
        return red
    E = hinge_modes(obs, state)
    if E.shape[1] == 0:
        return red
    C = E[red.free]
    # the turns scaled to a common size (the shifts in metres, the rotations in radians)
    C = C / np.linalg.norm(C, axis=0)
    return replace(red, lu=HeldFactor(red.lu, C), n_obs=red.n_obs + C.shape[1])
