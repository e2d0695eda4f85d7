"""The block file: :func:`read_block` parses and validates ``block.csv`` (one row per model point,
see docs/formats.md) into a :class:`~postcal.core.block.Block`; :func:`block_from_table` validates
a table already in memory.

Every problem is an :class:`~postcal.errors.InputError` naming the file, the row (file line,
header = line 1) or the model and point ids, and what to do.
"""

from __future__ import annotations

import difflib
import io
import os
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from ..config import MEASUREMENT_SD
from ..core.block import (
    IMAGE_SD_COLUMN,
    KIND_PC,
    KIND_TIE,
    KINDS,
    Block,
    listing,
    natural_key,
)
from ..core.block import MAX_LISTED as _MAX_LISTED
from ..core.block import lines_of as _lines_of
from ..core.table import as_arrow, cell, codes, encoded, from_numpy, numbers, to_numpy
from ..errors import InputError
from .tables import fail_rows, fold_header
from .text import (
    check_file_text,
    check_text,
    csv_header,
    file_row_lines,
    open_text,
    row_lines,
    stream_bytes,
)

__all__ = ["CORRECTION_COLUMNS", "KNOWN_COLUMNS", "MAX_COORDINATE", "REQUIRED", "block_from_table",
           "normal_header", "read_block"]

REQUIRED = ("strip", "model", "point", "x", "y", "z")
MAX_COORDINATE = 1e8  # m: beyond any projected or geocentric coordinate on Earth
FAR_FACTOR = 1000.0  # a row farther from the block's centre than this many block extents: an error
MIN_SPREAD = 1e-4  # a model whose points span less than this share of the block's extent: an error


def _check_header(columns: list[str], source: str) -> None:
    if len(columns) == 1 and any(d in columns[0] for d in ";\t|"):
        raise InputError(
            f"{source}: the header has one column {columns[0][:60]!r}: the file seems to use "
            "another delimiter (';' or tab, perhaps with decimal commas); postcal reads "
            "comma-separated files with decimal points"
        )
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        hints = []
        for c in missing:
            close = difflib.get_close_matches(c, [str(k).strip().lower() for k in columns], n=1)
            near = [k for k in columns if str(k).strip().lower() == (close[0] if close else None)]
            hints.append(f"{c!r}" + (f" (found {near[0]!r})" if near else ""))
        raise InputError(
            f"{source}: missing column {', '.join(hints)}; the header must name "
            f"{', '.join(REQUIRED)} (and optionally kind); found {', '.join(map(repr, columns))}"
        )
    dup = sorted({c for c in columns if columns.count(c) > 1})
    if dup:
        raise InputError(f"{source}: column {', '.join(dup)} appears more than once in the header")


def _read_table(src: Any, source: str) -> tuple[pa.Table, np.ndarray | None]:
    """Parse the file: pyarrow's multi-threaded reader first, pandas to diagnose a failure.

    Id and extra columns are read as text exactly as written, x, y, z as float64.  Returns the
    table and the physical line of every row (None: row + 2).
    """
    if isinstance(src, Path):  # pyarrow reads the file itself: no copy of it in memory
        with open(src, "rb") as handle:
            data = handle.read(1 << 16)
    else:
        data = stream_bytes(src)
    if not isinstance(src, Path):
        check_text(data, source)
    else:
        check_file_text(src, source)
    raw = csv_header(data, source)
    header = normal_header(raw)
    _check_header(header, source)
    spaced = any(c != c.lstrip() for c in raw[1:])  # ", " separators: pandas skips the spaces
    table = None if spaced else _read_arrow(str(src) if isinstance(src, Path) else data, raw)
    if table is None:  # pyarrow refused the file: pandas says why, or reads what it accepts
        table = as_arrow(_read_pandas(src if isinstance(src, Path) else io.BytesIO(data), header,
                                      source, spaced))
    table = table.rename_columns(header)
    if table.num_rows == 0:
        raise InputError(f"{source}: the file has a header but no rows")
    lines = file_row_lines(src) if isinstance(src, Path) else row_lines(data)
    return table, (lines if lines is not None and lines.size == table.num_rows else None)


KNOWN_COLUMNS = frozenset(REQUIRED + ("kind", "sx", "sy", "sz", "id", "dx", "dy", "dz"))


def normal_header(columns: list[str]) -> list[str]:
    """Header names stripped of spaces; postcal's own column names in any case (``Strip``).

    Extra columns keep their spelling (stripped), so that they are carried through as given.
    """
    return fold_header(columns, KNOWN_COLUMNS)



