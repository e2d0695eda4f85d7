"""Reading and writing: the only stage that touches files.

:func:`read_block` parses and validates ``block.csv`` (one row per model point, see docs/formats.md) into a
:class:`Block`; every problem is an :class:`~postcal.errors.InputError` naming the file, the row
(file line, header = line 1) or the model and point ids, and what to do.  Writers put outputs in
place atomically (temporary file in the same folder, then rename) and never replace an existing
file unless asked to.
"""

from __future__ import annotations

import difflib
import io
import json
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt
import pandas as pd
import yaml

from ..config import Config, config_from_mapping
from ..core.block import (
    KIND_PC,
    KIND_TIE,
    KINDS,
    Block,
    Control,
    listing,
)
from ..core.block import MAX_LISTED as _MAX_LISTED
from ..core.block import lines_of as _lines_of
from ..errors import InputError
from .inputcheck import find_nul, not_a_file, read_bounded
from .outputs import OutputPlan, atomic_write
from .yamlsafe import load_yaml, source_name

# Block, Control and the kinds live in postcal.core.block; they stay importable from here
__all__ = ["CONTROL_COLUMNS", "CSV_DIGITS", "KINDS", "KIND_PC", "KNOWN_COLUMNS", "REQUIRED", "Block",
           "Control", "atomic_write", "block_from_table", "check_writable", "normal_header",
           "read_block", "read_config", "read_control", "read_points", "read_yaml", "write_csv",
           "write_json", "write_yaml"]

REQUIRED = ("strip", "model", "point", "x", "y", "z")
MAX_COORDINATE = 1e8  # m: beyond any projected or geocentric coordinate on Earth
FAR_FACTOR = 1000.0  # a row farther from the block's centre than this many block extents: an error
CONTROL_SD_RANGE = (1e-6, 1e4)  # m: a control sd outside is a wrong unit (and a singular system)
MIN_SPREAD = 1e-4  # a model whose points span less than this share of the block's extent: an error
_BLANK_LINE = re.compile(rb"\n[ \t\r]*\n")  # an empty or white line between two rows




def _fail_rows(source: str, rows: np.ndarray, what: str, todo: str,
               row_line: np.ndarray | None = None) -> InputError:
    lines = listing(_lines_of(rows, row_line))
    return InputError(f"{source}: line {lines}: {what}; {todo}")


def open_text(src: str | os.PathLike[str] | IO[str]) -> tuple[Any, str]:
    if isinstance(src, (str, os.PathLike)):
        path = Path(src)
        if str(src) == "-":  # bytes: a non-UTF-8 stdin is a message, not a decoding crash
            stdin = getattr(sys.stdin, "buffer", sys.stdin)  # read with a limit, checked as read
            data = read_bounded(stdin, "<stdin>", what="CSV text",
                                head=lambda b: _check_text(b, "<stdin>", partial=True))
            return io.BytesIO(data), "<stdin>"
        if not path.is_file():
            raise InputError(not_a_file(path))
        return path, str(path)
    return src, getattr(src, "name", "<stream>")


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


def _read_table(src: Any, source: str) -> pd.DataFrame:
    """Parse the file: pyarrow's multi-threaded reader first, pandas to diagnose a failure.

    Id and extra columns are read as text exactly as written, x, y, z as float64.
    """
    if isinstance(src, Path):  # pyarrow reads the file itself: no copy of it in memory
        with open(src, "rb") as handle:
            data = handle.read(1 << 16)
    else:
        data = stream_bytes(src)
    if not isinstance(src, Path):
        _check_text(data, source)
    else:
        _check_file_text(src, source)
    raw = csv_header(data, source)
    header = normal_header(raw)
    _check_header(header, source)
    spaced = any(c != c.lstrip() for c in raw[1:])  # ", " separators: pandas skips the spaces
    table = None if spaced else _read_arrow(str(src) if isinstance(src, Path) else data, raw)
    if table is None:  # pyarrow refused the file: pandas says why, or reads what it accepts
        table = _read_pandas(src if isinstance(src, Path) else io.BytesIO(data), header, source,
                             spaced)
    table.columns = header
    if table.empty:
        raise InputError(f"{source}: the file has a header but no rows")
    lines = _file_row_lines(src) if isinstance(src, Path) else row_lines(data)
    return table, (lines if lines is not None and lines.size == len(table) else None)


