"""Model formation from image measurements (``postcal form``): relative orientation, blunder
tests, intersection and placement, written as a block in the block.csv schema.

For every model (two consecutive photos of a strip, left = earlier exposure):

1. Image coordinates reduced to the principal point and freed of radial distortion::

       x = x_m - x0 - dx,  dx = (x_m - x0) (k1 r^2 + k2 r^4 + k3 r^6)   (same for y; r in mm)

   (the distortion is inverted by fixed-point iteration on the undistorted radius).
2. Both images rotated about their principal points by the angle a of the mean parallax
   vector x_L - x_R, so that image x lies along the base (a start value of kappa; the model
   coordinates do not depend on it).
3. Symmetric relative orientation (phi1, kappa1 left; phi2, omega2, kappa2 right) by weighted
   Gauss-Newton on the coplanarity condition (:func:`postcal.simulation.relative_orientation`),
   the misclosure expressed as a y-parallax py = f (n_L - n_R) in mm.  Weight of a y-parallax
   w = 1 / (g^T Sigma g), g the derivative of py by the 4 image coordinates, Sigma their
   variances (sd of the measurement file, else the camera's ``sd``).
4. Residual test (data snooping, one point per model and iteration): normalised residual
   ``w_i = v_i sqrt(w_i) / (sigma sqrt(r_i))`` with the redundancy number
   ``r_i = 1 - w_i a_i^T N^-1 a_i``; sigma = 1 with a priori sd (Baarda), without them one
   sd of unit weight for the whole block, estimated robustly as 1.4826 median |v sqrt(w/r)|
   (a model's own sigma0 has too few degrees of freedom: a blunder inflates it and hides
   itself).  Critical value: the two-sided normal quantile at alpha / n (Bonferroni over the
   n points of the model).  The largest failing point is left out of that model and the
   model re-oriented, until none fails; then a point left out comes back if it passes
   against the final orientation of the others.
5. Intersection (:func:`postcal.simulation.intersect`) with the model base b: the distance of
   the approximate projection centres, or 1 m when the models are chained.
6. Placement: on the approximate projection centres (model x along C_R - C_L, model z the
   ground up made orthogonal to it), or chained along the strip by a similarity on the shared
   projection centre and the common points, strips joined by their common points and the
   whole block moved onto the control (similarity) when it holds three points.

Units: image coordinates and their sd in mm, angles in rad, ground in m.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import pandas as pd
from scipy import stats

from ..adjustment.photo_noise import RECORD
from ..core.block import listing
from ..core.parameters import RO_NAMES, FloatArray
from ..core.rotations import similarity
from ..errors import InputError
from ..io.configfile import read_yaml
from ..io.text import csv_header, natural_key, open_text, row_lines, stream_bytes
from ..settings import key, overlay, rule_of
from . import orientation

log = logging.getLogger("postcal")

MIN_POINTS = 6  # orientation points a model needs: 5 unknowns and one redundancy
GON = np.pi / 200.0




# --- inputs ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """Interior orientation of the (one) camera.

    Radial distortion ``dr = k1 r^3 + k2 r^5 + k3 r^7`` (mm, r in mm) is added to the true image
    radius by the lens; :meth:`correct` removes it.
    """

    source: str  # file name for messages (the file of the radial distortion)
    focal_length: float = key(dataclasses.MISSING, lo=1.0, hi=5000.0, unit="mm")  # camera constant f, mm
    principal_point: tuple[float, float] = (0.0, 0.0)  # x0, y0 in the fiducial frame, mm
    # k1 (mm^-2), k2 (mm^-4), k3 (mm^-6); fewer: the others 0
    radial: tuple[float, float, float] = key((0.0, 0.0, 0.0), pad=True)
    # sd of an image coordinate where the measurements give none, mm
    sd: float | None = key(None, lo=1e-6, hi=1.0, unit="mm")
    pixel_size: float | None = key(None, lo=1e-5, hi=1.0, unit="mm")  # mm per pixel (COLMAP input only)

    def correct(self, xy: np.ndarray) -> np.ndarray:
        """Image coordinates (n, 2) in mm reduced to the principal point, distortion removed."""
        d: FloatArray = np.asarray(xy, dtype=float) - np.asarray(self.principal_point)
        if not any(self.radial):
            return d
        k1, k2, k3 = self.radial

        def scale(v: FloatArray) -> FloatArray:
            r2 = (v * v).sum(axis=1, keepdims=True)
            out: FloatArray = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
            return out

        u: FloatArray = d.copy()
        with np.errstate(all="ignore"):
            for _ in range(10):  # u = d / (1 + k1 r_u^2 + ...): converges fast for |dr/r| << 1
                u = d / scale(u)
            s = scale(u)
            bad = ~(np.isfinite(u).all(axis=1) & (np.abs(s[:, 0] - 1) < 0.5)
                    & (np.abs(u * s - d).max(axis=1) < 1e-6))
        if bad.any():  # a wrong unit or sign, or a lens model postcal does not have
            i = int(np.flatnonzero(bad)[0])
            radius = float(np.hypot(*d[i]))
            raise InputError(f"{self.source}: the radial distortion k1..k3 "
                             f"{', '.join(f'{k:g}' for k in self.radial)} cannot be removed at "
                             f"the image radius {radius:.1f} mm (the correction diverges or changes the radius by "
                             "half or more); give k1, k2, k3 in mm^-2, mm^-4, mm^-6 of the "
                             "radius in mm, or undistort the images first")
        return u

    def summary(self) -> str:
        return (f"camera: f {self.focal_length:.3f} mm, principal point "
                f"({self.principal_point[0]:.4f}, {self.principal_point[1]:.4f}) mm, radial "
                f"k1..k3 {', '.join(f'{k:.3e}' for k in self.radial)}"
                + (f", sd {self.sd * 1000:.2f} um" if self.sd else ""))


def camera_range(name: str) -> tuple[float, float]:
    """The allowed range of a numeric camera key (its settings rule), mm."""
    rule = rule_of(next(f for f in dataclasses.fields(Camera) if f.name == name))
    return (float(rule.lo) if rule.lo is not None else -np.inf,
            float(rule.hi) if rule.hi is not None else np.inf)


def camera_from_mapping(data: Any, source: str, require_focal: bool = True,
                        base: Camera | None = None) -> Camera:
    """A :class:`Camera` from a mapping (camera.yaml; :func:`postcal.settings.overlay`: unknown
    keys are an error, every value type- and range-checked); keys not given are ``base``'s.  A
    focal length of null is not given."""
    if isinstance(data, dict) and data.get("focal_length", 0) is None:
        data = {k: v for k, v in data.items() if k != "focal_length"}
    given = isinstance(data, dict) and "focal_length" in data
    if not given and base is None and require_focal:
        overlay(Camera(source, 1.0), data, source, "camera file", skip=("source",))  # its errors first
        raise InputError(f"{source}: focal_length (mm) is missing; give the calibrated "
                         "camera constant, e.g. 'focal_length: 152.0'")
    start = replace(base, source=source) if base is not None else Camera(source, 1.0)
    camera = overlay(start, data, source, "camera file", skip=("source",))
    if base is not None and not (isinstance(data, dict) and "radial" in data):
        # the file named in messages about the distortion: where the coefficients come from
        camera = replace(camera, source=base.source)
    return camera


def read_camera(path: str | os.PathLike[str], require_focal: bool = True,
                base: Camera | None = None) -> Camera:
    """Read camera.yaml: focal_length (mm), principal_point [x0, y0] (mm), radial [k1, k2, k3]
    (mm^-2, mm^-4, mm^-6), sd (mm), pixel_size (mm, COLMAP)."""
    return camera_from_mapping(read_yaml(path), str(path), require_focal, base)


@dataclass(frozen=True)
class Measurements:
    """Image measurements: one row per (photo, point)."""

    source: str  # file name for messages
    photo: np.ndarray  # (n,) photo ids (str)
    point: np.ndarray  # (n,) point ids (str)
    xy: np.ndarray  # (n, 2) image coordinates in the fiducial frame, mm
    sd: np.ndarray  # (n,) sd of x and of y, mm; NaN: the camera's sd
    line: np.ndarray  # (n,) line of the file of each row (for messages)

    def describe(self, rows: np.ndarray) -> str:
        rows = np.asarray(rows)
        return listing(f"line {self.line[r]} (photo {self.photo[r]}, point {self.point[r]})"
                        for r in rows)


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


def check_measurements(meas: Measurements) -> None:
    """Duplicates, ids that would clash in block.csv, implausible coordinates and sd."""
    key = pd.Series(meas.photo).astype(str) + "\x00" + pd.Series(meas.point).astype(str)
    dup = key.duplicated(keep=False).to_numpy()
    if dup.any():
        rows = np.flatnonzero(dup)
        raise InputError(f"{meas.source}: {meas.describe(rows)}: the same point is measured more "
                         "than once in one photo; keep one measurement per photo and point "
                         "(or average them)")
    clash = np.isin(meas.point, np.unique(meas.photo))
    if clash.any():
        rows = np.flatnonzero(clash)
        raise InputError(f"{meas.source}: {meas.describe(rows)}: a point id is also a photo id; "
                         "block.csv names projection centres by the photo id, so rename the point")
    big = (np.abs(meas.xy) > 1000).any(axis=1)
    if big.any():
        raise InputError(f"{meas.source}: {meas.describe(np.flatnonzero(big))}: image coordinate "
                         "beyond 1000 mm; give x, y in mm (not pixels or micrometres)")
    lo, hi = camera_range("sd")
    odd = np.isfinite(meas.sd) & ((meas.sd < lo) | (meas.sd > hi))
    if odd.any():
        rows = np.flatnonzero(odd)
        raise InputError(f"{meas.source}: {meas.describe(rows)}: sd {meas.sd[rows[0]]:g} mm is "
                         f"outside {lo:g} to {hi:g} mm; give the sd of an image coordinate in mm "
                         "(a few micrometres are 0.002 to 0.01 mm)")


@dataclass(frozen=True)
class Flight:
    """Strips as ordered photo lists, and what is known of the projection centres."""

    source: str  # where the strips come from (file name, or "positions of <file>")
    strips: tuple[tuple[str, tuple[str, ...]], ...]  # (strip id, photos in flight order)
    centres: dict[str, np.ndarray] = field(default_factory=dict)  # photo -> approx. C (3,), m
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)  # ground up in the frame of the centres
    inferred: bool = False  # strips found from the positions (direction from the images)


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


def strips_from_positions(centres: dict[str, np.ndarray], source: str,
                          jump: float = 1.6, turn: float = 30.0) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """Strips from the approximate projection centres, the photos in the natural order of their
    ids (the exposure order: IMG_9 before IMG_10).

    A new strip starts where the step to the next photo is longer than ``jump`` times the median
    step, or turns by more than ``turn`` degrees from the direction of the strip so far.  The
    flight direction of each strip is decided later from the images (image x along the flight).
    """
    ids = sorted(centres, key=lambda p: (natural_key(p), p))
    if len(ids) < 3:
        raise InputError(f"{source}: {len(ids)} photos with a position; a strip needs at least 3")
    C = np.array([centres[p] for p in ids])
    step = np.diff(C, axis=0)
    length = np.linalg.norm(step, axis=1)
    med = float(np.median(length))
    if not med > 0:
        raise InputError(f"{source}: the photos have the same position; give approximate "
                         "projection centres, or a strip file")
    strips: list[list[int]] = [[0]]
    for i in range(len(ids) - 1):
        cur = strips[-1]
        ok = length[i] <= jump * med
        if ok and len(cur) >= 2:
            u = C[cur[-1]] - C[cur[0]]
            cos = float(step[i] @ u) / (length[i] * np.linalg.norm(u))
            ok = cos > np.cos(np.radians(turn))
        if ok:
            cur.append(i + 1)
        else:
            strips.append([i + 1])
    short = [s for s in strips if len(s) < 3]
    if short:
        lone = [ids[i] for s in short for i in s]
        raise InputError(f"{source}: photo {listing(lone)} form strips of fewer than 3 photos "
                         "when the strips are found from the positions; give the strips in a "
                         "file (--strips: columns strip, photo in flight order) or leave those "
                         "photos out")
    return tuple((f"S{k + 1}", tuple(ids[i] for i in s)) for k, s in enumerate(strips))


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


# --- formation ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class FormSettings:
    """Settings of the model formation."""

    y_convention: str = "left"  # model Y from the left ray ("left") or the mean of both ("mean")
    alpha: float = 0.001  # level of the residual test of one model (Bonferroni over its points)
    snooping: bool = True  # test the RO residuals and leave failing points out
    placement: str = "auto"  # "centres", "chain" or "auto" (centres when every photo has one)
    max_sigma0: float = 3.0  # a model whose RO sigma0 exceeds this (a priori sd) is flagged


@dataclass(frozen=True)
class FormResult:
    """The formed block and what the relative orientations gave.

    ``models`` (models.csv): strip, model, left, right, status, points (orientation points
    used), rejected (left out by the residual test), redundancy (points - 5), sigma0 (RO sigma0:
    a priori sd known: dimensionless, near 1; else the sd of unit weight in mm), phi1 .. kappa2
    (rad), image_rotation (gon, the rotation of both images that put x along the base) and
    base (m).  ``residuals``: model, point, left, right, py (y-parallax residual, um),
    normalised, redundancy (number r_i; 1 + w a^T N^-1 a for a point left out), mdb (minimal
    detectable blunder of the y-parallax, um) and rejected.
    """

    block: pd.DataFrame  # block.csv: strip, model, point, kind, x, y, z (m)
    models: pd.DataFrame  # one row per model (formed or not), see above
    residuals: pd.DataFrame  # one row per orientation point of every oriented model
    sigma0: float | None  # pooled RO sigma0 of the formed models
    a_priori: bool  # the image sd were known (sigma0 dimensionless, tests with sigma = 1)
    placement: str  # "centres" or "chain"
    alpha: float  # level of the residual test per model
    warnings: tuple[str, ...] = ()

    @property
    def n_formed(self) -> int:
        return int((self.models["status"] != "failed").sum())

    @property
    def rejected(self) -> pd.DataFrame:
        """The orientation points left out by the residual test."""
        rejected: pd.DataFrame = self.residuals[self.residuals["rejected"]]
        return rejected

    def to_dict(self) -> dict[str, Any]:
        def plain(v: Any) -> Any:
            if isinstance(v, (np.integer,)):
                return int(v)
            if isinstance(v, (np.floating, float)):
                return None if not np.isfinite(v) else float(v)
            if isinstance(v, np.bool_):
                return bool(v)
            return v

        return {
            "models_formed": self.n_formed, "models": len(self.models),
            "ro_sigma0": self.sigma0, "ro_sigma0_unit": "1" if self.a_priori else "mm",
            "placement": self.placement, "alpha": self.alpha,
            "per_model": [{k: plain(v) for k, v in r.items()}
                          for r in self.models.to_dict(orient="records")],
            "rejected": [{k: plain(v) for k, v in r.items()}
                         for r in self.rejected.drop(columns="rejected").to_dict(orient="records")],
            "warnings": list(self.warnings),
        }

    def summary(self) -> str:
        m = self.models
        ok = m[m["status"] != "failed"]
        unit = "" if self.a_priori else " mm"
        lines = [f"formed {self.n_formed} of {len(m)} models in "
                 f"{self.block['strip'].nunique()} strips ({self.placement}), "
                 f"{len(self.block)} rows"]
        if self.sigma0 is not None:
            lines.append(f"RO sigma0 {self.sigma0:.3f}{unit} (pooled; per model "
                         f"{ok['sigma0'].min():.3f} to {ok['sigma0'].max():.3f}{unit}), "
                         f"redundancy {int(ok['redundancy'].sum())}")
        n_rej = len(self.rejected)
        lines.append(f"residual test (alpha {self.alpha} per model): {n_rej} point"
                     f"{'' if n_rej == 1 else 's'} left out")
        for r in self.rejected.head(10).itertuples():
            lines.append(f"  model {r.model} point {r.point}: py {r.py:.1f} um, "
                         f"normalised {r.normalised:.1f}")
        if n_rej > 10:
            lines.append(f"  and {n_rej - 10} more")
        for r in m[m["status"] != "ok"].itertuples():
            lines.append(f"  model {r.model} ({r.left}-{r.right}): {r.status}: {r.note}")
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _model_pairs(meas: Measurements, flight: Flight) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Models (strip, model, left, right) and their orientation points (model index, point,
    left row, right row of the measurements)."""
    rows = []
    for sid, photos in flight.strips:
        for k in range(len(photos) - 1):
            rows.append((sid, f"{sid}M{k + 1:03d}", photos[k], photos[k + 1]))
    models = pd.DataFrame(rows, columns=["strip", "model", "left", "right"])
    m = pd.DataFrame({"photo": meas.photo.astype(str), "point": meas.point.astype(str),
                      "row": np.arange(meas.photo.size)})
    mm = models.reset_index().rename(columns={"index": "k"})
    a = mm.merge(m, left_on="left", right_on="photo")
    ab = a.merge(m, left_on=["right", "point"], right_on=["photo", "point"], suffixes=("_l", "_r"))
    ab = ab.sort_values(["k", "row_l"], kind="stable")
    pts = pd.DataFrame({"k": ab["k"].to_numpy(), "point": ab["point"].to_numpy(dtype=object),
                        "row_l": ab["row_l"].to_numpy(), "row_r": ab["row_r"].to_numpy()})
    return models, pts


