"""The independent-model block adjustment, plain or self-calibrating (docs/method.md section 6).

Observation equation of model point P in model k (3 components, ground frame, centred)::

    X_P = c_k + t_k + s_k Q_k (x_kP - G_kP u - c_k) + v_kP

with x_kP the model coordinates as read (already placed near the ground by an earlier
adjustment, so they serve as linearisation point), c_k the model's centroid, t_k, Q_k, s_k its
similarity (shift, rotation, scale), G_kP = R_k J_kP the ground Jacobian of the deformation and u
the deformation parameters (absent in the plain adjustment).  Control: X_P = X_ref + v for every
controlled coordinate.  Gauss-Newton on the increments (dt, dw, dl) per model, dX per point and du,
rotations composed (Q <- exp([dw]x) Q).

The normal equations are sparse: the point blocks are diagonal and eliminated first (Schur
complement), the reduced model system (banded along strips, coupled across strips) is factorised
by :mod:`postcal.linalg.sparse`, and the few deformation columns are eliminated last into a K x K system
(:class:`~postcal.stats.normals.Normals`), which the estimator shared with the direct method solves.

This module holds the observations (their selection, weights and whitening) and the state of an
adjustment, the control of a whole block and its rows moved by the similarities; the reduced
normal equations and their factorisation are in :mod:`postcal.adjustment.normals`, the
Gauss-Newton iteration in :mod:`postcal.adjustment.iteration`, the adjustment of a block with its
result in :mod:`postcal.adjustment.plain`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from ..config import Adjustment
from ..core.block import KIND_CHECK, KIND_CONTROL, Block, listing, plural
from ..core.block import Control as Control  # re-exported: users import it from here
from ..errors import ComputationError
from ..results.messages import Diagnostic
from .control_datum import control_geometry, datum_check
from .stochastic import ImageNoise


@dataclass(frozen=True)
class Observations:
    """The rows of a (sub-)block that enter an adjustment, in local numbering, centred."""

    rows: np.ndarray  # (n,) rows of the block
    model: np.ndarray  # (n,) local model index 0..M-1
    point: np.ndarray  # (n,) local point index 0..P-1
    x: np.ndarray  # (n, 3) model coordinates as read, centred, m
    n_models: int
    point_ids: np.ndarray  # (P,) block point index of each local point
    ctrl_xyz: np.ndarray  # (P, 3) reference coordinates (centred), NaN where not controlled
    ctrl_w: np.ndarray  # (P, 3) weights 1/sd^2 of the control, 0 where not controlled
    w: np.ndarray  # (n, 3) or (3,) weights 1/sd^2 of the independent part of each row in X, Y, Z
    centre: np.ndarray  # (3,) block centroid subtracted from every coordinate
    datum: str  # "control" or "free"
    # image noise through the relative orientation (postcal.adjustment.stochastic), None: not modelled
    ro_L: np.ndarray | None = None  # (n, 3, 5) loading of each model's RO error, m per rad
    ro_W: np.ndarray | None = None  # (M, 5, 5) prior weight of each model's RO error, 1/rad^2
    img_cov: np.ndarray | None = None  # (n, 3, 3) image-noise part of each row's covariance, m^2
    # where given: the strip of each local model and the rows that are not projection centres,
    # for the hinges a free datum holds (postcal.adjustment.hinges)
    strip: np.ndarray | None = None  # (M,)
    ground: np.ndarray | None = None  # (n,) bool
    # datum "strips" (:func:`strip_observations`): every strip on its own; the models whose
    # similarity is held (the first of each strip without control of its own)
    held_models: np.ndarray | None = None  # (F,) local models
    # datum "control": the directions its geometry leaves (all height control on a line: the
    # roll about it), each held as a free datum holds a hinge: (kind, axis, point on it)
    control_holds: tuple[tuple[str, np.ndarray, np.ndarray], ...] = ()
    exact: np.ndarray | None = None  # (n,) bool: rows without an error of their own (centres)

    def judged_points(self) -> np.ndarray:
        """(P,) bool: the points whose increments the convergence rule judges, those with a
        row of their own error (a projection centre moves with its model: judged there)."""
        if self.exact is None:
            return np.ones(self.point_ids.size, dtype=bool)
        out: np.ndarray = np.bincount(self.point, ~self.exact, self.point_ids.size) > 0
        return out
    block_point: np.ndarray | None = None  # (P,) block point of each local point (None: point_ids)

    @property
    def block_points(self) -> np.ndarray:
        """(P,) the block point index of each local point."""
        return self.point_ids if self.block_point is None else self.block_point

    def block_models(self, row_model: np.ndarray) -> np.ndarray:
        """(M,) the block model index of each local model (``row_model`` of the block)."""
        out: np.ndarray = np.unique(row_model[self.rows])
        return out

    @property
    def n_model_unknowns(self) -> int:
        """Unknowns per model: the similarity (7), and its RO error (5) with image noise."""
        return 7 if self.ro_L is None else 12

    def row_covariance(self) -> np.ndarray:
        """(n, 3, 3) covariance of each row's independent part, m^2."""
        cov = np.zeros((self.model.size, 3, 3))
        cov[:, [0, 1, 2], [0, 1, 2]] = 1.0 / self.w
        if self.img_cov is not None:
            cov += self.img_cov
        return cov

    def whitening(self) -> np.ndarray:
        """(n, 3, 3) W with W^T W = the inverse row covariance (upper Cholesky of it); made once
        per set of observations (every Gauss-Newton iteration whitens with it; read only)."""
        return self._whitening

    @cached_property
    def _whitening(self) -> np.ndarray:
        if self.img_cov is None:
            W0 = np.zeros((self.model.size, 3, 3))
            W0[:, [0, 1, 2], [0, 1, 2]] = np.sqrt(np.broadcast_to(self.w, (self.model.size, 3)))
            W0.flags.writeable = False
            return W0
        W: np.ndarray = np.linalg.cholesky(np.linalg.inv(self.row_covariance())).transpose(0, 2, 1)
        W.flags.writeable = False
        return W


