"""The small CSV files (control.csv, the point file of predict, the formation's measurement,
strip and centre files): THE reader of a small CSV file, its number parser and its id reader.

:func:`read_small_csv` reads a whole file as text columns with every check of a small input: the
raw bytes (compressed, binary, NUL bytes, not UTF-8: :func:`postcal.io.text.check_text`), the
header (another delimiter, a missing or repeated column) and the rows (more fields than the
header, a header but no rows).  :func:`column_numbers` and :func:`column_ids` read a column of
it, naming the physical file line of every bad row (:func:`table_lines`: blank lines skipped).
"""

from __future__ import annotations

import io
import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import IO, TYPE_CHECKING

import numpy as np

from ..core.block import lines_of, listing
from ..errors import InputError
from .text import check_text, csv_header, open_text, row_lines, stream_bytes

if TYPE_CHECKING:  # the small files' tables are DataFrames; the block reader needs no pandas
    import pandas as pd

__all__ = ["column_ids", "column_numbers", "fail_rows", "fold_header", "read_small_csv", "table_lines"]


def fail_rows(source: str, rows: np.ndarray, what: str, todo: str,
              row_line: np.ndarray | None = None) -> InputError:
    """``source: line L: what; todo`` for data rows ``rows`` (``row_line``: their physical lines,
    None: row + 2)."""
    lines = listing(lines_of(rows, row_line))
    return InputError(f"{source}: line {lines}: {what}; {todo}")


def fold_header(columns: Iterable[str], fold: Iterable[str] = ()) -> list[str]:
    """Header names stripped of spaces; those in ``fold`` in any case (``Strip`` is ``strip``).

    Other names keep their spelling (stripped), so that they are carried through as given.
    """
    known = frozenset(fold)
    out = []
    for c in columns:
        name = str(c).strip()
        out.append(name.lower() if name.lower() in known else name)
    return out


def read_small_csv(src: str | os.PathLike[str] | IO[str], required: tuple[str, ...], schema: str,
                   *, fold: Iterable[str] = (), strip: bool = True) -> tuple[pd.DataFrame, str]:
    """A small CSV file as text columns (header = line 1), its required columns checked.

    Parameters
    ----------
    src
        A path, ``'-'`` (standard input) or an open text stream.
    required
        The columns the file must have (after ``fold``).
    schema
        What the file must hold, ending the message of a missing column.
    fold
        Column names recognised in any case (e.g. ``X`` for ``x``); others are kept as written.
    strip
        Whether the values are stripped of white space (else only leading space is skipped).

    Returns
    -------
    table, source
        The rows as text (``table.attrs["lines"]``: the physical file line of every row, see
        :func:`table_lines`) and the name of the file for messages.

    Raises
    ------
    InputError
        Compressed, binary or non-UTF-8 data; another delimiter; a missing or repeated column;
        a row with more fields than the header; a header but no rows.
    """
    import pandas as pd  # here only: the block reader imports this module without pandas

    handle, source = open_text(src)
    data = handle.read_bytes() if isinstance(handle, Path) else stream_bytes(handle)
    check_text(data, source)
    header = fold_header(csv_header(data, source), fold)
    if len(header) == 1 and any(d in header[0] for d in ";\t|"):
        raise InputError(f"{source}: line 1: the header has one column {header[0][:60]!r}: the "
                         "file seems to use another delimiter; postcal reads comma-separated files with "
                         "decimal points")
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{source}: line 1: missing column {', '.join(map(repr, missing))}; "
                         f"{schema}")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise InputError(f"{source}: line 1: column {', '.join(dup)} appears more than once in "
                         "the header; keep one column of each name")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)  # a row longer than the header
            table = pd.read_csv(io.BytesIO(data), dtype=str, keep_default_na=False,
                                skipinitialspace=True, index_col=False)
    except pd.errors.ParserWarning:
        raise InputError(f"{source}: line {_long_row(data, len(header))}: more fields than the "
                         f"header has columns ({len(header)}); check the delimiter (',') and "
                         "the decimal point") from None
    except pd.errors.ParserError as exc:
        raise InputError(f"{source}: {str(exc).strip()}; check the delimiter (',') and that every row has "
                         "as many fields as the header") from None
    except UnicodeDecodeError as exc:  # checked above; kept for a stream that changes under us
        raise InputError(f"{source}: not UTF-8 text: {exc}") from None
    except ValueError as exc:
        raise InputError(f"{source}: {exc}; check the delimiter (',')") from None
    if len(table.columns) != len(header):
        raise InputError(f"{source}: the header names a column more than once or does not match "
                         "the rows; give each column once")
    table.columns = header
    if table.empty:
        raise InputError(f"{source}: the file has a header but no rows")
    if strip:
        table = table.apply(lambda c: c.str.strip())
    lines = row_lines(data)  # the readers skip blank lines: messages name physical lines
    table.attrs["lines"] = (lines if lines is not None and len(lines) == len(table)
                            else np.arange(len(table), dtype=np.int64) + 2)
    return table, source