def _as_bytes(data: Any) -> bytes:
    return data.encode("utf-8", "surrogateescape") if isinstance(data, str) else bytes(data)


KNOWN_COLUMNS = frozenset(REQUIRED + ("kind", "sx", "sy", "sz", "id", "dx", "dy", "dz"))


def normal_header(columns: list[str]) -> list[str]:
    """Header names stripped of spaces; postcal's own column names in any case (``Strip``).

    Extra columns keep their spelling (stripped), so that they are carried through as given.
    """
    out = []
    for c in columns:
        name = str(c).strip()
        out.append(name.lower() if name.lower() in KNOWN_COLUMNS else name)
    return out


def stream_bytes(src: Any) -> bytes:
    return _as_bytes(src.read())


def _check_text(data: bytes, source: str, partial: bool = False) -> None:
    """Refuse compressed, binary and non-UTF-8 data with a message saying what it is
    (``partial``: the data are the head of a stream, perhaps cut inside a character)."""
    if data[:2] == b"\x1f\x8b":
        raise InputError(f"{source}: the data are gzip-compressed; decompress them first (gunzip)")
    if data[:4] in (b"PK\x03\x04", b"BZh9") or data[:6] == b"\xfd7zXZ\x00":
        raise InputError(f"{source}: the data are a compressed archive, not CSV text; unpack it first")
    if b"\x00" in data[:1 << 16]:
        line = data.count(b"\n", 0, data.index(b"\x00")) + 1
        raise InputError(f"{source}: line {line}: the data hold NUL bytes: a binary file, not CSV "
                         "text")
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        if partial and exc.reason == "unexpected end of data":
            return
        line = data.count(b"\n", 0, exc.start) + 1
        raise InputError(f"{source}: line {line}: not UTF-8 text (byte {data[exc.start]:#04x}); "
                         "save the file as UTF-8 (e.g. iconv -f latin1 -t utf-8)") from None


def _check_file_text(path: Path, source: str) -> None:
    """:func:`_check_text` of the head of a file, and no NUL byte anywhere in it (a NUL would
    make another id of a point, and be copied into the outputs)."""
    with open(path, "rb") as handle:
        _check_text(handle.read(1 << 16), source, partial=True)
    line = find_nul(path)
    if line is not None:
        raise InputError(f"{source}: line {line}: the file holds a NUL byte: a binary file or a "
                         "damaged one, not CSV text; remove the NUL bytes (tr -d '\\000')")


def row_lines(data: bytes) -> np.ndarray | None:
    """Physical line of every data row if the file has blank lines (the readers skip them)."""
    body = data.rstrip(b" \t\r\n")
    if not _BLANK_LINE.search(body):
        return None
    lines = body.split(b"\n")
    return np.array([i for i, text in enumerate(lines[1:], start=2) if text.strip()],
                    dtype=np.int64)


def _file_row_lines(path: Path) -> np.ndarray | None:
    """:func:`row_lines` of a file, reading it whole only if it has blank lines."""
    tail = b""
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 24):
            last = len(chunk) < 1 << 24
            if _BLANK_LINE.search(tail + (chunk.rstrip(b" \t\r\n") if last else chunk)):
                return row_lines(path.read_bytes())
            tail = chunk[-64:]
    return None


def csv_header(data: bytes, source: str) -> list[str]:
    import csv

    head = data[:1 << 16]
    if head[:2] == b"\x1f\x8b":
        raise InputError(f"{source}: the file is gzip-compressed; decompress it first (gunzip)")
    if b"\n" not in head and b"\r" in head.rstrip(b"\r"):
        raise InputError(f"{source}: the lines end in CR only (old Mac text); save the file with "
                         "LF or CRLF line endings")
    first = head[:head.find(b"\n")] if b"\n" in head else head
    try:
        line = first.decode("utf-8-sig").rstrip("\r")
    except UnicodeDecodeError as exc:
        raise InputError(f"{source}: cannot read the header line: {exc}; postcal reads UTF-8 "
                         "text") from None
    if not line.strip():
        raise InputError(f"{source}: the file is empty; it needs a header line and rows")
    try:
        return next(csv.reader([line]))
    except csv.Error as exc:
        raise InputError(f"{source}: cannot read the header line ({exc}); postcal reads "
                         "comma-separated UTF-8 text") from None