@dataclass
class State:
    """Similarity of every model and coordinates of every point (centred)."""

    t: np.ndarray  # (M, 3) shift, m
    Q: np.ndarray  # (M, 3, 3) rotation
    s: np.ndarray  # (M,) scale
    c: np.ndarray  # (M, 3) centroid of each model's rows, m
    X: np.ndarray  # (P, 3) points, m
    z: np.ndarray | None = None  # (M, 5) RO error of each model (image noise), rad

    def place(self, obs: Observations, y: np.ndarray) -> np.ndarray:
        """S_k(y) for every row: the model coordinates y moved by their model's similarity."""
        k = obs.model
        placed: np.ndarray = self.c[k] + self.t[k] + self.s[k, None] * np.einsum(
            "nij,nj->ni", self.Q[k], y - self.c[k])
        return placed

    def observed(self, obs: Observations) -> np.ndarray:
        """The model coordinates freed of the estimated RO error of their model, x - L z."""
        if self.z is None or obs.ro_L is None:
            return obs.x
        freed: np.ndarray = obs.x - np.einsum("nij,nj->ni", obs.ro_L, self.z[obs.model])
        return freed


def observations(xyz: np.ndarray, row_model: np.ndarray, row_point: np.ndarray,
                 rows: np.ndarray, control: dict[int, tuple[np.ndarray, np.ndarray]],
                 sd: tuple[float, float], noise: ImageNoise | None = None,
                 sigma_t: float = 0.0, exact: np.ndarray | None = None,
                 exact_sd: float = 0.0, model_strip: np.ndarray | None = None,
                 ground: np.ndarray | None = None) -> Observations:
    """Select the rows that tie (point in two or more models, or controlled) and renumber.

    ``sd``: sd of the independent part of a model coordinate (X/Y, Z) in m; ``noise`` and
    ``sigma_t`` (the sd of an image coordinate divided by the focal length): the image noise
    propagated through each model's relative orientation (:mod:`postcal.adjustment.stochastic`);
    ``exact`` (bool, one per block row) marks rows without an independent error, weighted with
    ``exact_sd`` (m) instead of ``sd``.

    ``control`` maps block point index -> (reference xyz, sd xyz with NaN = not controlled).
    The datum is "control" when the control fixes a similarity (two planimetric and three
    height coordinates), else "free": the first model is held fixed and the control unused, and
    with ``model_strip`` (strip of every block model) and ``ground`` (bool, one per block row:
    not a projection centre) the turn of strips about a line of ties is held too
    (:mod:`postcal.adjustment.hinges`).
    """
    rows = np.asarray(rows)
    pts = row_point[rows]
    n_seen = np.bincount(pts, minlength=int(row_point.max()) + 1)
    controlled = np.zeros(n_seen.size, dtype=bool)
    if control:
        controlled[list(control)] = True
    keep = rows[(n_seen[pts] >= 2) | controlled[pts]]
    if keep.size == 0:
        raise ComputationError("no point is shared by two models or controlled: nothing to adjust")
    model_ids, model = np.unique(row_model[keep], return_inverse=True)
    point_ids, point = np.unique(row_point[keep], return_inverse=True)
    ctrl_xyz = np.full((point_ids.size, 3), np.nan)
    ctrl_sd = np.full((point_ids.size, 3), np.nan)
    for j, p in enumerate(point_ids):
        if p in control:
            ctrl_xyz[j], ctrl_sd[j] = control[p]
    has = np.isfinite(ctrl_sd) & np.isfinite(ctrl_xyz)
    datum = "control" if has[:, :2].all(axis=1).sum() >= 2 and has[:, 2].sum() >= 3 else "free"
    if datum == "free":
        has[:] = False
    centre = xyz[keep].mean(axis=0)
    holds = control_holds(ctrl_xyz - centre, has, xyz[keep] - centre) if datum == "control" else ()
    w_ctrl = np.where(has, 1.0 / np.where(has, ctrl_sd, 1.0) ** 2, 0.0)
    w = 1.0 / np.array([sd[0], sd[0], sd[1]]) ** 2
    if exact is not None and exact[keep].any():
        # rows without an independent error of their own (projection centres: fixed points
        # of their model's frame) get the small sd exact_sd instead
        w = np.where(exact[keep][:, None], 1.0 / exact_sd ** 2, w[None, :])
    ro = {}
    if noise is not None and sigma_t > 0:
        usable = noise.usable[model_ids]
        # a model without an overdetermined RO keeps its RO error at 0 (a stiff prior)
        W = np.where(usable[:, None, None], noise.W[model_ids], 1e6 * np.eye(5)) / sigma_t ** 2
        ro = {"ro_L": noise.L[keep], "ro_W": W, "img_cov": noise.R[keep] * sigma_t ** 2}
    hinge = {} if model_strip is None or ground is None else \
        {"strip": model_strip[model_ids], "ground": ground[keep]}
    return Observations(keep, model, point, xyz[keep] - centre, model_ids.size, point_ids,
                        np.where(has, ctrl_xyz - centre, np.nan), w_ctrl, w, centre, datum,
                        **ro, **hinge, control_holds=holds,
                        exact=None if exact is None else exact[keep].copy())