def _check_photos(meas: Measurements, flight: Flight) -> None:
    listed = [p for _, ph in flight.strips for p in ph]
    seen = set(meas.photo.astype(str))
    missing = [p for p in listed if p not in seen]
    if missing:
        raise InputError(f"{flight.source}: photo {listing(missing)} has no measurement in "
                         f"{meas.source}; check the photo ids (they must be the same in both "
                         "files) or leave the photo out of the strips")
    unlisted = sorted(seen - set(listed), key=lambda p: (natural_key(p), p))
    if unlisted:
        log.warning("%s: photo %s is in no strip and is not used", meas.source, listing(unlisted))


def _rotation(xl: np.ndarray, xr: np.ndarray, k: np.ndarray, M: int) -> np.ndarray:
    """Angle (M,) of the mean parallax vector x_L - x_R of every model, rad."""
    d = xl - xr
    sx = np.bincount(k, d[:, 0], M)
    sy = np.bincount(k, d[:, 1], M)
    return np.arctan2(sy, sx)


def _rotate(xy: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Image coordinates expressed in axes rotated by a (rad) counter-clockwise."""
    c, s = np.cos(a), np.sin(a)
    return np.column_stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]])


def _orient_strips(meas: Measurements, flight: Flight, camera: Camera) -> Flight:
    """Inferred strips: reverse a strip whose images say it was flown the other way (image x
    along the flight: the common points lie at +x in the earlier photo)."""
    if not flight.inferred:
        return flight
    models, pts = _model_pairs(meas, flight)
    xy = camera.correct(meas.xy)
    a = _rotation(xy[pts["row_l"]], xy[pts["row_r"]], pts["k"].to_numpy(), len(models))
    forward = np.cos(a)
    out = []
    for sid, photos in flight.strips:
        sel = (models["strip"] == sid).to_numpy()
        out.append((sid, photos if forward[sel].sum() >= 0 else photos[::-1]))
    return Flight(flight.source, tuple(out), flight.centres, flight.up, True)


@dataclass(frozen=True)
class _RO:
    theta: np.ndarray  # (M, 5) rad
    ok: np.ndarray  # (M,) bool: oriented
    note: list[Any]  # (M,) why not
    v: np.ndarray  # (n,) residual y-parallax, mm
    weight: np.ndarray  # (n,) 1/mm^2
    redundancy: np.ndarray  # (n,) redundancy numbers
    normalised: np.ndarray  # (n,)
    sigma0: np.ndarray  # (M,)
    critical: np.ndarray  # (M,)
    sigma: float  # sd of unit weight of the tests: 1 (a priori sd) or estimated block-wide


def _py_variance(theta: np.ndarray, k: np.ndarray, xl: np.ndarray, xr: np.ndarray, f: float,
                 var: np.ndarray) -> np.ndarray:
    """Variance (n,) of the y-parallax from the variances var (n, 2) of the left and right image
    coordinates (x and y alike): sum_j (d py / d c_j)^2 var_j by central differences."""
    h = 1e-4
    out = np.zeros(k.size)
    for side in (0, 1):
        for j in (0, 1):
            e = np.zeros(2)
            e[j] = h
            if side == 0:
                g = (orientation.coplanarity(theta, k, xl + e, xr, f)
                     - orientation.coplanarity(theta, k, xl - e, xr, f)) / (2 * h)
            else:
                g = (orientation.coplanarity(theta, k, xl, xr + e, f)
                     - orientation.coplanarity(theta, k, xl, xr - e, f)) / (2 * h)
            out += g * g * var[:, side]
    return out


def _orient(k: np.ndarray, xl: np.ndarray, xr: np.ndarray, f: float, M: int, var: np.ndarray,
            active: np.ndarray, ok: np.ndarray, a_priori: bool, alpha: float) -> _RO:
    """Weighted RO of the models ``ok`` with their ``active`` points, and the residual tests."""
    n = k.size
    note = ["" for _ in range(M)]
    theta = np.zeros((M, 5))
    use = active & ok[k]
    count = np.bincount(k[use], minlength=M)
    for m in np.flatnonzero(ok & (count < MIN_POINTS)):
        note[m] = f"{count[m]} orientation points, at least {MIN_POINTS} needed"
    ok = ok & (count >= MIN_POINTS)
    use = active & ok[k]

    def solve(sel_models: np.ndarray) -> None:
        sel = use & np.isin(k, sel_models)
        here, kk = np.unique(k[sel], return_inverse=True)  # the models solved, numbered 0..
        # weights at the unweighted solution (they hardly depend on the angles)
        t0 = orientation.relative_orientation(kk, xl[sel], xr[sel], f, here.size)
        w = 1.0 / _py_variance(t0, kk, xl[sel], xr[sel], f, var[sel])
        theta[here] = orientation.relative_orientation(kk, xl[sel], xr[sel], f, here.size, weight=w)

    models = np.flatnonzero(ok)
    try:
        with np.errstate(all="ignore"):
            solve(models)
    except np.linalg.LinAlgError:  # find the singular ones
        for m in models:
            try:
                with np.errstate(all="ignore"):
                    solve(np.array([m]))
            except np.linalg.LinAlgError:
                ok[m] = False
                note[m] = "the relative orientation is singular (points on a line?)"
        use = active & ok[k]
    infinite = ok & ~np.isfinite(theta).all(axis=1)
    for m in np.flatnonzero(infinite):
        note[m] = "the relative orientation has no finite solution (check the image coordinates)"
    ok &= ~infinite
    use = active & ok[k]
    th = np.where(np.isfinite(theta), theta, 0.0)
    v = np.full(n, np.nan)
    w = np.full(n, np.nan)
    red = np.full(n, np.nan)
    norm = np.full(n, np.nan)
    s0 = np.full(M, np.nan)
    crit = np.full(M, np.nan)
    sigma = 1.0 if a_priori else np.nan
    inmodel = ok[k]
    if use.any():
        # residuals of every point of an oriented model; a point left out is tested against
        # the orientation of the others: r_i = 1 + w_i a_i^T N^-1 a_i
        kk = k[inmodel]
        F = orientation.coplanarity(th, kk, xl[inmodel], xr[inmodel], f)
        A = orientation.coplanarity_jacobian(th, kk, xl[inmodel], xr[inmodel], f)
        ww = 1.0 / _py_variance(th, kk, xl[inmodel], xr[inmodel], f, var[inmodel])
        act = active[inmodel]
        wa = np.where(act, ww, 0.0)
        N = np.zeros((M, 5, 5))
        np.add.at(N, kk, wa[:, None, None] * A[:, :, None] * A[:, None, :])
        g = np.zeros((M, 5))
        np.add.at(g, kk, (wa * F)[:, None] * A)
        N[~ok] = np.eye(5)
        Ninv = np.linalg.inv(N)
        step = np.einsum("mij,mj->mi", Ninv, g)
        unconverged = ok & (np.abs(step).max(axis=1) > 1e-8)
        for m in np.flatnonzero(unconverged):
            note[m] = "the relative orientation did not converge"
        aNa = ww * np.einsum("ni,nij,nj->n", A, Ninv[kk], A)
        rr = np.where(act, np.clip(1.0 - aNa, 0.0, 1.0), 1.0 + aNa)
        vpv = np.bincount(kk, wa * F * F, M)
        cnt = np.bincount(kk[act], minlength=M)
        dof = cnt - 5
        s0 = np.where(dof > 0, np.sqrt(vpv / np.maximum(dof, 1)), np.nan)
        unit = np.where(rr > 1e-10, F * np.sqrt(ww) / np.sqrt(np.maximum(rr, 1e-300)), 0.0)
        if a_priori:
            sigma = 1.0
        else:  # one sd of unit weight for the block, robust: 1.4826 median |v sqrt(w / r)|
            good = act & (rr > 1e-3)
            sigma = 1.4826 * float(np.median(np.abs(unit[good]))) if good.any() else np.nan
        nm = unit / sigma
        q = 1 - alpha / (2 * np.maximum(cnt, 1))
        crit = np.where(ok, stats.norm.ppf(q), np.nan)
        v[inmodel], w[inmodel], red[inmodel], norm[inmodel] = F, ww, rr, nm
        ok = ok & ~unconverged
    return _RO(np.where(ok[:, None], th, np.nan), ok, note, v, w, red, norm, s0, crit,
               sigma)


def form_block(meas: Measurements, camera: Camera, flight: Flight,
               settings: FormSettings = FormSettings(),
               control: tuple[dict[str, str], dict[str, np.ndarray]] | None = None) -> FormResult:
    """Relative orientation, residual tests, intersection and placement of every model.

    Parameters
    ----------
    meas : image measurements (mm, fiducial frame).
    camera : the interior orientation (f, principal point, radial distortion, default sd).
    flight : the strips (ordered photo lists) and the approximate projection centres, if any.
    settings : Y convention, test level alpha, placement.
    control : ``read_control_kinds`` of control.csv: the kinds (control | check) written to
        block.csv, and the full control used to place a chained block.

    Returns
    -------
    FormResult
        ``block`` in the block.csv schema (strip, model, point, kind, x, y, z in m; two pc rows
        per model), per-model RO statistics and per-point residuals.

    Raises
    ------
    InputError
        Photos of the strips without measurements, missing sd, no model that can be formed.
    """
    if settings.y_convention not in ("left", "mean"):
        raise InputError(f"y_convention must be 'left' or 'mean', not {settings.y_convention!r}")
    if not 0 < settings.alpha < 1:
        raise InputError(f"alpha must lie between 0 and 1, not {settings.alpha}")
    short = [sid for sid, photos in flight.strips if len(photos) < 3]
    if short:
        raise InputError(f"{flight.source}: strip {listing(short)} has fewer than 3 photos; a "
                         "strip needs two models (three photos) for block.csv: leave it out or "
                         "join it to its neighbour")
    _check_photos(meas, flight)
    flight = _orient_strips(meas, flight, camera)
    f = camera.focal_length
    models, pts = _model_pairs(meas, flight)
    M = len(models)
    k = pts["k"].to_numpy()
    rl, rr_ = pts["row_l"].to_numpy(), pts["row_r"].to_numpy()
    xy = camera.correct(meas.xy)
    sd = np.where(np.isnan(meas.sd), camera.sd if camera.sd else np.nan, meas.sd)
    known = np.isfinite(sd)
    if known.any() and not known.all():
        rows = np.flatnonzero(~known)
        raise InputError(f"{meas.source}: {meas.describe(rows)}: no sd, while other measurements "
                         "have one; give sd in every row or a default 'sd' (mm) in the camera file")
    a_priori = bool(known.all())
    sd = np.where(known, sd, 1.0)  # unknown: unit weights, sigma0 in mm
    a = _rotation(xy[rl], xy[rr_], k, M) if k.size else np.zeros(M)
    xl, xr = _rotate(xy[rl], a[k]), _rotate(xy[rr_], a[k])
    var = np.column_stack([sd[rl] ** 2, sd[rr_] ** 2])
    active = np.ones(k.size, dtype=bool)
    ok = np.ones(M, dtype=bool)
    failed: dict[int, str] = {}
    readmitted = 0
    while True:
        ro = _orient(k, xl, xr, f, M, var, active, ok.copy(), a_priori, settings.alpha)
        if not settings.snooping:
            break
        score = np.where(active & ro.ok[k], np.abs(ro.normalised) - ro.critical[k], -np.inf)
        score = np.nan_to_num(score, nan=-np.inf)
        worst = pd.Series(score).groupby(k).idxmax().to_numpy() if k.size else np.zeros(0, int)
        worst = worst[score[worst] > 0]
        if worst.size == 0:
            # a point left out early (its residual raised by a blunder found later) comes back
            # if it passes the test against the final orientation of the others
            back = ~active & ro.ok[k] & (np.abs(ro.normalised) < ro.critical[k])
            if not back.any() or readmitted >= 3:
                break
            active[back] = True
            readmitted += 1
            continue
        left = np.bincount(k[active], minlength=M)
        for i in worst:
            m = k[i]
            if left[m] - 1 < MIN_POINTS:  # the blunder cannot be left out: the model fails
                ok[m] = False
                failed[m] = (f"point {pts['point'].iloc[i]} fails the residual test "
                             f"(normalised {ro.normalised[i]:.1f}) and the model has too few "
                             "points to leave it out")
            else:
                active[i] = False
        log.info("RO residual test: %d points left out", int((~active).sum()))
    notes = [failed.get(m, ro.note[m]) for m in range(M)]
    status = np.where(ro.ok, "ok", "failed").astype(object)
    high = ro.ok & a_priori & (ro.sigma0 > settings.max_sigma0)
    for m in np.flatnonzero(high):
        status[m] = "high sigma0"
        notes[m] = f"RO sigma0 {ro.sigma0[m]:.2f} above {settings.max_sigma0}: check the measurements"
    used = active & ro.ok[k]
    count = np.bincount(k[used], minlength=M)
    n_rej = np.bincount(k[~active], minlength=M)
    theta = ro.theta
    # kappa of both images back in the measured frame is the rotation a plus the RO's kappa
    table_models = models.assign(
        status=status, points=count, rejected=n_rej, redundancy=np.where(ro.ok, count - 5, 0),
        sigma0=np.where(ro.ok, ro.sigma0, np.nan),
        **{n: theta[:, i] for i, n in enumerate(RO_NAMES)},
        image_rotation=a / GON, note=notes)
    if not ro.ok.any():
        raise InputError(f"{meas.source}: no model could be formed: "
                         + "; ".join(f"{models['model'][m]}: {notes[m]}" for m in range(min(M, 5)))
                         + "; check the photo ids, the strips and the camera")
    residuals = pd.DataFrame({
        "model": models["model"].to_numpy()[k], "point": pts["point"].to_numpy(),
        "left": models["left"].to_numpy()[k], "right": models["right"].to_numpy()[k],
        "py": ro.v * 1000.0, "normalised": ro.normalised, "redundancy": ro.redundancy,
        "mdb": _mdb(ro, k, active), "rejected": ~active})
    residuals = residuals[ro.ok[k]].reset_index(drop=True)
    pooled_dof = int((count - 5)[ro.ok].sum())
    vpv = np.nansum(np.where(used, ro.weight * ro.v ** 2, 0.0))
    sigma0 = float(np.sqrt(vpv / pooled_dof)) if pooled_dof > 0 else None
    block, placement, warns = _place(models, pts, used, ro, xl, xr, f, flight, settings,
                                     control or ({}, {}), table_models)
    table_models = table_models.assign(base=_bases(models, flight, placement))
    # the record of one measurement per photo and point: the models that share a photo share
    # its measurements (postcal.adjustment.photo_noise); the sd of an image coordinate of each model, mm
    # (empty where the measurements give none)
    row_sd = 0.5 * (sd[rl] + sd[rr_]) if a_priori else np.full(k.size, np.nan)
    model_sd = pd.Series(np.where(used, row_sd, np.nan)).groupby(k).median()
    by_id = dict(zip(models["model"].to_numpy()[model_sd.index.to_numpy()], model_sd.to_numpy()))
    block = block.assign(**{RECORD: block["model"].map(by_id).to_numpy(dtype=float)})
    return FormResult(block, table_models, residuals, sigma0, a_priori, placement,
                      settings.alpha, tuple(warns))


def _mdb(ro: _RO, k: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Minimal detectable blunder of every y-parallax in um (Baarda): (k + z_0.8) sigma_py /
    sqrt(r), k the model's critical value, sigma_py = sigma0_ref / sqrt(w); NaN when left out
    or without redundancy."""
    r = np.where(active & (ro.redundancy > 1e-6), ro.redundancy, np.nan)
    delta = ro.critical[k] + stats.norm.ppf(0.8)
    mdb: FloatArray = 1000.0 * delta * ro.sigma / np.sqrt(ro.weight * r)
    return mdb


def _bases(models: pd.DataFrame, flight: Flight, placement: str) -> np.ndarray:
    if placement != "centres":
        return np.ones(len(models))
    return np.array([np.linalg.norm(flight.centres[r] - flight.centres[le])
                     for le, r in zip(models["left"], models["right"])])


def _segments(models: pd.DataFrame, ok: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Strip id of every formed model: a failed model splits its strip into parts (S1, S1.2, ...);
    a part of one model cannot be ordered in block.csv and is left out (empty id)."""
    out = np.full(len(models), "", dtype=object)
    warns = []
    for sid, grp in models.groupby("strip", sort=False):
        idx = grp.index.to_numpy()
        parts, cur = [], []
        for i in idx:
            if ok[i]:
                cur.append(i)
            elif cur:
                parts.append(cur)
                cur = []
        if cur:
            parts.append(cur)
        for j, p in enumerate(parts):
            if len(p) < 2:
                warns.append(f"model {models['model'][p[0]]} is left out: the failed models "
                             "around it leave it alone in its part of the strip")
                continue
            out[p] = sid if j == 0 else f"{sid}.{j + 1}"
        if len(parts) > 1:
            warns.append(f"strip {sid} is split into {len(parts)} parts at failed models")
    return out, warns


def _place(models: pd.DataFrame, pts: pd.DataFrame, used: np.ndarray, ro: _RO, xl: np.ndarray,
           xr: np.ndarray, f: float, flight: Flight, settings: FormSettings,
           control: tuple[dict[str, str], dict[str, np.ndarray]],
           table_models: pd.DataFrame) -> tuple[pd.DataFrame, str, list[str]]:
    kinds, ctrl_xyz = control
    photos = set(models["left"]) | set(models["right"])
    placement = settings.placement
    if placement == "auto":
        placement = "centres" if photos <= set(flight.centres) else "chain"
    if placement == "centres" and not photos <= set(flight.centres):
        missing = sorted(photos - set(flight.centres))
        raise InputError(f"{flight.source}: photo {listing(missing)} has no approximate "
                         "projection centre; give every photo a centre or place by chaining")
    strip_of, warns = _segments(models, ro.ok)
    keep = strip_of != ""
    table_models.loc[ro.ok & ~keep, "status"] = "left out"
    table_models.loc[ro.ok & ~keep, "note"] = "alone in its part of the strip"
    if keep.sum() < 2:
        raise InputError("fewer than two models could be formed in a row of one strip: nothing "
                         "to write; see the per-model notes (postcal form -v)")
    k = pts["k"].to_numpy()
    b = _bases(models, flight, placement)
    sel = used & keep[k]
    q = orientation.intersect(np.nan_to_num(ro.theta), k[sel], xl[sel], xr[sel], f, b[k[sel]],
                           settings.y_convention)
    kk, pid = k[sel], pts["point"].to_numpy()[sel]
    # model coordinates incl. the projection centres (0, 0, 0) and (b, 0, 0)
    mods = np.flatnonzero(keep)
    pc_q = np.zeros((2 * mods.size, 3))
    pc_q[1::2, 0] = b[mods]
    pc_k = np.repeat(mods, 2)
    pc_id = np.column_stack([models["left"].to_numpy()[mods],
                             models["right"].to_numpy()[mods]]).ravel()
    all_k = np.concatenate([pc_k, kk])
    all_q = np.vstack([pc_q, q])
    all_id = np.concatenate([pc_id, pid]).astype(object)
    all_kind = np.concatenate([np.full(pc_k.size, "pc", dtype=object),
                               np.array([kinds.get(str(p), "tie") for p in pid], dtype=object)])
    order = np.lexsort((np.concatenate([np.zeros(pc_k.size), np.ones(kk.size)]), all_k))
    all_k, all_q, all_id, all_kind = all_k[order], all_q[order], all_id[order], all_kind[order]
    if placement == "centres":
        X = _on_centres(models, all_k, all_q, flight)
    else:
        X, w = _chained(models, mods, strip_of, all_k, all_q, all_id, ctrl_xyz)
        warns += w
    block = pd.DataFrame({"strip": strip_of[all_k], "model": models["model"].to_numpy()[all_k],
                          "point": all_id, "kind": all_kind,
                          "x": X[:, 0], "y": X[:, 1], "z": X[:, 2]})
    unused = sorted(set(kinds) - set(pid))
    if unused:
        warns.append(f"control point {listing(unused)} is in no formed model")
    return block, placement, warns


def _on_centres(models: pd.DataFrame, k: np.ndarray, q: np.ndarray, flight: Flight) -> np.ndarray:
    """Ground coordinates: X = C_L + R_m q, R_m = [e_x e_y e_z], e_x along C_R - C_L, e_z the
    ground up made orthogonal to e_x, e_y = e_z x e_x (the model frame of docs/method.md)."""
    CL = np.array([flight.centres[p] for p in models["left"]])
    CR = np.array([flight.centres[p] for p in models["right"]])
    ex = CR - CL
    ex /= np.linalg.norm(ex, axis=1, keepdims=True)
    up = np.asarray(flight.up, dtype=float)
    ez = up - (ex @ up)[:, None] * ex
    ez /= np.linalg.norm(ez, axis=1, keepdims=True)
    ey = np.cross(ez, ex)
    R = np.stack([ex, ey, ez], axis=2)  # columns
    X: FloatArray = CL[k] + np.einsum("nij,nj->ni", R[k], q)
    return X


def _chained(models: pd.DataFrame, mods: np.ndarray, strip_of: np.ndarray, k: np.ndarray,
             q: np.ndarray, ids: np.ndarray, ctrl_xyz: dict[str, np.ndarray]
             ) -> tuple[np.ndarray, list[str]]:
    """Chain the models of each strip part by similarities on their common points (the shared
    projection centre and the points seen in three photos), join the strips by their common
    points, move the whole onto the full control if it holds three points."""
    warns = []
    X = q.copy()
    done = np.zeros(k.size, dtype=bool)
    start = np.searchsorted(k, np.arange(len(models) + 1))  # the rows are sorted by model
    for sid in pd.unique(strip_of[mods]):
        part = [m for m in mods if strip_of[m] == sid]
        for prev, m in zip(part[:-1], part[1:]):
            a, bm = np.arange(start[prev], start[prev + 1]), np.arange(start[m], start[m + 1])
            common, ia, ib = np.intersect1d(ids[a], ids[bm], return_indices=True)
            if common.size < 3:
                warns.append(f"models {models['model'][prev]} and {models['model'][m]} share "
                             f"{common.size} points; chained on fewer than 3: the placement is "
                             "poor")
                if common.size == 0:
                    continue
            if common.size >= 3:
                s, Rm, ms, md = similarity(X[bm[ib]], X[a[ia]])
                X[bm] = md + s * (X[bm] - ms) @ Rm.T
            else:
                X[bm] += X[a[ia]].mean(0) - X[bm[ib]].mean(0)
        rows = np.concatenate([np.arange(start[m], start[m + 1]) for m in part])
        if done.any():  # join onto what is placed: by the points they share
            placed = pd.DataFrame({"id": ids[done], "x": X[done, 0], "y": X[done, 1],
                                   "z": X[done, 2]}).groupby("id").mean()
            here = pd.DataFrame({"id": ids[rows], "x": X[rows, 0], "y": X[rows, 1],
                                 "z": X[rows, 2]}).groupby("id").mean()
            common = here.index.intersection(placed.index)
            if common.size >= 3:
                s, Rm, ms, md = similarity(here.loc[common].to_numpy(),
                                           placed.loc[common].to_numpy())
                X[rows] = md + s * (X[rows] - ms) @ Rm.T
            else:
                warns.append(f"strip {sid} shares fewer than 3 points with the strips before it: "
                             "left in its own frame")
        done[rows] = True
    if ctrl_xyz:
        here = pd.DataFrame({"id": ids, "x": X[:, 0], "y": X[:, 1], "z": X[:, 2]}).groupby("id").mean()
        controlled = [p for p in here.index if p in ctrl_xyz]
        if len(controlled) >= 3:
            s, Rm, ms, md = similarity(here.loc[controlled].to_numpy(),
                                       np.array([ctrl_xyz[p] for p in controlled]))
            X = md + s * (X - ms) @ Rm.T
        else:
            warns.append("fewer than 3 full control points in the block: the chained block is "
                         "left in the frame of its first model")
    return X, warns
