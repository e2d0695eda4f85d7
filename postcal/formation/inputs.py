"""The inputs of model formation (``postcal form``), free of file access: the image
measurements and their checks, the flight (strips as ordered photo lists, approximate
projection centres), the strips found from the centres, and the settings.

Reading them from files is :mod:`postcal.io.measurements` (CSV) and the readers of
reconstructions (:mod:`postcal.io.sfm` and the modules it names).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..core.block import listing, natural_key
from ..errors import InputError
from .camera import camera_range


@dataclass(frozen=True)
class Measurements:
    """Image measurements: one row per (photo, point)."""

    source: str  # file name for messages
    photo: np.ndarray  # (n,) photo ids (str)
    point: np.ndarray  # (n,) point ids (str)
    xy: np.ndarray  # (n, 2) image coordinates in the fiducial frame, mm
    sd: np.ndarray  # (n,) sd of x and of y, mm; NaN: the camera's sd
    line: np.ndarray  # (n,) line of the file of each row (for messages)
    record: str = "line"  # what ``line`` counts: "line", or the record of a binary file

    def describe(self, rows: np.ndarray) -> str:
        rows = np.asarray(rows)
        return listing(f"{self.record} {self.line[r]} (photo {self.photo[r]}, point "
                       f"{self.point[r]})" for r in rows)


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


def strips_from_positions(centres: dict[str, np.ndarray], source: str,
                          jump: float = 1.6, turn: float = 30.0,
                          times: dict[str, float] | None = None
                          ) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """Strips from the approximate projection centres, the photos in the exposure order: that
    of the capture ``times`` (s) where every photo has one, else the natural order of their ids
    (IMG_9 before IMG_10).

    A new strip starts where the step to the next photo is longer than ``jump`` times the median
    step, or turns by more than ``turn`` degrees from the direction of the strip so far, or
    (with times) where the time to the next photo is longer than ``jump`` times the median
    interval: the turn between two flight lines.  Without times the flight direction of each
    strip is decided later from the images (image x along the flight); with times it is the
    order of the times.
    """
    if times is not None and set(centres) <= set(times):
        when = times
        ids = sorted(centres, key=lambda p: (when[p], natural_key(p), p))
    else:
        ids = sorted(centres, key=lambda p: (natural_key(p), p))
        times = None
    if len(ids) < 3:
        raise InputError(f"{source}: {len(ids)} photos with a position; a strip needs at least 3")
    C = np.array([centres[p] for p in ids])
    step = np.diff(C, axis=0)
    length = np.linalg.norm(step, axis=1)
    med = float(np.median(length))
    if not med > 0:
        raise InputError(f"{source}: the photos have the same position; give approximate "
                         "projection centres, or a strip file")
    pause = np.zeros(len(ids) - 1, dtype=bool)
    if times is not None:
        dt = np.diff([times[p] for p in ids])
        typical = float(np.median(dt))
        pause = dt > jump * typical if typical > 0 else pause
    strips: list[list[int]] = [[0]]
    for i in range(len(ids) - 1):
        cur = strips[-1]
        ok = length[i] <= jump * med and not pause[i]
        if ok and len(cur) >= 2:
            u = C[cur[-1]] - C[cur[0]]
            with np.errstate(invalid="ignore", divide="ignore"):  # a photo at the same place: NaN
                cos = np.float64(step[i] @ u) / (length[i] * np.linalg.norm(u))
            ok = bool(cos > np.cos(np.radians(turn)))
        if ok:
            cur.append(i + 1)
        else:
            strips.append([i + 1])
    short = [s for s in strips if len(s) < 3]
    if short:
        lone = [ids[i] for s in short for i in s]
        raise InputError.with_settings(
            f"{source}: photo {listing(lone)} form strips of fewer than 3 photos when the strips "
            "are found from the positions; give the strips in a file ({strips}: columns strip, "
            "photo in flight order) or leave those photos out")
    return tuple((f"S{k + 1}", tuple(ids[i] for i in s)) for k, s in enumerate(strips))