def control_holds(ref: np.ndarray, has: np.ndarray, x: np.ndarray
                  ) -> tuple[tuple[str, np.ndarray, np.ndarray], ...]:
    """The datum directions that control ``ref`` (P, 3, centred; ``has`` which coordinates
    are controlled) leaves undetermined although it counts as a datum
    (:func:`postcal.adjustment.control_datum.control_geometry`): all height control on a line
    leaves the roll about it, at one point both tilts, all planimetric control at one point the
    rotation about the vertical and the scale; each is held at the block's own coordinates, never
    adjusted from the noise (``x``: the rows' coordinates, for the block's extent)."""
    pts = has.any(axis=1)
    extent = max(float(np.ptp(x[:, :2], axis=0).max()), 1.0) if x.size else 1.0
    found = control_geometry(np.nan_to_num(ref[pts]), has[pts], extent)
    out = []
    for u in found:
        q = np.array(u.point if u.point is not None else (0.0, 0.0, 0.0))
        if u.kind == "roll" and u.direction is not None:
            out.append(("roll", np.array(u.direction), q))
        elif u.kind == "tilts":
            out += [("tilt", np.array([1.0, 0.0, 0.0]), q), ("tilt", np.array([0.0, 1.0, 0.0]), q)]
        elif u.kind == "rotation_scale":
            out += [("yaw", np.array([0.0, 0.0, 1.0]), q), ("scale", np.zeros(3), q)]
    return tuple(out)


