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
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import ComputationError
from .block import KIND_PC, Block
from .design import ground_jacobian
from .geometry import Geometry
from .table import from_numpy, numbers, strings, with_column


class RejectedPair(Protocol):
    """What the correction needs of a rejected tie pair (a
    :class:`~postcal.results.records.Blunder`): its point and its two models."""

    @property
    def point(self) -> str: ...

    @property
    def models(self) -> tuple[str, str]: ...


FLAG_COLUMN = "correction_flag"
BLUNDER, OUTSIDE = "blunder", "outside_model"
FLAGS = ("", BLUNDER, OUTSIDE)  # the flag of each code of :func:`flag_codes`
# rows farther than this many model bases outside the model's area (between the two nadirs
# along the base, the block's typical half-width across it) are outside the model
OUTSIDE_MARGIN = 0.5
CHUNK_ROWS = 1 << 18  # rows of the outside-model test at a time


def corrections(J_active: np.ndarray, u_model: np.ndarray, block: Block) -> np.ndarray:
    """Correction (n, 3) added to every row, in metres: -R_m J u; zero for projection centres.

    ``J_active`` is the ground Jacobian of the rows that are not pc, in row order; ``u_model``
    (M, K) the base parameters applied to each model.
    """
    active = np.flatnonzero(block.kind != KIND_PC)
    out = np.zeros((block.kind.size, 3))
    out[active] = -np.einsum("nik,nk->ni", J_active, u_model[block.row_model[active]])
    return out


def corrections_of(geom: Geometry, block: Block, y_convention: str, u_model: np.ndarray,
                   chunk: int = 4096) -> np.ndarray:
    """:func:`corrections` with the Jacobian computed ``chunk`` rows at a time (the same
    numbers, without the Jacobian of every row in memory: 1.6 GB at 1,000,000 models)."""
    active = np.flatnonzero(block.kind != KIND_PC)
    out = np.zeros((block.kind.size, 3))
    for start in range(0, active.size, chunk):
        rows = active[start:start + chunk]
        J = ground_jacobian(geom, block, y_convention, rows=rows, chunk=chunk)
        out[rows] = -np.einsum("nik,nk->ni", J, u_model[block.row_model[rows]])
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
    Bm = np.where(ok, length, 1.0)
    rows = np.flatnonzero(block.kind != KIND_PC)
    out = np.zeros(block.kind.size, dtype=bool)
    if rows.size == 0:
        return out
    m = block.row_model[rows]
    if (m[1:] < m[:-1]).any():  # whole models in each chunk: the rows model by model
        order = np.argsort(m, kind="stable")
        rows, m = rows[order], m[order]

    def along_across(part: slice) -> tuple[np.ndarray, np.ndarray]:
        """s (0 at the left nadir, 1 at the right one) and |t| (across the base), in bases."""
        mm = m[part]
        d = xyz[rows[part], :2] - left[mm, :2]
        B = Bm[mm]
        return ((d * u[mm]).sum(axis=1) / B,
                np.abs((d[:, 0] * -u[mm, 1] + d[:, 1] * u[mm, 0]) / B))

    parts = _model_chunks(m)
    per_model = np.full(block.n_models, np.nan)  # half-width of each model, robust
    z_ground = np.full(block.n_models, np.nan)
    for part in parts:
        mm = m[part]
        first, n_local = int(mm[0]), int(mm[-1]) - int(mm[0]) + 1
        _, t = along_across(part)
        per_model[first:first + n_local] = group_median(t, mm - first, n_local)
        z_ground[first:first + n_local] = group_median(xyz[rows[part], 2], mm - first, n_local)
    # twice the median |t|: the extent for evenly spread points, wider for the standard layout
    half = 2.0 * float(np.median(per_model[~np.isnan(per_model)]))
    height = np.maximum(np.abs((left[:, 2] + right[:, 2]) / 2 - z_ground), 1.0)
    for part in parts:
        mm = m[part]
        s_, t = along_across(part)
        far = (s_ < -margin) | (s_ > 1 + margin) | (t > half + margin)
        far |= np.abs(xyz[rows[part], 2] - z_ground[mm]) > height[mm]
        out[rows[part]] = far & ok[mm]
    return out


def _model_chunks(m: np.ndarray) -> list[slice]:
    """Slices of about :data:`CHUNK_ROWS` of the rows (sorted by model ``m``), each of whole
    models."""
    size = CHUNK_ROWS
    cuts = [0]
    while cuts[-1] < m.size:
        end = cuts[-1] + size
        cuts.append(m.size if end >= m.size else int(np.searchsorted(m, m[end], side="left"))
                    if m[end] != m[cuts[-1]] else int(np.searchsorted(m, m[end], side="right")))
    return [slice(a, b) for a, b in zip(cuts[:-1], cuts[1:])]


