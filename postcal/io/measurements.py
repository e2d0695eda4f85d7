"""Readers of the small input files of model formation (``postcal form``): camera.yaml, the
image measurements, strips.csv, centres.csv and the kinds and full coordinates of control.csv.

The types they return are :mod:`postcal.formation`'s (:mod:`.camera`, :mod:`.inputs`): this
module sits above them, and formation imports no reader.
"""

from __future__ import annotations

import os
from typing import IO

import numpy as np
import pandas as pd

from ..core.block import listing
from ..errors import InputError
from ..formation.camera import InteriorOrientation, camera_from_mapping
from ..formation.inputs import Measurements, check_measurements
from .block import MAX_COORDINATE
from .configfile import read_yaml
from .tables import column_ids, column_numbers, read_small_csv, table_lines


def read_camera(path: str | os.PathLike[str], require_focal: bool = True,
                base: InteriorOrientation | None = None) -> InteriorOrientation:
    """Read camera.yaml: focal_length (mm), principal_point [x0, y0] (mm), radial [k1, k2, k3]
    (mm^-2, mm^-4, mm^-6), sd (mm), pixel_size (mm, COLMAP)."""
    return camera_from_mapping(read_yaml(path), str(path), require_focal, base)










def read_measurements(src: str | os.PathLike[str] | IO[str]) -> Measurements:
    """Read a CSV of image measurements: columns photo, point, x, y (mm) and optionally sd (mm).

    x, y are in the fiducial (or principal-point) frame of the photo, image x along the flight.
    """
    table, source = read_small_csv(src, ("photo", "point", "x", "y"),
                                 "the measurement file has columns photo, point, x, y (mm) and "
                                 "optionally sd (mm)")
    photo, point = column_ids(table, "photo", source), column_ids(table, "point", source)
    xy = np.column_stack([column_numbers(table, c, source, "mm") for c in ("x", "y")])
    sd = (column_numbers(table, "sd", source, "mm", allow_empty=True, positive=True)
          if "sd" in table else np.full(len(table), np.nan))
    meas = Measurements(source, photo, point, xy, sd, table_lines(table))
    check_measurements(meas)
    return meas


def read_strips(src: str | os.PathLike[str] | IO[str]) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """strips.csv: columns strip, photo; the photos of each strip in flight order (earlier first)."""
    table, source = read_small_csv(src, ("strip", "photo"), "the strip file has columns strip, "
                                 "photo, one row per photo, in flight order within each strip")
    strip, photo = column_ids(table, "strip", source), column_ids(table, "photo", source)
    dup = pd.Series(photo).duplicated(keep=False).to_numpy()
    if dup.any():
        raise InputError(f"{source}: line {listing(table_lines(table)[dup])}: photo "
                         f"{photo[dup][0]} is listed more than once; a photo belongs to one strip "
                         "and is listed once")
    out = []
    for s in pd.unique(strip):
        rows = np.flatnonzero(strip == s)
        if np.any(np.diff(rows) != 1):
            raise InputError(f"{source}: line {listing(table_lines(table)[rows])}: the rows of strip {s} are not "
                             "together; list each strip's photos in one block, in flight order")
        out.append((str(s), tuple(str(p) for p in photo[rows])))
    return tuple(out)


def read_centres(src: str | os.PathLike[str] | IO[str]) -> dict[str, np.ndarray]:
    """centres.csv: columns photo, x, y, z (m): approximate projection centres (e.g. GNSS)."""
    table, source = read_small_csv(src, ("photo", "x", "y", "z"), "the centre file has columns "
                                 "photo, x, y, z (approximate projection centres, m)")
    photo = column_ids(table, "photo", source)
    # ground coordinates: within those of a block (a value beyond is no position, and would
    # overflow the placement and the steps between centres)
    xyz = np.column_stack([column_numbers(table, c, source, "m", limits=(-MAX_COORDINATE,
                                                                          MAX_COORDINATE))
                           for c in ("x", "y", "z")])
    dup = pd.Series(photo).duplicated(keep=False).to_numpy()
    if dup.any():
        raise InputError(f"{source}: line {listing(table_lines(table)[dup])}: photo "
                         f"{photo[dup][0]} has more than one centre; give one row per photo")
    return {str(p): c for p, c in zip(photo, xyz)}


def read_control_kinds(src: str | os.PathLike[str] | IO[str]) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """control.csv (the file ``postcal adjust --control`` reads): point ids, their kind
    (optional column ``kind``: control | check, default control) and full x, y, z (m) where
    sx, sy, sz are not empty (used to place a chained block)."""
    table, source = read_small_csv(src, ("point", "x", "y", "z"), "a control file has columns "
                                 "point, x, y, z, optionally sx, sy, sz (m) and kind")
    point = column_ids(table, "point", source)
    kind = table["kind"].str.lower().replace("", "control").to_numpy() if "kind" in table else \
        np.full(len(table), "control", dtype=object)
    bad = ~np.isin(kind, ["control", "check"])
    if bad.any():
        raise InputError(f"{source}: line {listing(table_lines(table)[bad])}: unknown kind "
                         f"{kind[bad][0]!r}; kind is control or check (empty: control)")
    xyz = np.column_stack([column_numbers(table, c, source, "m", limits=(-MAX_COORDINATE,
                                                                          MAX_COORDINATE))
                           for c in ("x", "y", "z")])
    full = np.ones(len(table), dtype=bool)
    for c in ("sx", "sy", "sz"):
        if c in table:
            full &= table[c].to_numpy() != ""
    full &= kind == "control"
    return ({str(p): str(k) for p, k in zip(point, kind)},
            {str(p): x for p, x, f in zip(point, xyz, full) if f})
