"""The writers of output files: CSV (pyarrow, in parallel), JSON and YAML, each through the
atomic writer (:func:`postcal.io.atomic.atomic_write`), so that an output is complete or absent.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from typing import IO, Any

import numpy as np
import yaml

from ..core.block import listing, plural
from ..core.table import from_numpy, to_numpy
from .atomic import atomic_write

__all__ = ["CSV_DIGITS", "write_csv", "write_json", "write_yaml"]


def write_yaml(path: str | os.PathLike[str], data: Any) -> None:
    """Write a mapping as YAML (keys in the given order)."""
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def write_csv(path: str | os.PathLike[str], table: Any) -> None:
    """Write a table (a pyarrow Table, or a pandas DataFrame) as CSV (pyarrow's writer: about
    6x faster than DataFrame.to_csv).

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

    arrow = table if isinstance(table, pa.Table) else pa.Table.from_pandas(table,
                                                                          preserve_index=False)
    rounding = _rounding(arrow)
    line = io.StringIO()
    csv.writer(line, lineterminator="\n").writerow(arrow.column_names)
    header = line.getvalue().encode("utf-8")

    def write(handle: IO[bytes]) -> None:
        # the quoting decided before the first byte (one scan of the text columns), so that
        # each part is written as soon as it is formatted: the whole file is never in memory
        style = "needed" if _needs_quotes(arrow) else "none"
        try:
            handle.write(header)
            for part in _csv_parts(arrow, style, rounding):
                handle.write(part)
        except pa.ArrowInvalid:
            if style == "needed" or not handle.seekable():
                raise
            handle.seek(0)  # a value the scan let through: write it all again, quoted
            handle.truncate()
            handle.write(header)
            for part in _csv_parts(arrow, "needed", rounding):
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
        if pa.types.is_dictionary(col.type):  # its values: the dictionaries, each once
            seen = {c.dictionary.buffers()[-1].address: c.dictionary for c in col.chunks}
            col = pa.chunked_array(list(seen.values()), type=col.type.value_type)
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


def _rounding(table: Any) -> dict[int, int | None]:
    """The decimals each float column (by position) is rounded to: :data:`CSV_DIGITS` digits of
    its largest finite magnitude (None: not rounded, a column of zeros or none finite, where only
    a NaN is written as an empty cell, as pandas writes it); columns that need nothing left out.
    One pass over each column's buffers, no copy of it."""
    import pyarrow as pa

    out: dict[int, int | None] = {}
    for i, field in enumerate(table.schema):
        if not pa.types.is_floating(field.type):
            continue
        top, finite = 0.0, True
        for chunk in table.column(i).chunks:
            v = to_numpy(chunk)
            ok = np.isfinite(v)
            finite &= bool(ok.all())
            if v.size:
                top = max(top, float(np.maximum.reduce(v, where=ok, initial=-np.inf)),
                          -float(np.minimum.reduce(v, where=ok, initial=np.inf)))
        if top > 0:
            out[i] = int(np.clip(CSV_DIGITS - np.ceil(np.log10(top)), 0, 300))
        elif not finite:
            out[i] = None
    return out


def _rounded(table: Any, rounding: dict[int, int | None]) -> Any:
    """The float columns of ``table`` (a slice of rows) rounded as :func:`_rounding` says; a NaN
    made an empty cell."""
    for i, digits in rounding.items():
        v = to_numpy(table.column(i))
        if digits is not None:
            v = np.round(v, digits)
        table = table.set_column(i, table.schema.field(i).name, from_numpy(v, np.isnan(v)))
    return table


def _csv_parts(arrow: Any, style: str, rounding: dict[int, int | None],
               rows_per_part: int = 100_000) -> Iterator[bytes]:
    """CSV bytes (no header) of consecutive row slices, each rounded (:func:`_rounded`) and
    formatted in parallel (at most a few slices ahead of the one written), in order."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    import pyarrow.csv as pacsv

    options = pacsv.WriteOptions(include_header=False, quoting_style=style)

    def one(start: int) -> bytes:
        sink = io.BytesIO()
        pacsv.write_csv(_rounded(arrow.slice(start, rows_per_part), rounding), sink, options)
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
            "%s: %s not finite, written as null: %s", path, plural(len(bad), "value"), listing(bad))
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