def group_median(values: np.ndarray, groups: np.ndarray, n_groups: int,
                 small: int = 16) -> np.ndarray:
    """The median of the values of each group (NaN for a group without values): the mean of the
    two middle values of an even count, as pandas' groupby median.

    Groups of at most ``small`` values (a model's rows, as a rule) are sorted as the rows of a
    padded matrix; the others by one sort of their values."""
    count = np.bincount(groups, minlength=n_groups)
    out = np.full(n_groups, np.nan)
    few = (count > 0) & (count <= small)
    if few.any():
        rows = np.flatnonzero(few[groups])
        order = np.argsort(groups[rows], kind="stable")  # one pass where rows come model by model
        g = (np.cumsum(few) - 1)[groups[rows[order]]]  # the group's place among the few
        c = count[few]
        start = np.cumsum(c) - c
        pad = np.full((c.size, int(c.max())), np.inf)
        pad[g, np.arange(g.size) - start[g]] = values[rows[order]]
        pad.sort(axis=1)
        i = np.arange(c.size)
        out[few] = (pad[i, c // 2] + pad[i, (c - 1) // 2]) / 2
    many = count > small
    if many.any():
        rows = np.flatnonzero(many[groups])
        order = np.lexsort((values[rows], groups[rows]))
        v = values[rows][order]
        c = np.bincount(groups[rows], minlength=n_groups)
        start = np.cumsum(c) - c
        out[many] = (v[(start + c // 2)[many]] + v[(start + (c - 1) // 2)[many]]) / 2
    return out


def flag_codes(block: Block, blunders: Iterable[RejectedPair] = (),
               margin: float = OUTSIDE_MARGIN) -> np.ndarray:
    """Per row the index into :data:`FLAGS`: 0 corrected, 1 a row of a rejected tie pair,
    2 outside its model (the more specific reason).

    A blunder names its point and two models.  Their rows are found without a dictionary of
    the block's ids: one pass over the model ids asks whether each is one of the few models
    named (a set of those names), and among the rows of those models the ones of the point."""
    out = np.zeros(block.kind.size, dtype=np.int8)
    blunders = list(blunders)
    if blunders:
        named = {str(name) for b in blunders for name in b.models}
        of_model = np.fromiter((str(m) in named for m in block.model_ids), dtype=bool,
                               count=block.n_models)
        rows = np.flatnonzero(of_model[block.row_model])
        wanted = {(str(name), b.point) for b in blunders for name in b.models}
        models, points = block.model_ids[block.row_model[rows]], block.point_ids[block.row_point[rows]]
        hit = np.fromiter(((str(m), str(p)) in wanted for m, p in zip(models, points)),
                          dtype=bool, count=rows.size)
        out[rows[hit]] = 1
    out[outside_model(block, margin)] = 2
    return out


def correction_flags(block: Block, blunders: Iterable[RejectedPair] = (),
                     margin: float = OUTSIDE_MARGIN) -> np.ndarray:
    """Per row: "" (corrected), "blunder" (a row of a rejected tie pair) or "outside_model"."""
    flags: np.ndarray = np.array(FLAGS, dtype=object)[flag_codes(block, blunders, margin)]
    return flags


def corrected_table(block: Block, corr: np.ndarray, blunders: Iterable[RejectedPair] = ()) -> pa.Table:
    """The input rows, in order, with corrected x, y, z, the correction dx, dy, dz and the
    column ``correction_flag`` (a pyarrow Table: ``.to_pandas()`` makes it a DataFrame).

    Every input column is kept.  If the input already carries dx, dy, dz (a corrected file
    corrected again) they accumulate, so they always give the total change from the original.
    Rows of rejected tie pairs (``blunders``, as in ``SolveResult.blunders``) and rows outside
    their model are written uncorrected (see the module docstring).
    """
    flags = flag_codes(block, blunders)
    applied = flags == 0
    bad = applied & ~np.isfinite(corr).all(axis=1)
    if bad.any():  # an ill-conditioned solve: never write it
        raise ComputationError(block.describe_rows(np.flatnonzero(bad), "the correction is not "
                                                   "finite (an ill-conditioned solution)")
                               + "; check the settings (sd, p_field) and the data of these models")
    table = block.table
    for i, c in enumerate("xyz"):  # a column at a time (64 MB of temporaries at 8 M rows)
        ci = np.where(applied, corr[:, i], 0.0)
        table = with_column(table, c, block.xyz[:, i] + ci)
        d = "d" + c
        if d in table.column_names:
            values, _ = numbers(table.column(d))
            ci = np.where(np.isnan(values), 0.0, values) + ci
        else:
            ci = 0.0 + ci
        table = with_column(table, d, ci)
    return with_column(table, FLAG_COLUMN, pc.take(strings(FLAGS), from_numpy(flags)))


def flag_counts(flags: Any) -> dict[str, int]:
    """Rows written uncorrected, by reason (for the report): ``flags`` the column
    ``correction_flag`` (an array of its strings, or the table's column)."""
    if isinstance(flags, (pa.Array, pa.ChunkedArray)):
        return {f: int(pc.sum(pc.equal(flags, strings([f])[0])).as_py() or 0)
                for f in (BLUNDER, OUTSIDE)}
    return {BLUNDER: int((flags == BLUNDER).sum()), OUTSIDE: int((flags == OUTSIDE).sum())}