def strip_observations(xyz: np.ndarray, row_model: np.ndarray, row_point: np.ndarray,
                       rows: np.ndarray, control: dict[int, tuple[np.ndarray, np.ndarray]],
                       sd: tuple[float, float], model_strip: np.ndarray,
                       noise: ImageNoise | None = None, sigma_t: float = 0.0,
                       exact: np.ndarray | None = None, exact_sd: float = 0.0) -> Observations:
    """The strips of ``rows`` as independent adjustments in one system (datum "strips"): a point
    seen in two strips is a point of each, and each strip has its own datum, its control where
    that fixes a similarity (two planimetric and three height coordinates), else its first
    model held (and its control unused), as :func:`observations` decides it for one strip."""
    rows = np.asarray(rows)
    P = int(row_point.max()) + 1
    key = model_strip[row_model].astype(np.int64) * P + row_point
    uniq, inverse = np.unique(key, return_inverse=True)
    composite = inverse.ravel().astype(np.int64)  # a (strip, point) pair: one local point
    is_ctrl = np.isin(uniq % P, np.fromiter(control, dtype=np.int64, count=len(control)))
    ctrl = {int(c): control[int(uniq[c] % P)] for c in np.flatnonzero(is_ctrl)}
    obs = observations(xyz, row_model, composite, rows, ctrl, sd, noise, sigma_t, exact, exact_sd)
    model_ids = np.unique(row_model[obs.rows])
    strip = model_strip[model_ids]
    # each strip's datum: its own control where it fixes a similarity
    point_strip = np.zeros(obs.point_ids.size, dtype=np.int64)
    point_strip[obs.point] = strip[obs.model]
    has = obs.ctrl_w > 0
    n_strips = int(model_strip.max()) + 1
    plan = np.bincount(point_strip, has[:, :2].all(axis=1), n_strips)
    height = np.bincount(point_strip, has[:, 2], n_strips)
    fixed = (plan >= 2) & (height >= 3)
    free_pt = ~fixed[point_strip]
    w = np.where(free_pt[:, None], 0.0, obs.ctrl_w)
    ref = np.where(free_pt[:, None], np.nan, obs.ctrl_xyz)
    seen = np.unique(strip)
    order = np.argsort(strip, kind="stable")  # the first model of each strip: its lowest index
    firsts = order[np.searchsorted(strip[order], seen)]
    held = np.sort(firsts[~fixed[seen]])
    return replace(obs, ctrl_w=w, ctrl_xyz=ref, datum="strips", strip=strip, held_models=held,
                   control_holds=(),
                   block_point=uniq[obs.point_ids] % P)


def warm_state(obs: Observations, block_model: np.ndarray, block_point: np.ndarray,
               src: Observations, src_model: np.ndarray, src_point: np.ndarray,
               state: State) -> State:
    """A start for the adjustment ``obs`` from the solution ``state`` of another adjustment
    ``src`` of the same block (e.g. the strips from the block, the corrected block from the
    input): each model's similarity and RO error, each point's coordinates, matched by their
    block indices (``block_model``, ``block_point``: those of each local model and point of
    ``obs``; ``src_model``, ``src_point`` of ``src``).  Models or points that ``src`` lacks
    start as :func:`initial_state` has them.  The similarity of a model maps its coordinates as
    in ``src`` whatever centroid ``obs`` gives it: t' = c + t - c' + s Q (c' - c)."""
    start = initial_state(obs)
    km = _match(block_model, src_model)
    kp = _match(block_point, src_point)
    hit, j = km >= 0, km[km >= 0]
    shift = src.centre - obs.centre  # the two sets of rows may be centred differently
    C, c = state.c[j] + shift, start.c[hit]  # the source's centroids in this frame
    start.t[hit] = C + state.t[j] - c + state.s[j, None] * np.einsum(
        "nij,nj->ni", state.Q[j], c - C)
    start.Q[hit], start.s[hit] = state.Q[j], state.s[j]
    if start.z is not None and state.z is not None:
        start.z[hit] = state.z[j]
    start.X[kp >= 0] = state.X[kp[kp >= 0]] + shift
    ctrl = obs.ctrl_w > 0
    start.X[ctrl] = obs.ctrl_xyz[ctrl]
    return start


