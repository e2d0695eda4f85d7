"""Design: the 3 x K Jacobian of every model point, tie pairs and their discrepancies.

For a point with tangents m_L, n_L, m_R, n_R, height h and t = h^2/b (docs/method.md section 2):

    dm_L = -(1+m_L^2) phi1 + n_L kappa1                   - p(x_L, y_L)/f
    dn_L = -m_L n_L phi1 - m_L kappa1
    dm_R = -(1+m_R^2) phi2 - m_R n_R omega2 + n_R kappa2  - p(x_R, y_R)/f
    dn_R = -m_R n_R phi2 - (1+n_R^2) omega2 - m_R kappa2
    dZ = dh = t (dm_R - dm_L),  dX = h dm_L + m_L dh,
    dY = h dn_L + n_L dh (left ray)  or  (h/2)(dn_L + dn_R) + (n_L + n_R)/2 dh (mean).

The Jacobian is in the base parameters (phi1..kappa2 in rad, pa/pb in um); R_k J gives it in the
ground frame.  A tie pair (rows a, b; a in the earlier model) has the discrepancy
D = P_a - P_b, modelled as (R_a J_a - R_b J_b) u.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .block import KIND_PC, Block
from .geometry import Geometry
from .parameters import UM_PER_MM, p_basis


def tangent_jacobian(mL: np.ndarray, nL: np.ndarray, mR: np.ndarray, nR: np.ndarray, f: float,
                     x_node: float, y_nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Derivatives of the four tangents with respect to the base parameters, each (n, K).

    The p terms use the image positions x = -f m, y = -f n; p is in um, f in mm.
    """
    n, K = mL.size, 5 + 2 * y_nodes.size
    dmL, dnL, dmR, dnR = (np.zeros((n, K)) for _ in range(4))
    dmL[:, 0], dmL[:, 1] = -(1 + mL * mL), nL
    dmL[:, 5:] = p_basis(-f * mL, -f * nL, x_node, y_nodes) / (-f * UM_PER_MM)
    dnL[:, 0], dnL[:, 1] = -mL * nL, -mL
    dmR[:, 2], dmR[:, 3], dmR[:, 4] = -(1 + mR * mR), -mR * nR, nR
    dmR[:, 5:] = p_basis(-f * mR, -f * nR, x_node, y_nodes) / (-f * UM_PER_MM)
    dnR[:, 2], dnR[:, 3], dnR[:, 4] = -mR * nR, -(1 + nR * nR), -mR
    return dmL, dnL, dmR, dnR


def model_jacobian(mL: np.ndarray, nL: np.ndarray, mR: np.ndarray, nR: np.ndarray, h: np.ndarray,
                   b: np.ndarray, f: float, x_node: float, y_nodes: np.ndarray,
                   y_convention: str = "left") -> np.ndarray:
    """Jacobian (n, 3, K) of model coordinates (X, Y, Z) in the model frame."""
    return displacement(*tangent_jacobian(mL, nL, mR, nR, f, x_node, y_nodes), mL, nL, nR, h, b,
                        y_convention)


def displacement(dmL: np.ndarray, dnL: np.ndarray, dmR: np.ndarray, dnR: np.ndarray,
                 mL: np.ndarray, nL: np.ndarray, nR: np.ndarray, h: np.ndarray, b: np.ndarray,
                 y_convention: str = "left") -> np.ndarray:
    """Model-frame displacement (n, 3, K) of points whose ray tangents change by dm, dn (n, K):
    dh = t (dm_R - dm_L), dX = h dm_L + m_L dh, dY by the Y convention (docs/method.md section 2).

    Columns may be parameters (the Jacobian) or any image-error field (dm = -dx/f, dn = -dy/f).
    """
    J = np.empty((mL.size, 3, dmL.shape[1]))
    dh = J[:, 2]
    np.subtract(dmR, dmL, out=dh)
    dh *= (h * h / b)[:, None]
    J[:, 0] = h[:, None] * dmL + mL[:, None] * dh
    if y_convention == "left":
        J[:, 1] = h[:, None] * dnL + nL[:, None] * dh
    else:
        J[:, 1] = h[:, None] / 2 * (dnL + dnR) + ((nL + nR) / 2)[:, None] * dh
    return J


