"""Readers of the small input files of model formation (``postcal form``): camera.yaml, the
image measurements, strips.csv, centres.csv and the kinds and full coordinates of control.csv.

The types they return are :mod:`postcal.formation`'s (:mod:`.camera`, :mod:`.inputs`): this
module sits above them, and formation imports no reader.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import IO

import numpy as np
import pandas as pd

from ..core.block import listing
from ..core.parameters import FloatArray
from ..errors import InputError
from ..formation.camera import InteriorOrientation, camera_from_mapping
from ..formation.inputs import Measurements, check_measurements
from .reading import csv_header, open_text, read_yaml, row_lines, stream_bytes


def read_camera(path: str | os.PathLike[str], require_focal: bool = True,
                base: InteriorOrientation | None = None) -> InteriorOrientation:
    """Read camera.yaml: focal_length (mm), principal_point [x0, y0] (mm), radial [k1, k2, k3]
    (mm^-2, mm^-4, mm^-6), sd (mm), pixel_size (mm, COLMAP)."""
    return camera_from_mapping(read_yaml(path), str(path), require_focal, base)


def _small_table(src: str | os.PathLike[str] | IO[str], required: tuple[str, ...],
                 schema: str) -> tuple[pd.DataFrame, str]:
    """A CSV file as stripped text columns (header = line 1), its required columns checked."""
    handle, source = open_text(src)
    data = handle.read_bytes() if isinstance(handle, Path) else stream_bytes(handle)
    header = [c.strip() for c in csv_header(data, source)]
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
        table = pd.read_csv(io.BytesIO(data), dtype=str, keep_default_na=False,
                            skipinitialspace=True)
    except pd.errors.ParserError as exc:
        raise InputError(f"{source}: {str(exc).strip()}; check the delimiter (',') and that every row has "
                         "as many fields as the header") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{source}: not UTF-8 text: {exc}") from None
    table.columns = header
    if table.empty:
        raise InputError(f"{source}: the file has a header but no rows")
    table = table.apply(lambda c: c.str.strip())
    lines = row_lines(data)  # the readers skip blank lines: messages name physical lines
    table.attrs["lines"] = (lines if lines is not None and len(lines) == len(table)
                            else np.arange(len(table), dtype=np.int64) + 2)
    return table, source


def _lines(table: pd.DataFrame) -> np.ndarray:
    """The physical file line of every row of a :func:`_small_table` (header = line 1)."""
    lines: np.ndarray = table.attrs["lines"]
    return lines


def _column_numbers(table: pd.DataFrame, col: str, source: str, unit: str,
                    allow_empty: bool = False, positive: bool = False) -> np.ndarray:
    text = table[col]
    values: FloatArray = pd.to_numeric(text.where(text != ""), errors="coerce").to_numpy(dtype=float)
    bad = (np.isnan(values) & (text != "").to_numpy()) | np.isinf(values)
    if not allow_empty:
        bad |= (text == "").to_numpy()
    if positive:
        bad |= values <= 0
    if bad.any():
        rows = np.flatnonzero(bad)
        raise InputError(f"{source}: line {listing(_lines(table)[rows])}: column {col} is not a "
                         f"{'positive ' if positive else ''}number ({text.iloc[rows[0]]!r}); "
                         f"give {col} as a number with a decimal point, in {unit}"
                         + (" (or leave it empty)" if allow_empty else ""))
    return values


def _ids(table: pd.DataFrame, col: str, source: str) -> np.ndarray:
    ids: np.ndarray = table[col].to_numpy(dtype=object)
    empty = table[col].to_numpy() == ""
    if empty.any():
        raise InputError(f"{source}: line {listing(_lines(table)[empty])}: empty {col} id; "
                         f"give every row a {col} id")
    return ids


def read_measurements(src: str | os.PathLike[str] | IO[str]) -> Measurements:
    """Read a CSV of image measurements: columns photo, point, x, y (mm) and optionally sd (mm).

    x, y are in the fiducial (or principal-point) frame of the photo, image x along the flight.
    """
    table, source = _small_table(src, ("photo", "point", "x", "y"),
                                 "the measurement file has columns photo, point, x, y (mm) and "
                                 "optionally sd (mm)")
    photo, point = _ids(table, "photo", source), _ids(table, "point", source)
    xy = np.column_stack([_column_numbers(table, c, source, "mm") for c in ("x", "y")])
    sd = (_column_numbers(table, "sd", source, "mm", allow_empty=True, positive=True)
          if "sd" in table else np.full(len(table), np.nan))
    meas = Measurements(source, photo, point, xy, sd, _lines(table))
    check_measurements(meas)
    return meas


def read_strips(src: str | os.PathLike[str] | IO[str]) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """strips.csv: columns strip, photo; the photos of each strip in flight order (earlier first)."""
    table, source = _small_table(src, ("strip", "photo"), "the strip file has columns strip, "
                                 "photo, one row per photo, in flight order within each strip")
    strip, photo = _ids(table, "strip", source), _ids(table, "photo", source)
    dup = pd.Series(photo).duplicated(keep=False).to_numpy()
    if dup.any():
        raise InputError(f"{source}: line {listing(_lines(table)[dup])}: photo "
                         f"{photo[dup][0]} is listed more than once; a photo belongs to one strip "
                         "and is listed once")
    out = []
    for s in pd.unique(strip):
        rows = np.flatnonzero(strip == s)
        if np.any(np.diff(rows) != 1):
            raise InputError(f"{source}: line {listing(_lines(table)[rows])}: the rows of strip {s} are not "
                             "together; list each strip's photos in one block, in flight order")
        out.append((str(s), tuple(str(p) for p in photo[rows])))
    return tuple(out)


def read_centres(src: str | os.PathLike[str] | IO[str]) -> dict[str, np.ndarray]:
    """centres.csv: columns photo, x, y, z (m): approximate projection centres (e.g. GNSS)."""
    table, source = _small_table(src, ("photo", "x", "y", "z"), "the centre file has columns "
                                 "photo, x, y, z (approximate projection centres, m)")
    photo = _ids(table, "photo", source)
    xyz = np.column_stack([_column_numbers(table, c, source, "m") for c in ("x", "y", "z")])
    dup = pd.Series(photo).duplicated(keep=False).to_numpy()
    if dup.any():
        raise InputError(f"{source}: line {listing(_lines(table)[dup])}: photo "
                         f"{photo[dup][0]} has more than one centre; give one row per photo")
    return {str(p): c for p, c in zip(photo, xyz)}


def read_control_kinds(src: str | os.PathLike[str] | IO[str]) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """control.csv (the file ``postcal adjust --control`` reads): point ids, their kind
    (optional column ``kind``: control | check, default control) and full x, y, z (m) where
    sx, sy, sz are not empty (used to place a chained block)."""
    table, source = _small_table(src, ("point", "x", "y", "z"), "a control file has columns "
                                 "point, x, y, z, optionally sx, sy, sz (m) and kind")
    point = _ids(table, "point", source)
    kind = table["kind"].str.lower().replace("", "control").to_numpy() if "kind" in table else \
        np.full(len(table), "control", dtype=object)
    bad = ~np.isin(kind, ["control", "check"])
    if bad.any():
        raise InputError(f"{source}: line {listing(_lines(table)[bad])}: unknown kind "
                         f"{kind[bad][0]!r}; kind is control or check (empty: control)")
    xyz = np.column_stack([_column_numbers(table, c, source, "m") for c in ("x", "y", "z")])
    full = np.ones(len(table), dtype=bool)
    for c in ("sx", "sy", "sz"):
        if c in table:
            full &= table[c].to_numpy() != ""
    full &= kind == "control"
    return ({str(p): str(k) for p, k in zip(point, kind)},
            {str(p): x for p, x, f in zip(point, xyz, full) if f})
