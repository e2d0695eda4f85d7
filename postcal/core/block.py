"""The domain types of a block: its rows, their kinds, and the control of its points.

A :class:`Block` is what :func:`postcal.io.block.read_block` makes of ``block.csv`` (validated:
every later stage relies on it); a :class:`Control` is what
:func:`postcal.io.control.read_control` makes of ``control.csv``.  This module does no I/O and
imports neither pandas nor the reader.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:  # the type of Block.table only: the reader makes the table
    import pyarrow as pa

__all__ = ["KINDS", "KIND_CHECK", "KIND_CONTROL", "KIND_PC", "KIND_TIE", "MAX_LISTED", "Block", "listing",
           "natural_key", "Control", "lines_of", "IMAGE_SD_COLUMN", "FOCAL_LENGTH_COLUMN",
           "plural", "noun"]

KINDS = ("tie", "control", "check", "pc")
KIND_TIE, KIND_CONTROL, KIND_CHECK, KIND_PC = range(4)
MAX_LISTED = 5  # ids or lines listed in a message before "and N more"
IMAGE_SD_COLUMN = "image_sd"  # the column postcal form writes: sd of the image coordinates, mm
# the column postcal form writes: the camera constant its models were formed with, mm (what
# postcal solve takes where no focal length is given)
FOCAL_LENGTH_COLUMN = "focal_length_mm"

def natural_key(text: str) -> list[tuple[int, int, str]]:
    """Sort key of an id: its runs of digits compared as numbers (S2 before S10).

    A run is compared by its length without leading zeros and then its digits, which orders
    whole numbers as ``int`` does without converting them (an id of thousands of digits is
    beyond Python's integer-string limit).
    """
    key = []
    for t in re.split(r"(\d+)", str(text)):
        if t.isdigit() and t.isascii():
            digits = t.lstrip("0")
            key.append((0, len(digits), digits))
        elif t:
            key.append((1, 0, t))
    return key


def listing(values: Any) -> str:
    """The first :data:`MAX_LISTED` of ``values`` for a message, then "and N more"."""
    values = list(values)
    more = f" and {len(values) - MAX_LISTED} more" if len(values) > MAX_LISTED else ""
    return ", ".join(str(v) for v in values[:MAX_LISTED]) + more


def plural(n: int, word: str, many: str | None = None) -> str:
    """``1 strip``, ``2 strips`` (``many``: the plural where it is not ``word + "s"``)."""
    return f"{n} {word if n == 1 else (many or word + 's')}"


def noun(n: int, word: str, many: str | None = None) -> str:
    """``word`` or its plural for ``n`` things, without the number (``strips S1, S2``)."""
    return word if n == 1 else (many or word + "s")


def lines_of(rows: Any, row_line: np.ndarray | None) -> Any:
    """Physical file line(s) of data row(s): row + 2, or the map where blank lines intervene."""
    return np.asarray(rows) + 2 if row_line is None else row_line[np.asarray(rows)]


@dataclass(frozen=True)
class Block:
    """A validated block-adjustment output.

    Models are numbered 0..M-1 strip by strip in flight order (the order of the file).
    """

    source: str  # file name used in messages
    table: pa.Table  # the rows as read; id and extra columns are strings, exactly as in the file
    xyz: np.ndarray  # (n, 3) ground coordinates in metres, float64
    kind: np.ndarray  # (n,) kind code, index into KINDS
    row_model: np.ndarray  # (n,) model index of every row
    row_point: np.ndarray  # (n,) point index of every row, into point_ids
    point_ids: np.ndarray  # (P,) point ids (str)
    model_ids: np.ndarray  # (M,) model ids (str), strip by strip in flight order
    model_strip: np.ndarray  # (M,) strip index of every model
    strip_ids: np.ndarray  # (S,) strip ids (str), sorted
    left_pc_row: np.ndarray  # (M,) row of the left (earlier) projection centre of every model
    right_pc_row: np.ndarray  # (M,) row of the right projection centre
    # (n,) physical file line of every row where blank lines make it differ from row + 2
    row_line: np.ndarray | None = None

    @property
    def n_models(self) -> int:
        return int(self.model_ids.size)

    @property
    def n_strips(self) -> int:
        return int(self.strip_ids.size)

    def line(self, row: int | np.ndarray) -> Any:
        """File line number of a row (the header is line 1; blank lines count)."""
        return lines_of(row, self.row_line)

    def describe_rows(self, rows: np.ndarray, what: str) -> str:
        """'model M point P (line L)' for the first few rows."""
        rows = np.asarray(rows)
        items = [
            f"model {self.model_ids[self.row_model[r]]} point {self.point_ids[self.row_point[r]]}"
            f" (line {self.line(r)})"
            for r in rows[:MAX_LISTED]
        ]
        more = f" and {rows.size - MAX_LISTED} more" if rows.size > MAX_LISTED else ""
        return f"{self.source}: {what}: {'; '.join(items)}{more}"


    def recorded_focal_length(self) -> float | None:
        """The camera constant (mm) of :data:`FOCAL_LENGTH_COLUMN`, the record of postcal form;
        None without the column.  An InputError names the lines where it is not one positive
        number for the whole block."""
        if FOCAL_LENGTH_COLUMN not in self.table.column_names:
            return None
        from .table import numbers  # lazy: pyarrow's compute functions

        values, _ = numbers(self.table.column(FOCAL_LENGTH_COLUMN))  # NaN: empty, not a number
        bad = np.flatnonzero(~(values > 0) | ~np.isfinite(values))
        if bad.size:
            raise _bad_record(self, bad, "not a positive number of mm")
        if values.size and np.ptp(values) > 1e-9 * values.max():
            other = np.flatnonzero(np.abs(values - values[0]) > 1e-9 * values.max())
            raise _bad_record(self, other, f"another value than {values[0]:g} mm (line "
                              f"{self.line(0)}): one camera constant for the whole block")
        return float(values[0]) if values.size else None


def _bad_record(block: Block, rows: np.ndarray, what: str) -> InputError:
    """The InputError of a bad value in :data:`FOCAL_LENGTH_COLUMN` at ``rows``."""
    lines = ", ".join(str(block.line(int(r))) for r in rows[:MAX_LISTED])
    more = f" and {rows.size - MAX_LISTED} more" if rows.size > MAX_LISTED else ""
    return InputError(f"{block.source}: column {FOCAL_LENGTH_COLUMN} (the camera constant "
                      f"postcal form recorded), line {lines}{more}: {what}")


@dataclass(frozen=True)
class Control:
    """Reference coordinates of control and check points (control.csv)."""

    source: str  # file name for messages
    point_ids: np.ndarray  # (c,) point ids (str)
    xyz: np.ndarray  # (c, 3) reference coordinates, m
    sd: np.ndarray  # (c, 3) sd of each coordinate, m; NaN: that coordinate is not controlled