def rebase(state: State, obs: Observations, models: np.ndarray, points: np.ndarray,
           k: int) -> None:
    """Move ``models`` and ``points`` of ``state`` (in place) by the inverse of model k's
    similarity, so that model k is where its coordinates put it (identity): a warm start
    that keeps the datum of an adjustment whose model k is held (its first model):

        f_m' = f_k^-1 o f_m,   f^-1(X) = c + Q^T (X - c - t) / s."""
    ck, tk, Qk, sk = state.c[k].copy(), state.t[k].copy(), state.Q[k].copy(), float(state.s[k])
    m = models
    placed = state.c[m] + state.t[m]  # where each model's centroid goes
    state.t[m] = ck + np.einsum("ji,nj->ni", Qk, placed - ck - tk) / sk - state.c[m]
    state.Q[m] = Qk.T[None] @ state.Q[m]
    state.s[m] = state.s[m] / sk
    state.X[points] = ck + np.einsum("ji,nj->ni", Qk, state.X[points] - ck - tk) / sk


def _match(want: np.ndarray, have: np.ndarray) -> np.ndarray:
    """Position of every ``want`` in ``have`` (sorted, unique), -1 where missing."""
    if have.size == 0:
        return np.full(want.size, -1)
    pos = np.minimum(np.searchsorted(have, want), have.size - 1)
    return np.where(have[pos] == want, pos, -1)


def initial_state(obs: Observations) -> State:
    """Identity similarities; points at the mean of their model coordinates (or the control)."""
    M, P = obs.n_models, obs.point_ids.size
    cnt = np.bincount(obs.model, minlength=M)[:, None]
    c = np.column_stack([np.bincount(obs.model, obs.x[:, i], M) for i in range(3)]) / cnt
    npt = np.bincount(obs.point, minlength=P)[:, None]
    X = np.column_stack([np.bincount(obs.point, obs.x[:, i], P) for i in range(3)]) / npt
    ctrl = obs.ctrl_w > 0
    X[ctrl] = obs.ctrl_xyz[ctrl]
    z = None if obs.ro_L is None else np.zeros((M, 5))
    return State(np.zeros((M, 3)), np.tile(np.eye(3), (M, 1, 1)), np.ones(M), c, X, z)


# --- the adjustment of a whole block -------------------------------------------------------------


def control_map(block: Block, control: Control | None, settings: Adjustment
                ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[int, np.ndarray],
                           tuple[Diagnostic, ...]]:
    """Control observations and check references by block point index, and what the datum
    check of the control found (:func:`~postcal.adjustment.control_datum.datum_check`).

    Points of kind control are observations; points of kind check only evaluate.  Default sd
    from ``settings`` (config.adjustment) where control.csv has no sd columns; an empty sd
    means not controlled.
    """
    if control is None:
        return {}, {}, ()
    index = {pid: i for i, pid in enumerate(block.point_ids)}
    kind_of = np.full(block.point_ids.size, -1)
    kind_of[block.row_point[block.kind == KIND_CHECK]] = KIND_CHECK
    kind_of[block.row_point[block.kind == KIND_CONTROL]] = KIND_CONTROL
    default = np.array([settings.control_sd_xy, settings.control_sd_xy, settings.control_sd_z])
    ctrl, check = {}, {}
    for pid, xyz, sd in zip(control.point_ids, control.xyz, control.sd):
        p = index.get(pid)
        if p is None:
            continue
        sd = np.where(np.isnan(sd), default, sd)
        sd = np.where(np.isinf(sd), np.nan, sd)
        if kind_of[p] == KIND_CONTROL:
            ctrl[p] = (xyz, sd)
        elif kind_of[p] == KIND_CHECK:
            check[p] = xyz
    found = datum_check(block, ctrl, control.source)  # another datum, an offset: an error or a finding
    return ctrl, check, found + _missing(block, kind_of, ctrl, check, control.source) \
        + _geometry_findings(block, ctrl, control.source)