def _read_arrow(data: bytes | str, header: list[str]) -> pa.Table | None:
    import pyarrow.csv as pacsv

    types = {c: (pa.float64() if c.strip().lower() in ("x", "y", "z") else pa.string()) for c in header}
    try:
        # a path as the bytes the system gave (a name that is not UTF-8: pyarrow encodes a str)
        with (pa.OSFile(os.fsencode(data)) if isinstance(data, str) else pa.BufferReader(data)) as source:
            arrow = pacsv.read_csv(source, convert_options=pacsv.ConvertOptions(
                column_types=types, strings_can_be_null=False, quoted_strings_can_be_null=False))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    return arrow


def _read_pandas(src: Any, header: list[str], source: str, spaced: bool = False) -> Any:
    """The file read by pandas (a DataFrame): what pyarrow refused, or the reason why."""
    import pandas as pd  # only for the files pyarrow refuses: its import costs 0.5 s

    dtypes: dict[str, type[str] | str] = {c: str for c in header}  # ids as text, xyz float64
    dtypes.update({"x": "float64", "y": "float64", "z": "float64"})
    try:
        table = pd.read_csv(src, dtype=dtypes, keep_default_na=False, header=0, names=header,
                            skipinitialspace=spaced, na_values={"x": [""], "y": [""], "z": [""]})
    except UnicodeDecodeError as exc:
        raise InputError(f"{source}: not UTF-8 text: {exc}") from None
    except pd.errors.ParserError as exc:
        raise InputError(
            f"{source}: {exc}; check the delimiter (',') and that numbers use a decimal point"
        ) from None
    except ValueError as exc:  # a non-numeric coordinate: find the row the slow way
        if hasattr(src, "seek"):
            src.seek(0)
        table = pd.read_csv(src, dtype=str, keep_default_na=False, header=0, names=header,
                            skipinitialspace=spaced)
        for c in ("x", "y", "z"):
            bad = pd.to_numeric(table[c], errors="coerce").isna().to_numpy()
            if bad.any():
                first = np.flatnonzero(bad)
                lines = file_row_lines(src) if isinstance(src, Path) else row_lines(src.getvalue())
                raise fail_rows(
                    source, first, f"column {c} is not a number ({table[c].iloc[first[0]]!r})",
                    "coordinates must be numbers with a decimal point, in metres",
                    lines if lines is not None and lines.size == len(table) else None) from None
        raise InputError(f"{source}: {exc}") from None
    return table