def _read_arrow(data: bytes | str, header: list[str]) -> pd.DataFrame | None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    types = {c: (pa.float64() if c.strip().lower() in ("x", "y", "z") else pa.string()) for c in header}
    try:
        source = data if isinstance(data, str) else pa.BufferReader(data)
        arrow = pacsv.read_csv(source, convert_options=pacsv.ConvertOptions(
            column_types=types, strings_can_be_null=False, quoted_strings_can_be_null=False))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    return arrow.to_pandas()


def _read_pandas(src: Any, header: list[str], source: str, spaced: bool = False) -> pd.DataFrame:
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
                lines = _file_row_lines(src) if isinstance(src, Path) else row_lines(src.getvalue())
                raise _fail_rows(
                    source, first, f"column {c} is not a number ({table[c].iloc[first[0]]!r})",
                    "coordinates must be numbers with a decimal point, in metres",
                    lines if lines is not None and lines.size == len(table) else None) from None
        raise InputError(f"{source}: {exc}") from None
    return table


def _codes(values: pd.Series, sort: bool = False) -> tuple[np.ndarray, pd.Index]:
    codes, uniques = pd.factorize(values, sort=sort)
    return codes.astype(np.int64), pd.Index(uniques)


def natural_key(text: str) -> list[tuple[int, int, str]]:
    """Sort key of an id: its runs of digits compared as numbers (S2 before S10).

    A run is compared by its length without leading zeros and then its digits, which orders
    whole numbers as ``int`` does without converting them (an id of thousands of digits is
    beyond Python's integer-string limit).
    """
    import re

    key = []
    for t in re.split(r"(\d+)", str(text)):
        if t.isdigit() and t.isascii():
            digits = t.lstrip("0")
            key.append((0, len(digits), digits))
        elif t:
            key.append((1, 0, t))
    return key


def _natural_order(codes: np.ndarray, uniques: pd.Index) -> tuple[np.ndarray, pd.Index]:
    values = uniques.tolist()  # plain str: an arrow-backed index is slow to index one by one
    order = sorted(range(len(values)), key=lambda i: (natural_key(values[i]), str(values[i])))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank[codes], uniques[order]


