"""The datum of the control against the block's own coordinates (docs/method.md section 6.5).

block.csv is in the ground frame already (an earlier adjustment placed its models), so the
control of a point and the block's own coordinates of it (the mean of its model coordinates)
differ by the errors of that adjustment, not by a datum.  A common offset far above the spread
of the differences is another datum, a false offset or swapped axes: an error or a diagnostic
naming the control file and what to check, never a quiet success.
"""

from __future__ import annotations

import numpy as np

from ..core.block import Block
from ..errors import InputError
from ..results.messages import Diagnostic

__all__ = ["OFFSET_EXTENT", "OFFSET_SPREAD", "datum_check"]

# a common offset of the control from the block's own coordinates is reported when above
# OFFSET_SPREAD times the spread of the differences (or the control sd), an error when also
# above OFFSET_EXTENT of the block's horizontal extent (no earlier adjustment leaves that)
OFFSET_SPREAD = 10.0
OFFSET_EXTENT = 0.01


def datum_check(block: Block, ctrl: dict[int, tuple[np.ndarray, np.ndarray]],
                source: str) -> tuple[Diagnostic, ...]:
    """Control against the block's own coordinates of the same points (the mean of their model
    coordinates in the block file, which is in the ground frame already).

    For each axis the differences d = X_ref - X_own of the controlled coordinates: their median
    (the common offset) and spread (1.4826 times the median absolute deviation, at least the
    median control sd).  An offset above :data:`OFFSET_SPREAD` times the spread is returned as
    a diagnostic (``data.control-offset``); above :data:`OFFSET_EXTENT` of the block's extent as
    well, an :class:`~postcal.errors.InputError` (exit status 2) naming ``source``.
    """
    if len(ctrl) < 2:
        return ()
    P = block.point_ids.size
    cnt = np.maximum(np.bincount(block.row_point, minlength=P), 1)
    own = np.column_stack([np.bincount(block.row_point, block.xyz[:, i], P)
                           for i in range(3)]) / cnt[:, None]
    ids = np.fromiter(ctrl, dtype=int, count=len(ctrl))
    ref = np.array([ctrl[p][0] for p in ids])
    sd = np.array([ctrl[p][1] for p in ids])
    d = np.where(np.isfinite(sd), ref - own[ids], np.nan)
    extent = max(float(np.ptp(block.xyz[:, :2], axis=0).max()), 1.0)
    gross: list[str] = []
    far: list[str] = []
    for i, a in enumerate("xyz"):
        di = d[np.isfinite(d[:, i]), i]
        if di.size < 2:
            continue
        off = float(np.median(di))
        spread = max(1.4826 * float(np.median(np.abs(di - off))),
                     float(np.median(sd[np.isfinite(sd[:, i]), i])))
        if abs(off) > OFFSET_SPREAD * spread:
            (gross if abs(off) > OFFSET_EXTENT * extent else far).append(
                f"{a} {off:+.3f} m (spread {spread:.3f} m over {di.size} points)")
    what = ("check that control.csv and the block file are in the same datum, coordinate "
            "system and units, the axis order (x east, y north, z up) and the point ids")
    if gross:
        raise InputError(f"{source}: the control lies far from the block's own coordinates of "
                         f"the same points (median control - block: {'; '.join(gross)}); the "
                         f"block file is in the ground frame already: {what}")
    if far:
        return (Diagnostic("data.control-offset",
                           f"{source}: the control differs from the block's own coordinates of "
                           f"the same points by a common offset ({'; '.join(far)}); {what}"),)
    return ()