def _natural_order(codes: np.ndarray, uniques: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    values = uniques.tolist()
    order = sorted(range(len(values)), key=lambda i: (natural_key(values[i]), str(values[i])))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank[codes], uniques[np.array(order, dtype=np.int64)]


def _id_codes(table: pa.Table, source: str,
              row_line: np.ndarray | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Integer codes and distinct values of the id columns; strips in sorted id order (the
    result must not depend on the order of the file)."""
    out = {}
    for c in ("strip", "model", "point"):
        # white space around an id is not part of it (the rule of every input,
        # :func:`postcal.io.inputcheck.clean_id`): "P1 " and "P1" are one point
        ids, uniques = codes(table.column(c), strip=True)
        if c == "strip":  # natural order (S2 before S10), whatever the order of the file
            ids, uniques = _natural_order(ids, uniques)
        empty = np.asarray(uniques == "", dtype=bool)
        if empty.any():
            rows = np.flatnonzero(empty[ids])
            raise fail_rows(source, rows, f"empty {c} id", f"give every row a {c} id", row_line)
        out[c] = (ids, uniques)
    return out


CORRECTION_COLUMNS = ("dx", "dy", "dz")


def _check_corrections(table: pa.Table, source: str,
                       row_line: np.ndarray | None = None) -> None:
    """dx, dy, dz of an earlier correction (they accumulate): numbers in m, or empty."""
    for c in CORRECTION_COLUMNS:
        if c not in table.column_names:
            continue
        values, empty = numbers(table.column(c))
        bad = (np.isnan(values) & ~empty) | np.isinf(values)
        bad |= np.abs(np.nan_to_num(values)) > MAX_COORDINATE
        if bad.any():
            rows = np.flatnonzero(bad)
            raise fail_rows(source, rows, f"column {c} is not a finite number "
                             f"({_text(table, c, rows[0])!r})", "dx, dy, dz hold the correction "
                             "of an earlier run in metres, to which this one is added: give "
                             "numbers, leave the cells empty, or remove the columns", row_line)


def _check_image_sd(table: pa.Table, source: str, row_line: np.ndarray | None = None) -> None:
    """The column image_sd of a block formed by postcal form: the sd of an image coordinate
    in mm within the range of a measurement's sd (:data:`postcal.config.MEASUREMENT_SD`), or
    empty."""
    if IMAGE_SD_COLUMN not in table.column_names:
        return
    values, empty = numbers(table.column(IMAGE_SD_COLUMN))
    given = ~empty
    lo, hi = MEASUREMENT_SD["lo"], MEASUREMENT_SD["hi"]
    with np.errstate(invalid="ignore"):
        bad = given & ~((values >= lo) & (values <= hi))  # NaN, inf, text, out of range
    if bad.any():
        rows = np.flatnonzero(bad)
        v = values[rows[0]]
        what = (f"is {v:g} mm, outside [{lo:g}, {hi:g}] mm" if np.isfinite(v)
                else f"is not a finite number ({_text(table, IMAGE_SD_COLUMN, rows[0])!r})")
        raise fail_rows(source, rows, f"column {IMAGE_SD_COLUMN} {what}",
                        f"{IMAGE_SD_COLUMN} (written by postcal form) is the sd of an image "
                        "coordinate in mm, a few micrometres (0.002 to 0.01 mm): give that, "
                        "leave the cell empty, or remove the column for a block whose models "
                        "were not formed from one measurement per photo and point", row_line)


def _text(table: pa.Table, name: str, row: int) -> str:
    """A cell as the file has it (for a message)."""
    value = cell(table, name, row)
    return "" if value is None else str(value)


def _validate_values(table: pa.Table, xyz: np.ndarray, source: str,
                     row_line: np.ndarray | None = None) -> npt.NDArray[np.int8]:
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise fail_rows(source, np.flatnonzero(bad), "missing, NaN or infinite coordinate",
                         "every row needs finite x, y, z in metres", row_line)
    huge = np.abs(xyz) > MAX_COORDINATE
    if huge.any():
        rows = np.flatnonzero(huge.any(axis=1))
        c = "xyz"[int(np.argmax(huge[rows[0]]))]
        raise fail_rows(source, rows, f"column {c} is {xyz[rows[0], 'xyz'.index(c)]:g}, beyond "
                         f"{MAX_COORDINATE:g} m", "coordinates are ground coordinates in metres; "
                         "check for a typing error, a missing decimal point or a wrong unit",
                         row_line)
    if "kind" not in table.column_names:
        return np.zeros(table.num_rows, dtype=np.int8)
    ids, uniques = codes(table.column("kind"))
    known = {k: i for i, k in enumerate(KINDS)} | {"": KIND_TIE}
    kind: npt.NDArray[np.int8] = np.array([known.get(u.strip().lower(), -1) for u in uniques],
                                          dtype=np.int8)[ids]
    if (kind < 0).any():
        rows = np.flatnonzero(kind < 0)
        raise fail_rows(source, rows, f"unknown kind {_text(table, 'kind', rows[0])!r}",
                         f"kind must be one of {', '.join(KINDS)} (empty means tie)", row_line)
    return kind


def _check_duplicates(table: pa.Table, model_code: np.ndarray, point_code: np.ndarray,
                      source: str, row_line: np.ndarray | None = None) -> None:
    key = model_code * (int(point_code.max()) + 1) + point_code
    _, first = np.unique(key, return_index=True)
    if first.size < key.size:
        dup = np.ones(key.size, dtype=bool)
        dup[first] = False  # np.unique gives the first occurrence of each key
        rows = np.flatnonzero(dup)
        r = rows[0]
        raise InputError(
            f"{source}: line {listing(_lines_of(rows, row_line))}: duplicate (model, point): model "
            f"{_text(table, 'model', r)} point {_text(table, 'point', r)} appears more than once; "
            "keep one row per model and point")


def _model_order(strips: tuple[np.ndarray, np.ndarray], models: tuple[np.ndarray, np.ndarray],
                 source: str) -> tuple[np.ndarray, ...]:
    """Strip and model indices; models renumbered strip by strip in file order."""
    strip_code, strip_ids = strips
    model_code, model_raw = models
    first = np.full(model_raw.size, -1)
    first[model_code[::-1]] = np.arange(model_code.size)[::-1]
    m_strip = strip_code[first]
    elsewhere = strip_code != m_strip[model_code]
    if elsewhere.any():
        bad = np.unique(model_code[elsewhere])
        raise InputError(f"{source}: model {listing(model_raw[bad])} is listed under more than one "
                         "strip; a model belongs to one strip")
    order = np.lexsort((first, m_strip))  # strip by strip, then order of appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return strip_ids, model_raw[order], m_strip[order], rank[model_code]


def _check_photo_ids(kind: np.ndarray, row_point: np.ndarray, point_ids: np.ndarray,
                     source: str, row_line: np.ndarray | None) -> None:
    """A point id is a photo (rows of kind pc) or a ground point, not both: merged, the
    adjustment would tie a projection centre to a tie point and fail with another diagnosis."""
    pc = kind == KIND_PC
    photo = np.zeros(point_ids.size, dtype=bool)
    photo[row_point[pc]] = True
    both = ~pc & photo[row_point]
    if both.any():
        rows = np.flatnonzero(both)
        p = str(point_ids[row_point[rows[0]]])
        raise fail_rows(source, rows, f"point {p} (kind {KINDS[int(kind[rows[0]])]}) has the id "
                        "of a photo (rows of kind pc)",
                        "a photo's id names its projection centre only: rename the point", row_line)


def _photo_chain(block_rows: dict[str, np.ndarray], model_ids: np.ndarray, model_strip: np.ndarray,
                 point_ids: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Left and right projection-centre rows of every model from the chain of shared photos."""
    kind, row_model, row_point = block_rows["kind"], block_rows["row_model"], block_rows["row_point"]
    n_models = model_ids.size
    pc_rows = np.flatnonzero(kind == KIND_PC)
    counts = np.bincount(row_model[pc_rows], minlength=n_models)
    if (counts != 2).any():
        bad = np.flatnonzero(counts != 2)
        detail = ", ".join(f"{model_ids[m]} ({counts[m]})" for m in bad[:_MAX_LISTED])
        raise InputError(f"{source}: model {detail}: every model needs exactly two rows of kind pc "
                         "(its projection centres, point id = photo id)")
    pc_rows = pc_rows[np.argsort(row_model[pc_rows], kind="stable")]
    pair = pc_rows.reshape(n_models, 2)  # two pc rows per model, models in order
    photo = row_point[pair]
    # a photo in models of two strips: one of its rows in another strip than the row written
    # last for it (any one of them is the reference)
    strip_of = model_strip[row_model[pair.ravel()]]
    ref = np.full(point_ids.size, -1, dtype=np.int64)
    ref[photo.ravel()] = strip_of
    other = strip_of != ref[photo.ravel()]
    if other.any():
        bad = point_ids[np.unique(photo.ravel()[other])]
        raise InputError(f"{source}: photo {listing(bad)} is a projection centre in models of "
                         "different strips; a photo belongs to one strip (check the strip ids)")
    sizes = np.bincount(model_strip, minlength=model_strip.max() + 1)
    if (sizes == 1).any():
        lone = model_ids[np.isin(model_strip, np.flatnonzero(sizes == 1))]
        raise InputError(f"{source}: model {listing(lone)} is alone in its strip; a strip needs at "
                         "least two models (the shared photo orders the two photos of a model)")
    same = model_strip[1:] == model_strip[:-1]
    a, b = photo[:-1], photo[1:]
    shared = (a[:, :, None] == b[:, None, :])  # (M-1, 2, 2)
    n_shared = shared.sum(axis=(1, 2))
    broken = same & (n_shared != 1)
    if broken.any():
        k = np.flatnonzero(broken)
        detail = "; ".join(f"{model_ids[i]} and {model_ids[i + 1]} share {n_shared[i]}"
                           for i in k[:_MAX_LISTED])
        raise InputError(f"{source}: consecutive models of a strip must share exactly one photo: "
                         f"{detail}; list the models of each strip in flight order")
    # index (0/1) of the photo of model k shared with model k+1
    next_slot = np.full(n_models, -1)
    prev_slot = np.full(n_models, -1)
    idx = np.flatnonzero(same)
    next_slot[idx] = shared[idx].any(axis=2).argmax(axis=1)
    prev_slot[idx + 1] = shared[idx].any(axis=1).argmax(axis=1)
    clash = (next_slot >= 0) & (prev_slot >= 0) & (next_slot == prev_slot)
    if clash.any():
        bad = model_ids[clash]
        raise InputError(f"{source}: model {listing(bad)} shares the same photo with the models "
                         "before and after it; list the models of each strip in flight order")
    right_slot = np.where(next_slot >= 0, next_slot, 1 - prev_slot)
    left_slot = 1 - right_slot
    ar = np.arange(n_models)
    return pair[ar, left_slot], pair[ar, right_slot]


def read_block(src: str | os.PathLike[str] | IO[str]) -> Block:
    """Read and validate a block file (path, ``'-'`` for stdin, or an open text stream).

    Raises
    ------
    InputError
        For every problem of the file, naming the file, the lines or ids, and what to do.
    """
    handle, source = open_text(src)
    table, row_line = _read_table(handle, source)
    block = block_from_table(table, source, row_line)
    # the parsed string columns, now kept dictionary-encoded in the block, go back to the
    # system (arrow's pool keeps freed memory: 0.4 GB at 8 M rows)
    del table
    pa.default_memory_pool().release_unused()
    return block


def block_from_table(table: Any, source: str = "<table>",
                     row_line: np.ndarray | None = None) -> Block:
    """Validate a table in the block.csv schema (id columns as text; a pyarrow Table or a
    pandas DataFrame) into a :class:`Block`.

    ``row_line``: the physical file line of every row, if not row + 2 (blank lines).
    """
    table = as_arrow(table, ("strip", "model", "point", "kind"))
    for c in ("strip", "model", "point", "kind"):  # the id columns kept dictionary-encoded
        if c in table.column_names:
            table = table.set_column(table.column_names.index(c), c, encoded(table.column(c)))
    # x, y, z column by column into one array (n, 3) in column order, and the table's float
    # columns made views of it: the coordinates once in memory (183 MB at 8 M rows), the same
    # values in the table as read
    xyz = np.empty((3, table.num_rows)).T
    for i, c in enumerate("xyz"):
        column = table.column(c)
        plain = pa.types.is_float64(column.type) and column.null_count == 0
        to_numpy(column if plain else column.cast(pa.float64()), out=xyz[:, i])
        if plain:
            table = table.set_column(table.column_names.index(c), c, from_numpy(xyz[:, i]))
    ids = _id_codes(table, source, row_line)
    kind = _validate_values(table, xyz, source, row_line)
    _check_corrections(table, source, row_line)
    _check_image_sd(table, source, row_line)
    row_point, point_ids = ids["point"]
    _check_duplicates(table, ids["model"][0], row_point, source, row_line)
    _check_photo_ids(kind, row_point, point_ids, source, row_line)
    strip_ids, model_ids, model_strip, row_model = _model_order(ids["strip"], ids["model"], source)
    rows = {"kind": kind, "row_model": row_model, "row_point": row_point}
    left, right = _photo_chain(rows, model_ids, model_strip, point_ids, source)
    block = Block(source, table, xyz, kind, row_model, row_point, point_ids, model_ids,
                  model_strip, strip_ids, left, right, row_line)
    _check_extent(block)
    return block


def _check_extent(block: Block) -> None:
    """Coordinates plausible against the block's own extent, every model spread over an area.

    A row thousands of block sizes away is a typing error or another coordinate system, not a
    blunder to snoop; a model whose points coincide has no geometry to estimate from.  Both
    would reach the solvers only as overflow or a singular system.
    """
    xyz = block.xyz
    # column by column (contiguous): the same numbers as along axis 0, 3 times faster
    centre = np.array([np.median(xyz[:, i]) for i in range(3)])
    lo, hi = np.array([np.percentile(xyz[:, i], [10, 90]) for i in range(2)]).T
    extent = max(float((hi - lo).max()), 1.0)  # robust: one wild row does not widen it
    dist = (xyz[:, 0] - centre[0]) ** 2
    dist += (xyz[:, 1] - centre[1]) ** 2
    dist += (xyz[:, 2] - centre[2]) ** 2
    np.sqrt(dist, out=dist)
    far = dist > FAR_FACTOR * extent
    if far.any():
        rows = np.flatnonzero(far)
        raise InputError(block.describe_rows(
            rows, f"{dist[rows[0]]:.3g} m from the centre of the block, more than {FAR_FACTOR:g} "
            f"times its extent ({extent:.3g} m)") + "; check the coordinates (a typing error, a "
            "missing decimal point, another coordinate system)")
    points = np.flatnonzero(block.kind != KIND_PC)
    if points.size == 0:
        return
    m = block.row_model[points]
    spread = np.zeros(block.n_models)
    for axis in (0, 1):
        v = xyz[points, axis]
        top = np.full(block.n_models, -np.inf)
        low = np.full(block.n_models, np.inf)
        np.maximum.at(top, m, v)
        np.minimum.at(low, m, v)
        spread = np.maximum(spread, np.where(np.isfinite(top), top - low, np.inf))
    flat = np.flatnonzero(spread < MIN_SPREAD * extent)
    if flat.size:
        detail = ", ".join(f"{block.model_ids[k]} ({spread[k]:.3g} m)" for k in flat[:_MAX_LISTED])
        raise InputError(f"{block.source}: model {detail}: its points lie (nearly) on top of each "
                         f"other, over less than {MIN_SPREAD:g} of the block's extent "
                         f"({extent:.3g} m); a model needs points spread over its area (check "
                         "the coordinates of these models)")