def table_lines(table: pd.DataFrame) -> np.ndarray:
    """The physical file line of every row of a :func:`read_small_csv` (header = line 1)."""
    lines: np.ndarray = table.attrs["lines"]
    return lines


def _long_row(data: bytes, width: int) -> int:
    """The line of the first row with more than ``width`` fields (0 if none)."""
    import csv

    text = data.decode("utf-8-sig", "replace").splitlines()
    for i, fields in enumerate(csv.reader(text), start=1):
        if len(fields) > width:
            return i
    return 0


def column_numbers(table: pd.DataFrame, col: str, source: str, unit: str,
                   allow_empty: bool = False, positive: bool = False, *,
                   limits: tuple[float, float] | None = None, todo: str | None = None) -> np.ndarray:
    """THE number parser of a small CSV file: column ``col`` as floats (empty: NaN).

    Not a number (or infinite), empty without ``allow_empty``, not positive with ``positive``:
    an error naming the lines and what to do (``todo``, default: give ``col`` in ``unit``);
    outside ``limits`` (in ``unit``): an error naming the value.
    """
    import pandas as pd  # the table is one: pandas is loaded

    cells = table[col]
    text = cells.str.strip()
    values: np.ndarray = pd.to_numeric(text.where(text != ""), errors="coerce").to_numpy(dtype=float)
    bad = (np.isnan(values) & (text != "").to_numpy()) | np.isinf(values)
    if not allow_empty:
        bad |= (text == "").to_numpy()
    if positive:
        bad |= values <= 0
    if bad.any():
        rows = np.flatnonzero(bad)
        hint = todo or (f"give {col} as a number with a decimal point, in {unit}"
                        + (" (or leave it empty)" if allow_empty else ""))
        raise fail_rows(source, rows, f"column {col} is not a {'positive ' if positive else ''}number "
                        f"({cells.iloc[rows[0]]!r})", hint, table_lines(table))
    if limits is not None:
        bad = (values < limits[0]) | (values > limits[1])
        if bad.any():
            rows = np.flatnonzero(bad)
            raise fail_rows(source, rows, f"column {col} is {values[rows[0]]:g}, outside "
                            f"[{limits[0]:g}, {limits[1]:g}] {unit}", "check the value and its "
                            f"unit ({'metres' if unit == 'm' else unit})", table_lines(table))
    return values


def column_ids(table: pd.DataFrame, col: str, source: str, todo: str | None = None) -> np.ndarray:
    """The ids of column ``col`` (stripped); an empty one is an error naming its lines and what
    to do (``todo``, default: give every row an id)."""
    text = table[col].str.strip()
    ids: np.ndarray = text.to_numpy(dtype=object)
    empty = (text == "").to_numpy()
    if empty.any():
        raise fail_rows(source, np.flatnonzero(empty), f"empty {col} id", todo or f"give every row a {col} id",
                        table_lines(table))
    return ids
