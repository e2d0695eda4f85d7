"""The small point files: control.csv (:func:`read_control`) and the point file of ``postcal
predict`` (:func:`read_points`), read by :func:`postcal.io.tables.read_small_csv`.
"""

from __future__ import annotations

import os
from typing import IO, TYPE_CHECKING

import numpy as np

from ..core.block import Block, Control, listing
from .block import KNOWN_COLUMNS, MAX_COORDINATE
from .tables import column_ids, column_numbers, fail_rows, read_small_csv, table_lines

if TYPE_CHECKING:  # imported where a control file is read: solve without one needs no pandas
    import pandas as pd

__all__ = ["CONTROL_COLUMNS", "CONTROL_SD_RANGE", "read_control", "read_points"]

CONTROL_COLUMNS = ("point", "x", "y", "z")
CONTROL_SD_RANGE = (1e-6, 1e4)  # m: a control sd outside is a wrong unit (and a singular system)
_NUMBERS = "coordinates and sd must be numbers with a decimal point, in metres"


def read_control(src: str | os.PathLike[str] | IO[str], block: Block | None = None) -> Control:
    """Read control.csv: columns point, x, y, z and optional sx, sy, sz (m).

    An empty sd means that coordinate is not controlled (e.g. a height-only point: sx, sy empty);
    without the sd columns every coordinate is controlled with the configured default sd (NaN
    here, filled in by the adjustment).  With ``block``, every control point must be in it.
    """
    import pandas as pd  # the small file's table is a DataFrame (read_small_csv)

    table, source = read_small_csv(src, CONTROL_COLUMNS, "a control file has columns point, "
                                   "x, y, z and optionally sx, sy, sz (metres)", fold=KNOWN_COLUMNS,
                                   strip=False)
    lines = table_lines(table)
    ids = pd.Series(column_ids(table, "point", source, "give every control point its id"))
    dup = ids.duplicated().to_numpy()
    if dup.any():
        raise fail_rows(source, np.flatnonzero(dup), f"point {ids[dup].iloc[0]} listed twice",
                        "give each control point once", lines)
    xyz = np.column_stack([column_numbers(table, c, source, "m", limits=(-MAX_COORDINATE, MAX_COORDINATE),
                                          todo=_NUMBERS) for c in ("x", "y", "z")])
    sd = np.full(xyz.shape, np.nan)
    if any(c in table.columns for c in ("sx", "sy", "sz")):
        given = [c for c in ("sx", "sy", "sz") if c in table]  # an absent column: NaN, not controlled
        for c in given:
            sd[:, ("sx", "sy", "sz").index(c)] = column_numbers(table, c, source, "m", allow_empty=True,
                                                                todo=_NUMBERS)
        bad = (sd <= 0).any(axis=1)
        if bad.any():
            raise fail_rows(source, np.flatnonzero(bad), "a standard deviation is not positive",
                            "give sd in metres > 0, or leave it empty for an uncontrolled "
                            "coordinate", lines)
        for c in given:
            column_numbers(table, c, source, "m", allow_empty=True, limits=CONTROL_SD_RANGE, todo=_NUMBERS)
        sd = np.where(np.isnan(sd), np.inf, sd)  # empty: not controlled
    if block is not None:
        unknown = ~ids.isin(block.point_ids).to_numpy()
        if unknown.any():
            raise fail_rows(source, np.flatnonzero(unknown), f"point {listing(ids[unknown])} is "
                            f"not in the block {block.source}",
                            "check the point ids (control.csv must use the ids of block.csv)",
                            lines)
    return Control(source, ids.to_numpy(dtype=object), xyz, sd)


def read_points(src: str | os.PathLike[str] | IO[str]) -> pd.DataFrame:
    """A point file for ``postcal predict``: columns x, y (numbers) and optionally id."""
    import pandas as pd  # the small file's table is a DataFrame (read_small_csv)

    table, source = read_small_csv(src, ("x", "y"), "a point file has columns x, y (and "
                                   "optionally id)", fold=KNOWN_COLUMNS, strip=False)
    xy = np.column_stack([column_numbers(table, c, source, "m", limits=(-MAX_COORDINATE, MAX_COORDINATE),
                                         todo=_NUMBERS) for c in ("x", "y")])
    return pd.DataFrame({"id": table["id"] if "id" in table else np.arange(len(table)) + 1,
                         "x": xy[:, 0], "y": xy[:, 1]})
