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

Either is an error or a diagnostic (a :class:`~postcal.results.messages.Diagnostic` returned)
naming the control file and what to check, never a quiet
success.  :func:`control_geometry` says which datum directions the control's geometry leaves
undetermined (all height control on a line: the roll about it; at one point: both tilts).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.block import Block, plural
from ..errors import InputError
from ..results.messages import Diagnostic

__all__ = ["OFFSET_EXTENT", "OFFSET_SPREAD", "ROTATION_ERROR", "ROTATION_WARNING", "SCALE_ERROR",
           "SCALE_WARNING", "LINE_TOLERANCE", "POINT_TOLERANCE", "Similarity", "Undetermined",
           "control_geometry", "datum_check", "fit_similarity", "similarity_check"]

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


def datum_check(block: Block, ctrl: dict[int, tuple[np.ndarray, np.ndarray]],
                source: str) -> tuple[Diagnostic, ...]:
    """Control against the block's own coordinates of the same points (the mean of their model
    coordinates in the block file, which is in the ground frame already).

    For each axis the differences d = X_ref - X_own of the controlled coordinates: their median
    (the common offset) and spread (1.4826 times the median absolute deviation, at least the
    median control sd).  An offset above :data:`OFFSET_SPREAD` times the spread is returned as
    a diagnostic (``data.control-offset``); above :data:`OFFSET_EXTENT` of the block's extent as
    well, an :class:`~postcal.errors.InputError` (exit status 2) naming ``source``.  Then the
    similarity in plan (:func:`similarity_check`), whose diagnostics follow.
    """
    if len(ctrl) < 2:
        return ()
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
    found: tuple[Diagnostic, ...] = ()
    if far:
        found = (Diagnostic("data.control-offset",
                            f"{source}: the control differs from the block's own coordinates of "
                            f"the same points by a common offset ({'; '.join(far)}); {WHAT}"),)
    plan = np.isfinite(sd[:, :2]).all(axis=1)
    if plan.sum() >= 2:
        found += similarity_check(own[plan, :2], ref[plan, :2], float(np.median(sd[plan, :2])),
                                  extent, source)
    return found


def similarity_check(own: np.ndarray, ref: np.ndarray, sd: float, extent: float,
                     source: str) -> tuple[Diagnostic, ...]:
    """The planimetric control (``ref``, n x 2, m) against the block's own coordinates of the
    same points (``own``) by a fitted similarity (:func:`fit_similarity`).

    An error (:class:`~postcal.errors.InputError`, exit 2, naming ``source``): the scale off 1
    by more than :data:`SCALE_ERROR`, the rotation above :data:`ROTATION_ERROR`, the median
    residual above :data:`OFFSET_EXTENT` of the block's ``extent`` (and :data:`OFFSET_SPREAD`
    times the control sd ``sd``), or the similarity with one axis reversed fitting ten times
    better (x and y swapped).  A diagnostic (``data.control-similarity``, returned): the scale
    or rotation beyond :data:`SCALE_WARNING` or :data:`ROTATION_WARNING`.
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
        return (Diagnostic("data.control-similarity",
                           f"{source}: {said}; an adjustment leaves scale 1 and rotation 0 within "
                           f"{SCALE_WARNING:g} and {ROTATION_WARNING * 200e3 / np.pi:.3g} mgon: "
                           f"{WHAT}"),)
    return ()


# --- what the control's geometry leaves undetermined ----------------------------------------------

LINE_TOLERANCE = 0.02  # control whose second principal extent is below this share of its first: a line
POINT_TOLERANCE = 1e-3  # control within this share of the block's extent of its centre: a point


@dataclass(frozen=True)
class Undetermined:
    """A direction of the datum (the similarity of the block: 3 shifts, 3 rotations, a scale)
    that the control leaves undetermined.

    ``kind``: ``"height"`` (no height control: the shift in z and both tilts), ``"tilts"``
    (the height control at one point: both tilts about it), ``"roll"`` (the height control on
    one line: the roll about that line), ``"plan"`` (no planimetric control: both shifts, the
    rotation about the vertical and the scale), ``"rotation_scale"`` (the planimetric control at
    one point: the rotation about the vertical through it and the scale about it) or
    ``"plan_combination"`` (planimetric control of single coordinates that leaves
    ``dimensions`` combinations of shift, rotation and scale).  ``point``: a point on the axis
    or the centre (m, ground; None for "height" and "plan"); ``direction``: the unit vector of
    the axis (the line for "roll", the vertical for "rotation_scale"; None for the others).
    """

    kind: str
    dimensions: int  # how many datum parameters are left
    what: str  # for messages
    point: tuple[float, float, float] | None = None
    direction: tuple[float, float, float] | None = None


def _principal(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, RMS extents (largest first) and principal directions (rows) of points (n x 2)."""
    centre = xy.mean(axis=0)
    _, sv, vt = np.linalg.svd(xy - centre, full_matrices=False)
    sv = np.concatenate([sv, np.zeros(2 - sv.size)]) / np.sqrt(xy.shape[0])
    vt = vt if vt.shape[0] == 2 else np.array([vt[0], [-vt[0, 1], vt[0, 0]]])
    return centre, sv, vt


