"""Model formation from image measurements (``postcal form``): relative orientation, blunder
tests, intersection and placement, written as a block in the block.csv schema.

For every model (two consecutive photos of a strip, left = earlier exposure):

1. Image coordinates reduced to the principal point and freed of the affinity, the radial
   and the decentering distortion of the photo's camera (:mod:`.camera`)::

       x_m - x0 = (1 + b1) x_d + b2 y_d,  y_m - y0 = y_d
       x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 x^2) + 2 p2 x y   (y alike; r in mm)

   (the distortion is inverted by fixed-point iteration on the undistorted point); with
   several cameras each photo's coordinates are then scaled to the camera constant of the
   block's reference camera, x' = x f / f_photo (the same rays).
2. Both images rotated about their principal points by the angle a of the mean parallax
   vector x_L - x_R, so that image x lies along the base (a start value of kappa; the model
   coordinates do not depend on it).
3. Symmetric relative orientation (phi1, kappa1 left; phi2, omega2, kappa2 right) by weighted
   Gauss-Newton on the coplanarity condition
   (:func:`postcal.formation.orientation.relative_orientation`), the misclosure expressed as a
   y-parallax py = f (n_L - n_R) in mm.  Weight of a y-parallax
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
5. Intersection (:func:`postcal.formation.orientation.intersect`) with the model base b: the
   distance of the approximate projection centres, or 1 m when the models are chained.
6. Placement: on the approximate projection centres (model x along C_R - C_L, model z the
   ground up made orthogonal to it), or chained along the strip by a similarity on the shared
   projection centre and the common points, strips joined by their common points and the
   whole block moved onto the control (similarity) when it holds three points.

Units: image coordinates and their sd in mm, angles in rad, ground in m.

This module holds the settings, the result and :func:`form_block`; step 1 is
:mod:`.camera`, steps 2 to 4 :mod:`.relative`, steps 5 and 6 :mod:`.placement`, the inputs
:mod:`.inputs`, and their readers :mod:`postcal.io.measurements` and :mod:`postcal.io.colmap`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ..core.block import IMAGE_SD_COLUMN, listing
from ..core.parameters import RO_NAMES
from ..errors import InputError
from .camera import InteriorOrientation, PhotoCameras
from .inputs import Flight, Measurements
from .placement import bases, place
from .relative import (
    MIN_POINTS,
    check_photos,
    mdb,
    model_pairs,
    orient,
    orient_strips,
    parallax_rotation,
    rotate,
)

log = logging.getLogger("postcal")

GON = np.pi / 200.0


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
    cameras: str = ""  # several cameras: each camera, and the camera constant of the block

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
            **({"cameras": self.cameras} if self.cameras else {}),
        }

    def summary(self) -> str:
        m = self.models
        ok = m[m["status"] != "failed"]
        unit = "" if self.a_priori else " mm"
        lines = [f"formed {self.n_formed} of {len(m)} models in "
                 f"{self.block['strip'].nunique()} strips ({self.placement}), "
                 f"{len(self.block)} rows"]
        if self.cameras:
            lines += self.cameras.splitlines()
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


def form_block(meas: Measurements, camera: InteriorOrientation | PhotoCameras, flight: Flight,
               settings: FormSettings = FormSettings(),
               control: tuple[dict[str, str], dict[str, np.ndarray]] | None = None) -> FormResult:
    """Relative orientation, residual tests, intersection and placement of every model.

    Parameters
    ----------
    meas : image measurements (mm, fiducial frame).
    camera : the interior orientation (f, principal point, distortion, affinity, default sd),
        or each photo's camera (:class:`~postcal.formation.camera.PhotoCameras`).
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
    check_photos(meas, flight)
    flight = orient_strips(meas, flight, camera)
    f = camera.focal_length
    models, pts = model_pairs(meas, flight)
    M = len(models)
    k = pts["k"].to_numpy()
    rl, rr_ = pts["row_l"].to_numpy(), pts["row_r"].to_numpy()
    xy, scale = camera.reduce(meas.photo, meas.xy)
    # an sd of the photo's own image scale, at the block's camera constant
    sd = np.where(np.isnan(meas.sd), camera.default_sd(meas.photo), meas.sd) * scale
    known = np.isfinite(sd)
    if known.any() and not known.all():
        rows = np.flatnonzero(~known)
        raise InputError(f"{meas.source}: {meas.describe(rows)}: no sd, while other measurements "
                         "have one; give sd in every row or a default 'sd' (mm) in the camera file")
    a_priori = bool(known.all())
    sd = np.where(known, sd, 1.0)  # unknown: unit weights, sigma0 in mm
    a = parallax_rotation(xy[rl], xy[rr_], k, M) if k.size else np.zeros(M)
    xl, xr = rotate(xy[rl], a[k]), rotate(xy[rr_], a[k])
    var = np.column_stack([sd[rl] ** 2, sd[rr_] ** 2])
    active = np.ones(k.size, dtype=bool)
    ok = np.ones(M, dtype=bool)
    failed: dict[int, str] = {}
    readmitted = 0
    while True:
        ro = orient(k, xl, xr, f, M, var, active, ok.copy(), a_priori, settings.alpha)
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
        "mdb": mdb(ro, k, active), "rejected": ~active})
    residuals = residuals[ro.ok[k]].reset_index(drop=True)
    pooled_dof = int((count - 5)[ro.ok].sum())
    vpv = np.nansum(np.where(used, ro.weight * ro.v ** 2, 0.0))
    sigma0 = float(np.sqrt(vpv / pooled_dof)) if pooled_dof > 0 else None
    block, placement, warns = place(models, pts, used, ro, xl, xr, f, flight, settings.placement,
                                    settings.y_convention, control or ({}, {}), table_models)
    table_models = table_models.assign(base=bases(models, flight, placement))
    # the record of one measurement per photo and point: the models that share a photo share
    # its measurements (postcal.adjustment.photo_noise); the sd of an image coordinate of each model, mm
    # (empty where the measurements give none)
    row_sd = 0.5 * (sd[rl] + sd[rr_]) if a_priori else np.full(k.size, np.nan)
    model_sd = pd.Series(np.where(used, row_sd, np.nan)).groupby(k).median()
    by_id = dict(zip(models["model"].to_numpy()[model_sd.index.to_numpy()], model_sd.to_numpy()))
    block = block.assign(**{IMAGE_SD_COLUMN: block["model"].map(by_id).to_numpy(dtype=float)})
    return FormResult(block, table_models, residuals, sigma0, a_priori, placement,
                      settings.alpha, tuple(warns),
                      camera.summary() if isinstance(camera, PhotoCameras) else "")