def ground_jacobian(geom: Geometry, block: Block, y_convention: str,
                    rows: np.ndarray | None = None, chunk: int = 65536) -> np.ndarray:
    """Jacobian (len(rows), 3, K) in the ground frame of the given rows (default: all rows).

    Projection centres have J = 0.  Computed in chunks of rows to bound the temporaries.
    """
    rows = np.arange(block.kind.size) if rows is None else np.asarray(rows)
    K = 5 + 2 * geom.y_nodes.size
    out = np.empty((rows.size, 3, K))
    for start in range(0, rows.size, chunk):
        r = rows[start:start + chunk]
        m = block.row_model[r]
        J = model_jacobian(geom.mL[r], geom.nL[r], geom.mR[r], geom.nR[r], geom.h[r],
                           geom.base[m], geom.focal_length, geom.x_node, geom.y_nodes,
                           y_convention)
        np.matmul(geom.R[m], J, out=out[start:start + chunk])
    out[~geom.active[rows]] = 0.0
    return out


@dataclass(frozen=True)
class TiePairs:
    """Pairs of rows that hold the same point in two models (a chain per point)."""

    row_a: np.ndarray  # (p,) row in the earlier model
    row_b: np.ndarray  # (p,) row in the later model
    same_strip: np.ndarray  # (p,) both models in one strip
    strip: np.ndarray  # (p,) strip index of model a
    n_single: int  # model points (not pc) seen in one model only: kept, not used
    n_pc_pairs: int  # pairs of projection centres (J = 0: no information on u)

    @property
    def size(self) -> int:
        return int(self.row_a.size)

    def select(self, mask: np.ndarray) -> TiePairs:
        return TiePairs(self.row_a[mask], self.row_b[mask], self.same_strip[mask],
                        self.strip[mask], self.n_single, self.n_pc_pairs)


def tie_pairs(block: Block) -> TiePairs:
    """Chain the models that share a point: sorted by model (strip, flight order), each
    consecutive pair of one point is a tie pair.  A point in n models gives n - 1 pairs
    (independent differences); same-strip pairs are the paper's, the others cross strips."""
    order = np.lexsort((block.row_model, block.row_point))
    point = block.row_point[order]
    link = point[1:] == point[:-1]
    a, b = order[:-1][link], order[1:][link]
    pc = block.kind[a] == KIND_PC
    counts = np.bincount(block.row_point, minlength=block.point_ids.size)
    single = int(((counts[block.row_point] == 1) & (block.kind != KIND_PC)).sum())  # said by the solve
    a, b = a[~pc], b[~pc]
    ma, mb = block.row_model[a], block.row_model[b]
    sa = block.model_strip[ma]
    return TiePairs(a, b, sa == block.model_strip[mb], sa, single, int(pc.sum()))


def pair_rows(geom: Geometry, block: Block, y_convention: str, pairs: TiePairs,
              scale: np.ndarray, which: np.ndarray | None = None, out: np.ndarray | None = None,
              chunk: int = 4096) -> np.ndarray:
    """Design (g, 3, K) of the tie pairs ``which`` (default all), the rows of DX, DY, DZ
    multiplied by ``scale`` (3,): :func:`pair_design` without the Jacobian of every row.

    The Jacobians of the two rows of each pair are computed ``chunk`` pairs at a time (a row
    is in at most two pairs: 16 % more work than once per row), so that the temporaries stay a
    few MB; the numbers are those of :func:`pair_design` (the same operations on the same
    values).  ``out``: an array (at least g, 3, K) to write into.
    """
    idx = np.arange(pairs.size) if which is None else np.asarray(which)
    K = 5 + 2 * geom.y_nodes.size
    A = np.empty((idx.size, 3, K)) if out is None else out[:idx.size]
    for start in range(0, idx.size, chunk):
        part = idx[start:start + chunk]
        Ja = ground_jacobian(geom, block, y_convention, rows=pairs.row_a[part], chunk=chunk)
        Jb = ground_jacobian(geom, block, y_convention, rows=pairs.row_b[part], chunk=chunk)
        piece = A[start:start + chunk]
        np.subtract(Ja, Jb, out=piece)
        piece *= scale[None, :, None]
    return A