def _height_datum(xyz: np.ndarray, extent: float, line_tol: float,
                  point_tol: float) -> list[Undetermined]:
    """What the height control (points ``xyz``) leaves of the shift in z and the two tilts."""
    if xyz.shape[0] == 0:
        return [Undetermined("height", 3, "the height datum (no height control): the shift in z "
                             "and both tilts")]
    centre, sv, vt = _principal(xyz[:, :2])
    z = float(np.mean(xyz[:, 2]))
    if sv[0] <= point_tol * extent:
        return [Undetermined("tilts", 2, f"both tilts: all height control at one point "
                             f"({centre[0]:.1f}, {centre[1]:.1f})",
                             (float(centre[0]), float(centre[1]), z))]
    if sv[1] <= line_tol * sv[0]:
        u = vt[0] * np.sign(vt[0][np.argmax(np.abs(vt[0]))])
        return [Undetermined("roll", 1, f"the roll about the line of the height control (through "
                             f"({centre[0]:.1f}, {centre[1]:.1f}), azimuth "
                             f"{round(float(np.degrees(np.arctan2(u[0], u[1]))) % 180, 1) % 180:.1f}"
                             " deg)",
                             (float(centre[0]), float(centre[1]), z),
                             (float(u[0]), float(u[1]), 0.0))]
    return []


def _plan_datum(xy: np.ndarray, axes: np.ndarray, extent: float,
                point_tol: float) -> list[Undetermined]:
    """What the planimetric control (coordinates ``xy`` of the points, ``axes``: which of x, y
    each controls) leaves of the shifts, the rotation about the vertical and the scale: the
    null space of the linearised similarity dx = tx - k y + s x, dy = ty + k x + s y (about the
    control's centre, rotation and scale in units of the extent)."""
    if not axes.any():
        return [Undetermined("plan", 4, "the planimetric datum (no planimetric control): both "
                             "shifts, the rotation about the vertical and the scale")]
    centre = xy[axes.any(axis=1)].mean(axis=0)
    c = (xy - centre) / extent
    rows = [np.array([1.0, 0.0, -c[i, 1], c[i, 0]]) for i in np.flatnonzero(axes[:, 0])]
    rows += [np.array([0.0, 1.0, c[i, 0], c[i, 1]]) for i in np.flatnonzero(axes[:, 1])]
    sv = np.linalg.svd(np.array(rows), compute_uv=False)
    k = 4 - int(np.sum(sv > point_tol * max(float(sv[0]), 1.0)))
    if k == 0:
        return []
    used = axes.any(axis=1)
    if k == 2 and axes[used].all() and np.abs(c[used]).max() <= point_tol:
        return [Undetermined("rotation_scale", 2, f"the rotation about the vertical and the scale: "
                             f"all planimetric control at one point ({centre[0]:.1f}, "
                             f"{centre[1]:.1f})", (float(centre[0]), float(centre[1]), 0.0),
                             (0.0, 0.0, 1.0))]
    return [Undetermined("plan_combination", k, f"{plural(k, 'combination')} of the planimetric shifts, "
                         "the rotation about the vertical and the scale (too few planimetric "
                         "control coordinates)", (float(centre[0]), float(centre[1]), 0.0))]


def control_geometry(xyz: np.ndarray, controls: np.ndarray, extent: float | None = None,
                     line_tol: float = LINE_TOLERANCE,
                     point_tol: float = POINT_TOLERANCE) -> tuple[Undetermined, ...]:
    """The datum directions that control at ``xyz`` leaves undetermined.

    The height datum (the shift in z and the two tilts) comes from the height control, the
    planimetric datum (two shifts, the rotation about the vertical, the scale) from the
    planimetric control: the coupling of the two through the relief is far too weak to hold a
    block (an aerial block's relief is a small share of its extent).

    Parameters
    ----------
    xyz : (n, 3) float
        Ground coordinates of the control points, m.
    controls : (n, 3) bool
        Which of x, y, z each point controls.
    extent : float, optional
        The block's horizontal extent, m (default: the control's own, or 1 m): a spread below
        ``point_tol`` of it is one point.
    line_tol : float
        Height control whose second principal extent (RMS) is below this share of its first
        lies on a line.
    point_tol : float
        Height or planimetric control within this share of ``extent`` of its centre is at one
        point.

    Returns
    -------
    tuple of Undetermined
        Empty where the control fixes the whole similarity.  Planimetric control on a line
        fixes the planimetric datum (two points give the rotation and the scale); it is the
        height control on a line that leaves the roll about it.
    """
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    controls = np.asarray(controls, dtype=bool).reshape(-1, 3)
    if extent is None:
        extent = max(float(np.ptp(xyz[:, :2], axis=0).max()) if xyz.size else 0.0, 1.0)
    out = _height_datum(xyz[controls[:, 2]], extent, line_tol, point_tol)
    out += _plan_datum(xyz[:, :2], controls[:, :2], extent, point_tol)
    return tuple(out)
