"""The datum of the control against the block's own coordinates (docs/method.md section 6.5).

block.csv is in the ground frame already (an earlier adjustment placed its models), so the
control of a point and the block's own coordinates of it (the mean of its model coordinates)
differ by the errors of that adjustment, not by a datum.  They are compared twice:

* per axis, the median difference (a common offset) against the spread of the differences;
* in plan, by a fitted 2-D similarity from the block's coordinates to the control
  (:func:`fit_similarity`: scale, rotation and the residuals left, robust to a few bad
  points) and the same with one axis reversed: a scale or rotation far from 1 and 0, or
  residuals far above those of an adjustment, are another datum, wrong units or mirrored axes
  (x and y swapped), even where the median offset stays small (a swap about the origin of a
  block in local coordinates).

Either is an error or a warning naming the control file and what to check, never a quiet
success.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..core.block import Block
from ..errors import DataWarning, InputError

__all__ = ["OFFSET_EXTENT", "OFFSET_SPREAD", "ROTATION_ERROR", "ROTATION_WARNING", "SCALE_ERROR",
           "SCALE_WARNING", "Similarity", "datum_check", "fit_similarity", "similarity_check"]

# a common offset of the control from the block's own coordinates is reported when above
# OFFSET_SPREAD times the spread of the differences (or the control sd), an error when also
# above OFFSET_EXTENT of the block's horizontal extent (no earlier adjustment leaves that)
OFFSET_SPREAD = 10.0
OFFSET_EXTENT = 0.01
# the similarity from the block to the control: an adjustment leaves its scale within 1e-4 and
# its rotation within 1e-4 rad; beyond the warning limits it is said, beyond the error limits
# it is another datum or unit (a foot is 0.3048 m)
SCALE_WARNING, SCALE_ERROR = 1e-3, 0.02
ROTATION_WARNING, ROTATION_ERROR = 1e-3, 0.02  # rad (0.064 and 1.27 gon)
TRIM = 3.0  # points with a residual above TRIM times the median residual: left out of the fit
WHAT = ("check that control.csv and the block file are in the same datum, coordinate system and "
        "units, the axis order (x east, y north, z up) and the point ids")


@dataclass(frozen=True)
class Similarity:
    """A 2-D similarity X_ref = shift + scale R(rotation) (X_own - centre), fitted.

    ``mirrored``: with the block's y reversed first (an improper similarity: what x and y
    swapped, or one axis reversed, give).  ``residual``: the median length of the residual
    vectors of the points kept (m); ``kept``: how many were kept of ``points``.
    """

    scale: float
    rotation: float  # rad, counter-clockwise
    shift: tuple[float, float]  # m: the control's centre of the points kept
    residual: float  # m
    kept: int
    points: int
    mirrored: bool = False


def fit_similarity(own: np.ndarray, ref: np.ndarray, mirrored: bool = False,
                   rounds: int = 2) -> Similarity:
    """The least-squares 2-D similarity from ``own`` to ``ref`` (n x 2, m, n >= 2), refitted
    ``rounds`` times without the points whose residual is above :data:`TRIM` times the
    median (a few wrong points do not make another datum).

    In complex numbers, with a = own - mean(own) and b = ref - mean(ref) over the points
    kept: z = sum(conj(a) b) / sum(|a|^2), scale |z|, rotation arg z, residuals b - z a; for
    ``mirrored`` a is conjugated first (y reversed).
    """
    a_all = own[:, 0] + 1j * (-own[:, 1] if mirrored else own[:, 1])
    b_all = ref[:, 0] + 1j * ref[:, 1]
    keep = np.ones(a_all.size, dtype=bool)
    for _ in range(rounds + 1):
        ca, cb = a_all[keep].mean(), b_all[keep].mean()
        a, b = a_all - ca, b_all - cb
        denom = float(np.sum(np.abs(a[keep]) ** 2))
        z = complex(np.sum(np.conj(a[keep]) * b[keep]) / denom) if denom > 0 else 0j
        r = np.abs(b - z * a)
        median = float(np.median(r[keep]))
        new = r <= max(TRIM * median, 1e-12 * (1.0 + float(np.abs(b_all).max())))
        if new.sum() < 2 or np.array_equal(new, keep):
            break
        keep = new
    return Similarity(abs(z), float(np.angle(z)) if z else 0.0, (float(cb.real), float(cb.imag)),
                      float(np.median(r[keep])), int(keep.sum()), int(a_all.size), mirrored)


def _own_coordinates(block: Block) -> np.ndarray:
    """(P, 3) the mean of each point's model coordinates in the block file."""
    P = block.point_ids.size
    cnt = np.maximum(np.bincount(block.row_point, minlength=P), 1)
    own: np.ndarray = np.column_stack([np.bincount(block.row_point, block.xyz[:, i], P)
                                       for i in range(3)]) / cnt[:, None]
    return own