def _id_codes(table: pd.DataFrame, source: str,
              row_line: np.ndarray | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Integer codes and distinct values of the id columns; strips in sorted id order (the
    result must not depend on the order of the file)."""
    out = {}
    for c in ("strip", "model", "point"):
        codes, uniques = _same_ids(*_codes(table[c]))
        if c == "strip":  # natural order (S2 before S10), whatever the order of the file
            codes, uniques = _natural_order(codes, uniques)
        empty = np.asarray(uniques.str.strip() == "", dtype=bool)
        if empty.any():
            rows = np.flatnonzero(empty[codes])
            raise _fail_rows(source, rows, f"empty {c} id", f"give every row a {c} id", row_line)
        out[c] = (codes, np.asarray(uniques, dtype=object))
    return out


def _same_ids(codes: np.ndarray, uniques: pd.Index) -> tuple[np.ndarray, pd.Index]:
    """Codes of the ids by the rule of every input (:func:`postcal.io.inputcheck.clean_id`): white
    space around an id is not part of it, so ``"P1 "`` and ``"P1"`` are one point (as in
    control.csv).  Works on the distinct values only."""
    stripped = uniques.str.strip()
    if bool((stripped == uniques).all()):
        return codes, uniques
    new, merged = pd.factorize(stripped)
    return new.astype(np.int64)[codes], pd.Index(merged)


CORRECTION_COLUMNS = ("dx", "dy", "dz")


def _check_corrections(table: pd.DataFrame, source: str,
                       row_line: np.ndarray | None = None) -> None:
    """dx, dy, dz of an earlier correction (they accumulate): numbers in m, or empty."""
    for c in CORRECTION_COLUMNS:
        if c not in table:
            continue
        text = table[c].astype(str).str.strip()
        values = pd.to_numeric(text.where(text != ""), errors="coerce").to_numpy(dtype=float)
        bad = (np.isnan(values) & (text != "").to_numpy()) | np.isinf(values)
        bad |= np.abs(np.nan_to_num(values)) > MAX_COORDINATE
        if bad.any():
            rows = np.flatnonzero(bad)
            raise _fail_rows(source, rows, f"column {c} is not a finite number "
                             f"({table[c].iloc[rows[0]]!r})", "dx, dy, dz hold the correction "
                             "of an earlier run in metres, to which this one is added: give "
                             "numbers, leave the cells empty, or remove the columns", row_line)


def _validate_values(table: pd.DataFrame, xyz: np.ndarray, source: str,
                     row_line: np.ndarray | None = None) -> npt.NDArray[np.int8]:
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise _fail_rows(source, np.flatnonzero(bad), "missing, NaN or infinite coordinate",
                         "every row needs finite x, y, z in metres", row_line)
    huge = np.abs(xyz) > MAX_COORDINATE
    if huge.any():
        rows = np.flatnonzero(huge.any(axis=1))
        c = "xyz"[int(np.argmax(huge[rows[0]]))]
        raise _fail_rows(source, rows, f"column {c} is {xyz[rows[0], 'xyz'.index(c)]:g}, beyond "
                         f"{MAX_COORDINATE:g} m", "coordinates are ground coordinates in metres; "
                         "check for a typing error, a missing decimal point or a wrong unit",
                         row_line)
    if "kind" not in table:
        return np.zeros(len(table), dtype=np.int8)
    codes, uniques = _codes(table["kind"])
    known = {k: i for i, k in enumerate(KINDS)} | {"": KIND_TIE}
    kind: npt.NDArray[np.int8] = np.array([known.get(u.strip().lower(), -1) for u in uniques],
                                          dtype=np.int8)[codes]
    if (kind < 0).any():
        rows = np.flatnonzero(kind < 0)
        raise _fail_rows(source, rows, f"unknown kind {table['kind'].iloc[rows[0]]!r}",
                         f"kind must be one of {', '.join(KINDS)} (empty means tie)", row_line)
    return kind


def _check_duplicates(table: pd.DataFrame, model_code: np.ndarray, point_code: np.ndarray,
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
            f"{table['model'].iloc[r]} point {table['point'].iloc[r]} appears more than once; "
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
    strips_of_photo = pd.Series(model_strip[row_model[pair.ravel()]]).groupby(photo.ravel()).nunique()
    if (strips_of_photo > 1).any():
        bad = point_ids[strips_of_photo.index[strips_of_photo.to_numpy() > 1]]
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
    return block_from_table(table, source, row_line)


def block_from_table(table: pd.DataFrame, source: str = "<table>",
                     row_line: np.ndarray | None = None) -> Block:
    """Validate a table in the block.csv schema (id columns as text) into a :class:`Block`.

    ``row_line``: the physical file line of every row, if not row + 2 (blank lines).
    """
    xyz = table[["x", "y", "z"]].to_numpy(dtype=np.float64)
    ids = _id_codes(table, source, row_line)
    kind = _validate_values(table, xyz, source, row_line)
    _check_corrections(table, source, row_line)
    row_point, point_ids = ids["point"]
    _check_duplicates(table, ids["model"][0], row_point, source, row_line)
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
    centre = np.median(xyz, axis=0)
    lo, hi = np.percentile(xyz[:, :2], [10, 90], axis=0)
    extent = max(float((hi - lo).max()), 1.0)  # robust: one wild row does not widen it
    dist = np.sqrt(((xyz - centre) ** 2).sum(axis=1))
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


CONTROL_COLUMNS = ("point", "x", "y", "z")


def read_control(src: str | os.PathLike[str] | IO[str], block: Block | None = None) -> Control:
    """Read control.csv: columns point, x, y, z and optional sx, sy, sz (m).

    An empty sd means that coordinate is not controlled (e.g. a height-only point: sx, sy empty);
    without the sd columns every coordinate is controlled with the configured default sd (NaN
    here, filled in by the adjustment).  With ``block``, every control point must be in it.
    """
    table, source, lines = _small_csv(src, CONTROL_COLUMNS, "a control file has columns point, "
                                      "x, y, z and optionally sx, sy, sz (metres)")
    ids = table["point"].str.strip()
    if (ids == "").any():
        raise _fail_rows(source, np.flatnonzero((ids == "").to_numpy()), "empty point id",
                         "give every control point its id", lines)
    dup = ids.duplicated().to_numpy()
    if dup.any():
        raise _fail_rows(source, np.flatnonzero(dup), f"point {ids[dup].iloc[0]} listed twice",
                         "give each control point once", lines)
    xyz = _numbers(table, ("x", "y", "z"), source, allow_empty=False, row_line=lines,
                   limits=(-MAX_COORDINATE, MAX_COORDINATE))
    sd = np.full(xyz.shape, np.nan)
    if any(c in table.columns for c in ("sx", "sy", "sz")):
        sd = _numbers(table, ("sx", "sy", "sz"), source, allow_empty=True, row_line=lines)
        bad = (sd <= 0).any(axis=1)
        if bad.any():
            raise _fail_rows(source, np.flatnonzero(bad), "a standard deviation is not positive",
                             "give sd in metres > 0, or leave it empty for an uncontrolled "
                             "coordinate", lines)
        _numbers(table, ("sx", "sy", "sz"), source, allow_empty=True, row_line=lines,
                 limits=CONTROL_SD_RANGE)
        sd = np.where(np.isnan(sd), np.inf, sd)  # empty: not controlled
    if block is not None:
        unknown = ~ids.isin(block.point_ids).to_numpy()
        if unknown.any():
            raise _fail_rows(source, np.flatnonzero(unknown), f"point {listing(ids[unknown])} is "
                             f"not in the block {block.source}",
                             "check the point ids (control.csv must use the ids of block.csv)",
                             lines)
    return Control(source, ids.to_numpy(dtype=object), xyz, sd)


def _small_csv(src: str | os.PathLike[str] | IO[str], required: tuple[str, ...],
               schema: str) -> tuple[pd.DataFrame, str, np.ndarray | None]:
    """A small CSV file as text columns (stripped header), with its required columns and rows,
    and the physical line of every row where blank lines make it differ from row + 2."""
    handle, source = open_text(src)
    data = handle.read_bytes() if isinstance(handle, Path) else stream_bytes(handle)
    _check_text(data, source)
    header = normal_header(csv_header(data, source))
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{source}: missing column {', '.join(map(repr, missing))}; {schema}")
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)  # a row longer than the header
            table = pd.read_csv(io.BytesIO(data), dtype=str, keep_default_na=False,
                                skipinitialspace=True, index_col=False)
    except pd.errors.ParserWarning:
        raise InputError(f"{source}: line {_long_row(data, len(header))}: more fields than the "
                         f"header has columns ({len(header)}); check the delimiter (',') and "
                         "the decimal point") from None
    except (pd.errors.ParserError, ValueError) as exc:
        raise InputError(f"{source}: {exc}; check the delimiter (',')") from None
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup or len(table.columns) != len(header):
        raise InputError(f"{source}: the header names {', '.join(dup) or 'a column'} more than "
                         "once or does not match the rows; give each column once")
    table.columns = header
    if table.empty:
        raise InputError(f"{source}: the file has a header but no rows")
    lines = row_lines(data)
    return table, source, (lines if lines is not None and lines.size == len(table) else None)


def _long_row(data: bytes, width: int) -> int:
    """The line of the first row with more than ``width`` fields (0 if none)."""
    import csv

    text = data.decode("utf-8-sig", "replace").splitlines()
    for i, fields in enumerate(csv.reader(text), start=1):
        if len(fields) > width:
            return i
    return 0


def _numbers(table: pd.DataFrame, cols: tuple[str, ...], source: str, allow_empty: bool,
             row_line: np.ndarray | None = None,
             limits: tuple[float, float] | None = None) -> np.ndarray:
    """The columns as floats; not a number, or outside ``limits``: an error naming the line."""
    out = np.full((len(table), len(cols)), np.nan)
    for i, c in enumerate(cols):
        if c not in table:
            continue
        text = table[c].str.strip()
        values = pd.to_numeric(text.where(text != ""), errors="coerce").to_numpy(dtype=float)
        bad = (np.isnan(values) & (text != "").to_numpy()) | np.isinf(values)
        if not allow_empty:
            bad |= (text == "").to_numpy()
        if bad.any():
            rows = np.flatnonzero(bad)
            raise _fail_rows(source, rows, f"column {c} is not a number ({table[c].iloc[rows[0]]!r})",
                             "coordinates and sd must be numbers with a decimal point, in metres",
                             row_line)
        if limits is not None:
            bad = (values < limits[0]) | (values > limits[1])
            if bad.any():
                rows = np.flatnonzero(bad)
                raise _fail_rows(source, rows, f"column {c} is {values[rows[0]]:g}, outside "
                                 f"[{limits[0]:g}, {limits[1]:g}] m", "check the value and its "
                                 "unit (metres)", row_line)
        out[:, i] = values
    return out


def read_points(src: str | os.PathLike[str] | IO[str]) -> pd.DataFrame:
    """A point file for ``postcal predict``: columns x, y (numbers) and optionally id."""
    table, source, lines = _small_csv(src, ("x", "y"), "a point file has columns x, y (and "
                                      "optionally id)")
    xy = _numbers(table, ("x", "y"), source, allow_empty=False, row_line=lines,
                  limits=(-MAX_COORDINATE, MAX_COORDINATE))
    return pd.DataFrame({"id": table["id"] if "id" in table else np.arange(len(table)) + 1,
                         "x": xy[:, 0], "y": xy[:, 1]})


def read_yaml(path: str | os.PathLike[str]) -> Any:
    """The content of a YAML file; InputError if it is missing or not YAML.

    The strict loader (:mod:`postcal.io.yamlsafe`): no aliases, YAML 1.2 numbers, unique keys.
    """
    return load_yaml(path)


def read_config(path: str | os.PathLike[str] | None, base: Config | None = None) -> Config:
    """Read a postcal.yaml file and overlay it on ``base`` (default: the defaults)."""
    if path is None:
        return base or Config()
    if not Path(path).is_file():
        raise InputError(not_a_file(path, "configuration file"))
    return config_from_mapping(read_yaml(path), base=base, source=source_name(path))


def write_yaml(path: str | os.PathLike[str], data: Any) -> None:
    """Write a mapping as YAML (keys in the given order)."""
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def check_writable(path: str | os.PathLike[str] | None, force: bool, inputs: tuple[str, ...] = ()) -> None:
    """Fail early (before any computation) if an output would replace a file or an input.

    One output; a command with several builds one :class:`~postcal.io.outputs.OutputPlan`.
    """
    plan = OutputPlan([("an input file", s) for s in inputs], force)
    plan.add("output", path)
    plan.check()


def write_csv(path: str | os.PathLike[str], table: pd.DataFrame) -> None:
    """Write a table as CSV (pyarrow's writer: about 6x faster than DataFrame.to_csv).

    Values are written unquoted, as a person would type them; only if some text value holds a
    comma, quote or line break is every text value quoted (pyarrow knows no per-value choice).
    Floats are rounded to :data:`CSV_DIGITS` significant digits of their column's largest
    magnitude (coordinates of 5e6 m to 1e-7 m; a correction column to 1e-14 of its largest
    value, so a computed 1.4e-17 is written 0) and then in the shortest form that reads back to
    that number (docs/cli.md, number formatting).  Formatting
    floats is most of the cost, so slices of rows are formatted in parallel threads (pyarrow
    releases the GIL) and joined in order: the bytes do not depend on the number of threads.
    """
    import csv

    import pyarrow as pa

    arrow = pa.Table.from_pandas(_rounded(table), preserve_index=False)
    line = io.StringIO()
    csv.writer(line, lineterminator="\n").writerow(table.columns)
    header = line.getvalue().encode("utf-8")

    def write(handle: IO[bytes]) -> None:
        # the quoting decided before the first byte (one scan of the text columns), so that
        # each part is written as soon as it is formatted: the whole file is never in memory
        style = "needed" if _needs_quotes(arrow) else "none"
        try:
            handle.write(header)
            for part in _csv_parts(arrow, style):
                handle.write(part)
        except pa.ArrowInvalid:
            if style == "needed" or not handle.seekable():
                raise
            handle.seek(0)  # a value the scan let through: write it all again, quoted
            handle.truncate()
            handle.write(header)
            for part in _csv_parts(arrow, "needed"):
                handle.write(part)

    atomic_write(path, write)


def _needs_quotes(arrow: Any) -> bool:
    """Whether a text value of the table holds a comma, a quote or a line break (CSV then
    quotes every text value; pyarrow knows no per-value choice)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    special = np.zeros(256, dtype=bool)
    special[[ord(","), ord('"'), ord("\r"), ord("\n")]] = True
    for col in arrow.columns:
        if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
            continue
        # the bytes of the text first (a byte table lookup); only where one of the four is
        # there (or may be: a buffer can hold bytes outside its slice), the values themselves
        chunks = [c.buffers()[2] for c in col.chunks]
        if not any(b is not None and special[np.frombuffer(b, dtype=np.uint8)].any()
                   for b in chunks):
            continue
        if pc.any(pc.match_substring_regex(col, r'[,"\r\n]')).as_py():
            return True
    return False


CSV_DIGITS = 14  # significant digits of a float column's largest magnitude in CSV outputs


def _rounded(table: pd.DataFrame) -> pd.DataFrame:
    """Float columns rounded to :data:`CSV_DIGITS` digits of their largest magnitude."""
    floats = [c for c in table.columns if pd.api.types.is_float_dtype(table[c].dtype)]
    if not floats:
        return table
    out = table.copy(deep=False)
    for c in floats:
        v = table[c].to_numpy()
        finite = np.abs(v[np.isfinite(v)])
        top = float(finite.max()) if finite.size else 0.0
        if top > 0:
            out[c] = np.round(v, int(np.clip(CSV_DIGITS - np.ceil(np.log10(top)), 0, 300)))
    return out


def _csv_parts(arrow: Any, style: str, rows_per_part: int = 100_000) -> Iterator[bytes]:
    """CSV bytes (no header) of consecutive row slices, formatted in parallel (at most a few
    slices ahead of the one written), in order."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    import pyarrow.csv as pacsv

    options = pacsv.WriteOptions(include_header=False, quoting_style=style)

    def one(start: int) -> bytes:
        sink = io.BytesIO()
        pacsv.write_csv(arrow.slice(start, rows_per_part), sink, options)
        return sink.getvalue()

    starts = list(range(0, max(arrow.num_rows, 1), rows_per_part))
    workers = min(os.cpu_count() or 1, 8)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        queue = deque(pool.submit(one, s) for s in starts[:workers + 1])
        rest = iter(starts[workers + 1:])
        while queue:
            part = queue.popleft().result()
            nxt = next(rest, None)
            if nxt is not None:
                queue.append(pool.submit(one, nxt))
            yield part


def write_json(path: str | os.PathLike[str], data: dict[str, Any]) -> None:
    """Write a JSON document (sorted keys are not used: the report's order is its reading order).

    JSON has no NaN or infinity: such a value (a quantity that could not be computed) is written
    as null, and a warning names where.
    """
    try:
        text = json.dumps(data, separators=(",", ":"), allow_nan=False) + "\n"  # compact: no indent
    except ValueError:  # the slow path only when needed
        bad: list[str] = []
        text = json.dumps(_finite(data, "", bad), separators=(",", ":"), allow_nan=False) + "\n"
        import logging

        logging.getLogger("postcal").warning(
            "%s: %d value(s) not finite, written as null: %s", path, len(bad), listing(bad))
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def _finite(value: Any, where: str, bad: list[str]) -> Any:
    """A copy of a JSON-like value with non-finite floats replaced by None (paths in ``bad``)."""
    if isinstance(value, dict):
        return {k: _finite(v, f"{where}.{k}" if where else str(k), bad) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v, f"{where}[{i}]", bad) for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist(), where, bad)
    if isinstance(value, (float, np.floating)) and not np.isfinite(value):
        bad.append(where)
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value