def _missing(block: Block, kind_of: np.ndarray, ctrl: dict[int, tuple[np.ndarray, np.ndarray]],
             check: dict[int, np.ndarray], source: str) -> tuple[Diagnostic, ...]:
    """Points of kind control or check in the block that the control file does not list:
    adjusted as tie points (control) or not evaluated (check), said by id."""
    out = []
    for kind, word, given, what in ((KIND_CONTROL, "control", ctrl, "adjusted as tie points"),
                                    (KIND_CHECK, "check", check, "not evaluated")):
        lost = [str(block.point_ids[p]) for p in np.flatnonzero(kind_of == kind)
                if int(p) not in given]
        if lost:
            out.append(Diagnostic(
                f"data.{word}-not-in-control", f"{source}: {plural(len(lost), 'point')} of kind "
                f"{word} in the block {'is' if len(lost) == 1 else 'are'} not in it "
                f"({listing(lost)}): {what}; add {'it' if len(lost) == 1 else 'them'} to the "
                "control file, or give the kind tie", tuple(lost)))
    return tuple(out)


def _geometry_findings(block: Block, ctrl: dict[int, tuple[np.ndarray, np.ndarray]],
                       source: str) -> tuple[Diagnostic, ...]:
    """What the control's geometry leaves undetermined although it counts as a datum (all
    height control on a line, ...), named with its points: each such direction is held at the
    block's own coordinates in every adjustment (:func:`control_holds`)."""
    if not ctrl:
        return ()
    ids = list(ctrl)
    ref = np.array([ctrl[p][0] for p in ids])
    has = np.isfinite(np.array([ctrl[p][1] for p in ids])) & np.isfinite(ref)
    if not (has[:, :2].all(axis=1).sum() >= 2 and has[:, 2].sum() >= 3):  # a free datum
        return (Diagnostic(
            "data.control-not-a-datum", f"{source}: the control ({plural(len(ids), 'point')}: "
            f"{int(has[:, :2].all(axis=1).sum())} planimetric, {int(has[:, 2].sum())} in height) "
            "does not fix a datum (two planimetric and three height points are needed): not "
            "used; the datum is free (the first model held fixed)", tuple(
                str(block.point_ids[p]) for p in ids)),)
    extent = max(float(np.ptp(block.xyz[:, :2], axis=0).max()), 1.0)
    out = []
    for u in control_geometry(np.nan_to_num(ref), has, extent):
        if u.kind not in ("roll", "tilts", "rotation_scale"):
            continue
        plan = u.kind == "rotation_scale"
        which = [str(block.point_ids[p]) for p, h in zip(ids, has) if (h[:2].all() if plan else h[2])]
        out.append(Diagnostic(
            "data.control-geometry", f"{source}: the control leaves {u.what} undetermined "
            f"(control points {listing(which)}): held at the block's own coordinates, as a free "
            "datum holds it; control off that line (or point) would determine it",
            tuple(which)))
    return tuple(out)


def transformed_rows(block: Block, obs: Observations, state: State) -> np.ndarray:
    """Every row of the block moved by its model's similarity (rows of models outside the
    adjustment unchanged)."""
    out: np.ndarray = block.xyz.copy()
    local = np.full(block.n_models, -1)
    local[np.unique(block.row_model[obs.rows])] = np.arange(obs.n_models)
    rows = np.flatnonzero(local[block.row_model] >= 0)
    k = local[block.row_model[rows]]
    y = block.xyz[rows] - obs.centre
    out[rows] = (state.c[k] + state.t[k] + state.s[k, None] *
                 np.einsum("nij,nj->ni", state.Q[k], y - state.c[k])) + obs.centre
    return out