def datum_check(block: Block, ctrl: dict[int, tuple[np.ndarray, np.ndarray]], source: str) -> None:
    """Control against the block's own coordinates of the same points (the mean of their model
    coordinates in the block file, which is in the ground frame already).

    For each axis the differences d = X_ref - X_own of the controlled coordinates: their median
    (the common offset) and spread (1.4826 times the median absolute deviation, at least the
    median control sd).  An offset above :data:`OFFSET_SPREAD` times the spread is a
    :class:`~postcal.errors.DataWarning`; above :data:`OFFSET_EXTENT` of the block's extent as
    well, an :class:`~postcal.errors.InputError` (exit status 2) naming ``source``.  Then the
    similarity in plan (:func:`similarity_check`).
    """
    if len(ctrl) < 2:
        return
    own_all = _own_coordinates(block)
    ids = np.fromiter(ctrl, dtype=int, count=len(ctrl))
    ref = np.array([ctrl[p][0] for p in ids])
    sd = np.array([ctrl[p][1] for p in ids])
    own = own_all[ids]
    d = np.where(np.isfinite(sd), ref - own, np.nan)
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
    if gross:
        raise InputError(f"{source}: the control lies far from the block's own coordinates of "
                         f"the same points (median control - block: {'; '.join(gross)}); the "
                         f"block file is in the ground frame already: {WHAT}")
    if far:
        warnings.warn(f"{source}: the control differs from the block's own coordinates of the "
                      f"same points by a common offset ({'; '.join(far)}); {WHAT}",
                      DataWarning, stacklevel=2)
    plan = np.isfinite(sd[:, :2]).all(axis=1)
    if plan.sum() >= 2:
        similarity_check(own[plan, :2], ref[plan, :2], float(np.median(sd[plan, :2])), extent,
                         source)


def similarity_check(own: np.ndarray, ref: np.ndarray, sd: float, extent: float,
                     source: str) -> None:
    """The planimetric control (``ref``, n x 2, m) against the block's own coordinates of the
    same points (``own``) by a fitted similarity (:func:`fit_similarity`).

    An error (:class:`~postcal.errors.InputError`, exit 2, naming ``source``): the scale off 1
    by more than :data:`SCALE_ERROR`, the rotation above :data:`ROTATION_ERROR`, the median
    residual above :data:`OFFSET_EXTENT` of the block's ``extent`` (and :data:`OFFSET_SPREAD`
    times the control sd ``sd``), or the similarity with one axis reversed fitting ten times
    better (x and y swapped).  A warning: the scale or rotation beyond :data:`SCALE_WARNING`
    or :data:`ROTATION_WARNING`.
    """
    fit = fit_similarity(own, ref)
    n = own.shape[0]
    limit = max(OFFSET_EXTENT * extent, OFFSET_SPREAD * sd)
    said = (f"the similarity from the block's own coordinates of the {n} planimetric control "
            f"points to the control has scale {fit.scale:.6g}, rotation "
            f"{fit.rotation * 200e3 / np.pi:+.4g} mgon and leaves a median residual of "
            f"{fit.residual:.3g} m ({fit.kept} points kept)")
    if n >= 3:
        mirror = fit_similarity(own, ref, mirrored=True)
        if mirror.residual < 0.1 * fit.residual and fit.residual > limit:
            raise InputError(f"{source}: the control is the block mirrored: {said}, the "
                             f"similarity with one axis reversed {mirror.residual:.3g} m; x and y "
                             f"seem swapped (or one axis reversed) in one of the files: {WHAT}")
    gross = (abs(fit.scale - 1.0) > SCALE_ERROR or abs(fit.rotation) > ROTATION_ERROR
             or fit.residual > limit)
    if gross:
        raise InputError(f"{source}: the control does not fit the block's own coordinates of the "
                         f"same points: {said}; the block file is in the ground frame already, "
                         f"so scale 1, rotation 0 and residuals of an adjustment's size are "
                         f"expected: {WHAT}")
    if abs(fit.scale - 1.0) > SCALE_WARNING or abs(fit.rotation) > ROTATION_WARNING:
        warnings.warn(f"{source}: {said}; an adjustment leaves scale 1 and rotation 0 within "
                      f"{SCALE_WARNING:g} and {ROTATION_WARNING * 200e3 / np.pi:.3g} mgon: {WHAT}",
                      DataWarning, stacklevel=3)
