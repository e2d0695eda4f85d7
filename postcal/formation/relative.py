"""The relative orientation of every model and its residual tests (steps 2 to 4 of
:mod:`postcal.formation.form`): the models of the strips and their orientation points, the
rotation of the images onto the base, the weighted symmetric relative orientation, data
snooping with the critical values and MDB of :mod:`postcal.stats.distributions` and :mod:`postcal.stats.snooping`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ..core.block import listing, natural_key
from ..core.parameters import FloatArray
from ..errors import InputError
from ..stats.distributions import baarda_delta0, normal_critical
from ..stats.snooping import BETA0, minimal_detectable_blunder
from . import orientation
from .camera import InteriorOrientation, PhotoCameras
from .inputs import Flight, Measurements

log = logging.getLogger("postcal")

MIN_POINTS = 6  # orientation points a model needs: 5 unknowns and one redundancy


def model_pairs(meas: Measurements, flight: Flight) -> tuple[pd.DataFrame, pd.DataFrame]:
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


def check_photos(meas: Measurements, flight: Flight) -> None:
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


def parallax_rotation(xl: np.ndarray, xr: np.ndarray, k: np.ndarray, M: int) -> np.ndarray:
    """Angle (M,) of the mean parallax vector x_L - x_R of every model, rad."""
    d = xl - xr
    sx = np.bincount(k, d[:, 0], M)
    sy = np.bincount(k, d[:, 1], M)
    return np.arctan2(sy, sx)


def rotate(xy: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Image coordinates expressed in axes rotated by a (rad) counter-clockwise."""
    c, s = np.cos(a), np.sin(a)
    return np.column_stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]])


def orient_strips(meas: Measurements, flight: Flight,
                  camera: InteriorOrientation | PhotoCameras) -> Flight:
    """Inferred strips: reverse a strip whose images say it was flown the other way (image x
    along the flight: the common points lie at +x in the earlier photo)."""
    if not flight.inferred:
        return flight
    models, pts = model_pairs(meas, flight)
    xy = camera.reduce(meas.photo, meas.xy)[0]
    a = parallax_rotation(xy[pts["row_l"]], xy[pts["row_r"]], pts["k"].to_numpy(), len(models))
    forward = np.cos(a)
    out = []
    for sid, photos in flight.strips:
        sel = (models["strip"] == sid).to_numpy()
        out.append((sid, photos if forward[sel].sum() >= 0 else photos[::-1]))
    return Flight(flight.source, tuple(out), flight.centres, flight.up, True)


@dataclass(frozen=True)
class ModelOrientations:
    theta: np.ndarray  # (M, 5) rad
    ok: np.ndarray  # (M,) bool: oriented
    note: list[Any]  # (M,) why not
    v: np.ndarray  # (n,) residual y-parallax, mm
    weight: np.ndarray  # (n,) 1/mm^2
    redundancy: np.ndarray  # (n,) redundancy numbers
    normalised: np.ndarray  # (n,)
    sigma0: np.ndarray  # (M,)
    critical: np.ndarray  # (M,)
    delta0: np.ndarray  # (M,) Baarda's non-centrality of the model's test, power 0.80 (the MDB's)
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


def orient(k: np.ndarray, xl: np.ndarray, xr: np.ndarray, f: float, M: int, var: np.ndarray,
            active: np.ndarray, ok: np.ndarray, a_priori: bool, alpha: float) -> ModelOrientations:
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
        if not sel_models.size:  # no model with enough points: nothing to orient
            return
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
    delta0 = np.full(M, np.nan)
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
        # two-sided normal test at the level alpha / n of each of the model's n points
        level = alpha / np.maximum(cnt, 1)
        crit = np.where(ok, [normal_critical(a) for a in level], np.nan)
        delta0 = np.where(ok, [baarda_delta0(a, BETA0) for a in level], np.nan)
        v[inmodel], w[inmodel], red[inmodel], norm[inmodel] = F, ww, rr, nm
        ok = ok & ~unconverged
    return ModelOrientations(np.where(ok[:, None], th, np.nan), ok, note, v, w, red, norm, s0,
                             crit, delta0, sigma)


def mdb(ro: ModelOrientations, k: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Minimal detectable blunder of every y-parallax in um (Baarda): delta0 sigma_py / sqrt(r),
    delta0 = k + z_0.8 of the model's test (k its critical value), sigma_py = sigma0_ref /
    sqrt(w); NaN when left out or without redundancy."""
    use = active & (ro.redundancy > 1e-6)
    r = np.where(use, ro.redundancy, np.nan)
    # delta0 differs from model to model (alpha / n): the MDB at delta0 = 1, scaled by it
    unit: FloatArray = minimal_detectable_blunder(r, 1.0 / np.sqrt(ro.weight), ro.sigma, 1.0)
    out: FloatArray = np.where(use, 1000.0 * ro.delta0[k] * unit, np.nan)
    return out