def pair_discrepancies(pairs: TiePairs, xyz: np.ndarray) -> np.ndarray:
    """Discrepancies D = P_a - P_b (p, 3) of the tie pairs (m)."""
    if pairs.size == 0:
        raise InputError("no tie pairs: no point is seen in two models; post-calibration needs "
                         "tie points shared by neighbouring models (same point id)")
    D: np.ndarray = xyz[pairs.row_a] - xyz[pairs.row_b]
    return D


def pair_design(J_rows: np.ndarray, row_pos: np.ndarray, pairs: TiePairs,
                xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Design (p, 3, K) and discrepancies (p, 3) of tie pairs.

    ``J_rows`` holds the ground Jacobian of the rows listed in ``row_pos`` order: ``row_pos[r]`` is
    the position of row r in ``J_rows`` (or -1).
    """
    if pairs.size == 0:
        raise InputError("no tie pairs: no point is seen in two models; post-calibration needs "
                         "tie points shared by neighbouring models (same point id)")
    A = J_rows[row_pos[pairs.row_a]] - J_rows[row_pos[pairs.row_b]]
    D = xyz[pairs.row_a] - xyz[pairs.row_b]
    return A, D


@dataclass(frozen=True)
class Junctions:
    """Tie triplets: where consecutive models of a strip meet, the pairs of the top, nadiral and
    bottom tie point in the shared photo (the paper's points 1, 2, 3)."""

    top: np.ndarray  # (j,) pair index of point 1 (image y > 0 in the shared photo)
    middle: np.ndarray  # (j,) pair index of point 2 (near the nadir)
    bottom: np.ndarray  # (j,) pair index of point 3 (image y < 0)
    model_a: np.ndarray  # (j,) the earlier model of the junction
    strip: np.ndarray  # (j,) strip index


def junctions(block: Block, geom: Geometry, pairs: TiePairs) -> Junctions:
    """Same-strip tie pairs at the standard positions of the shared photo, grouped per junction.

    A pair is at a standard position if its point lies within x_n/2 of the shared photo's nadir
    in image x (later model's left ray); its row is top/middle/bottom by image y against
    +-y_n/2.  A junction counts only with one point of each (the nearest to the nadir column).
    """
    same = np.flatnonzero(pairs.same_strip)
    rb = pairs.row_b[same]
    x = -geom.focal_length * geom.mL[rb]
    y = -geom.focal_length * geom.nL[rb]
    yn = np.abs(geom.y_nodes).max()
    near = np.abs(x) < geom.x_node / 2
    cls = np.where(y > yn / 2, 0, np.where(y < -yn / 2, 2, 1))
    ma = block.row_model[pairs.row_a[same]]
    sel = np.flatnonzero(near)
    order = sel[np.lexsort((np.abs(x[sel]), cls[sel], ma[sel]))]  # by model, row, |x|
    key = ma[order] * 3 + cls[order]
    first = order[np.r_[True, key[1:] != key[:-1]]] if order.size else order  # nearest per (model, row)
    grid = np.full((block.n_models, 3), -1)
    grid[ma[first], cls[first]] = same[first]
    models = np.flatnonzero((grid >= 0).all(axis=1))
    tri = grid[models]
    return Junctions(tri[:, 0], tri[:, 1], tri[:, 2], models, block.model_strip[models])
