"""Correction of the model coordinates: P_corrected = P - R_m J u (docs/method.md section 4).

The correction is a smooth field fitted to the model area.  It is not applied where it means
nothing: to the rows of a tie pair rejected as a gross error (the point is wrong, correcting it
hides that), and to rows outside their model's area by more than :data:`OUTSIDE_MARGIN` (the
field would be extrapolated, e.g. 577 m for a point 10 km off).  Those rows are written
uncorrected with the reason in the column ``correction_flag``: ``blunder`` or ``outside_model``
(empty for a corrected row).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import numpy as np
import pandas as pd

from ..errors import ComputationError
from .block import KIND_PC, Block


class RejectedPair(Protocol):
    """What the correction needs of a rejected tie pair (a
    :class:`~postcal.results.records.Blunder`): its point and its two models."""

    @property
    def point(self) -> str: ...

    @property
    def models(self) -> tuple[str, str]: ...


FLAG_COLUMN = "correction_flag"
BLUNDER, OUTSIDE = "blunder", "outside_model"
# rows farther than this many model bases outside the model's area (between the two nadirs
# along the base, the block's typical half-width across it) are outside the model
OUTSIDE_MARGIN = 0.5


def corrections(J_active: np.ndarray, u_model: np.ndarray, block: Block) -> np.ndarray:
    """Correction (n, 3) added to every row, in metres: -R_m J u; zero for projection centres.

    ``J_active`` is the ground Jacobian of the rows that are not pc, in row order; ``u_model``
    (M, K) the base parameters applied to each model.
    """
    active = np.flatnonzero(block.kind != KIND_PC)
    out = np.zeros((block.kind.size, 3))
    out[active] = -np.einsum("nik,nk->ni", J_active, u_model[block.row_model[active]])
    return out


def outside_model(block: Block, margin: float = OUTSIDE_MARGIN) -> np.ndarray:
    """Rows (not pc) outside their model's area by more than ``margin`` model bases.

    The area of a model, in the frame of its base (planimetric, from the left to the right
    projection centre): along the base between the two nadirs, across it within the block's
    median half-width of the models (robust against the row being judged); heights within one
    flying height of the model's median ground height.
    """
    xyz = block.xyz
    left, right = xyz[block.left_pc_row], xyz[block.right_pc_row]
    base = right[:, :2] - left[:, :2]
    length = np.hypot(base[:, 0], base[:, 1])
    ok = length > 0
    u = np.where(ok[:, None], base / np.where(ok, length, 1.0)[:, None], [1.0, 0.0])
    rows = np.flatnonzero(block.kind != KIND_PC)
    out = np.zeros(block.kind.size, dtype=bool)
    if rows.size == 0:
        return out
    m = block.row_model[rows]
    B = np.where(ok, length, 1.0)[m]
    d = xyz[rows, :2] - left[m, :2]
    s = (d * u[m]).sum(axis=1) / B  # 0 at the left nadir, 1 at the right one
    t = (d[:, 0] * -u[m, 1] + d[:, 1] * u[m, 0]) / B  # across the base, in bases
    per_model = pd.Series(np.abs(t)).groupby(m).median()  # half-width of each model, robust
    # twice the median |t|: the extent for evenly spread points, wider for the standard layout
    half = 2.0 * float(np.median(per_model.to_numpy()))
    z_ground = pd.Series(xyz[rows, 2]).groupby(m).median().reindex(range(block.n_models))
    height = np.abs((left[:, 2] + right[:, 2]) / 2 - z_ground.to_numpy())
    dz = np.abs(xyz[rows, 2] - z_ground.to_numpy()[m])
    far = ((s < -margin) | (s > 1 + margin) | (np.abs(t) > half + margin)
           | (dz > np.maximum(height[m], 1.0)))
    out[rows] = far & ok[m]
    return out


def correction_flags(block: Block, blunders: Iterable[RejectedPair] = (),
                     margin: float = OUTSIDE_MARGIN) -> np.ndarray:
    """Per row: "" (corrected), "blunder" (a row of a rejected tie pair) or "outside_model"."""
    flags = np.full(block.kind.size, "", dtype=object)
    blunders = list(blunders)
    if blunders:  # the ids looked up only where there is something to look up
        models = {str(m): i for i, m in enumerate(block.model_ids)}
        points = {str(p): i for i, p in enumerate(block.point_ids)}
        keys = [points[b.point] * block.n_models + models[str(name)] for b in blunders
                if b.point in points for name in b.models if str(name) in models]
        row_key = block.row_point.astype(np.int64) * block.n_models + block.row_model
        flags[np.isin(row_key, np.array(keys, dtype=np.int64))] = BLUNDER
    flags[outside_model(block, margin)] = OUTSIDE  # the more specific reason
    return flags


def corrected_table(block: Block, corr: np.ndarray, blunders: Iterable[RejectedPair] = ()) -> pd.DataFrame:
    """The input rows, in order, with corrected x, y, z, the correction dx, dy, dz and the
    column ``correction_flag``.

    Every input column is kept.  If the input already carries dx, dy, dz (a corrected file
    corrected again) they accumulate, so they always give the total change from the original.
    Rows of rejected tie pairs (``blunders``, as in ``SolveResult.blunders``) and rows outside
    their model are written uncorrected (see the module docstring).
    """
    flags = correction_flags(block, blunders)
    corr = np.where((flags == "")[:, None], corr, 0.0)
    bad = ~np.isfinite(corr).all(axis=1)
    if bad.any():  # an ill-conditioned solve: never write it
        raise ComputationError(block.describe_rows(np.flatnonzero(bad), "the correction is not "
                                                   "finite (an ill-conditioned solution)")
                               + "; check the settings (sd, p_field) and the data of these models")
    table = block.table.copy()
    xyz = block.xyz + corr
    for i, c in enumerate("xyz"):
        table[c] = xyz[:, i]
        d = "d" + c
        prior = pd.to_numeric(table[d], errors="coerce").fillna(0.0).to_numpy() if d in table else 0.0
        table[d] = prior + corr[:, i]
    table[FLAG_COLUMN] = flags.astype(str)
    return table


def flag_counts(flags: np.ndarray) -> dict[str, int]:
    """Rows written uncorrected, by reason (for the report)."""
    return {BLUNDER: int((flags == BLUNDER).sum()), OUTSIDE: int((flags == OUTSIDE).sum())}
