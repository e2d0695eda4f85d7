"""Control tested like any observation (docs/method.md section 6.5).

A control coordinate X_ref of point P enters the adjustment as the observation X_P = X_ref + v
with weight w = 1/sd^2.  Its redundancy number is

    r = q_vv / q_ll = 1 - w (Q_XX)_ii,

(Q_XX)_ii the diagonal of the inverse normal matrix at the point's coordinate.  The points are
eliminated first (D the 3 x 3 point block), so

    Q_XX = D^-1 + B^T S^-1 B,    B = N_ap D^-1,

with S the reduced system of the models and the deformation parameters u: its models part is
the factor of the model system (:class:`postcal.linalg.sparse.Factor`), its u part the cofactor of the
estimate, and B^T S^-1 B = B_m^T N_mm^-1 B_m + g^T Q_u g, g = B_u - N_mu^T N_mm^-1 B_m (a Schur
back-substitution of the point's three columns: one solve per controlled coordinate, never a
dense block covariance).

The test of a control point is the data snooping of the tie pairs (Baarda, normalised with the
a posteriori sigma0, Pope's tau): w_i = v_i / (s0 sd_i sqrt(r_i)) for each of its controlled
coordinates, the point rejected when the largest |w_i| exceeds the Sidak critical value of its
group (:func:`postcal.stats.distributions.snooping_critical_value`: 3.29 for one coordinate, 3.59
for three at alpha0 = 0.001); one point per round, the largest |w| first, the adjustment
repeated without it.  Minimal detectable blunders by Baarda's B method
(:func:`postcal.stats.snooping.minimal_detectable_blunder`).

A datum problem is diagnosed rather than snooped: control far from the block's own coordinates
of the same points (block.csv is in the ground frame already: another datum, a false offset,
swapped axes), or control that fits the block only with large residuals at most points.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.block import KIND_PC, Block, listing
from ..errors import InputError
from ..results.control import ControlPoint, ControlTests
from ..results.messages import Diagnostic
from ..results.records import as_xyz
from ..stats.distributions import baarda_delta0, snooping_critical_value
from ..stats.normals import Estimate, Normals, residual_ss
from ..stats.snooping import minimal_detectable_blunder
from .adjust import Observations, State, observations
from .iteration import iterate
from .normals import Reduced, back_substitute

__all__ = ["Fitted", "control_statistics", "snoop_control", "plain_fit"]

MIN_REDUNDANCY = 1e-5  # below it a control coordinate cannot be tested (its error is absorbed)
# more than this share of the tested points failing at once: a datum problem, not blunders
DATUM_SHARE = 0.5





# --- the statistics of one adjustment -------------------------------------------------------------


@dataclass(frozen=True)
class Fitted:
    """An adjustment at which the control is tested: its observations, the state and reduced
    system of its last step, and, self-calibrating, the estimate of the deformation."""

    obs: Observations
    state: State
    red: Reduced
    estimate: Estimate | None = None  # the deformation parameters (None: plain adjustment)
    converged: bool = True
    iterations: int = 0

    @property
    def neq(self) -> Normals:
        return self.red.normals

    def sigma0(self) -> float | None:
        """sqrt(Omega / dof) of the adjustment (with the deformation where estimated)."""
        neq = self.neq
        if self.estimate is None:
            dof = neq.n_obs
            omega = neq.lPl
        else:
            dof = neq.n_obs - self.estimate.rank
            omega = residual_ss(neq, self.estimate)
        return float(np.sqrt(max(omega, 0.0) / dof)) if dof > 0 else None


def control_statistics(fit: Fitted) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals, redundancy numbers and local indices of the controlled points of ``fit``.

    Returns ``v`` (c, 3) adjusted - reference (m, NaN where not controlled), ``r`` (c, 3)
    redundancy numbers 1 - w (Q_XX)_ii (NaN where not controlled) and the local point index of
    each of the c controlled points.  The coordinates are those of the adjustment with the
    estimated deformation: X = X_state + dX(du) - dX(0) (the reduced system is that of the
    state before its last step; its back-substitution is linear in du).
    """
    obs, red, state = fit.obs, fit.red, fit.state
    M = obs.n_models
    K = red.N_mu.shape[1]
    pts = np.flatnonzero((obs.ctrl_w > 0).any(axis=1))
    X = state.X
    Qu = None
    if fit.estimate is not None and K:
        du = fit.estimate.base_values
        T = fit.estimate.param.T
        Qu = T @ fit.estimate.cofactor @ T.T
        _, dp1 = back_substitute(red, du, M)
        _, dp0 = back_substitute(red, np.zeros(K), M)
        X = X + dp1 - dp0
    v = np.where(obs.ctrl_w[pts] > 0, X[pts] - obs.ctrl_xyz[pts], np.nan)
    if pts.size == 0:
        return v, np.zeros((0, 3)), pts
    # the three columns of each controlled point, B = N_ap[:, point] D_p^-1, a chunk of points at
    # a time (the dense right-hand sides of a large block stay below 2^24 numbers)
    n = red.N_ap.shape[0]
    per = max(1, (2**24 // max(n, 1)) // 3)
    q = np.concatenate([_diagonal(red, Qu, K, pts[i:i + per]) for i in range(0, pts.size, per)])
    w = obs.ctrl_w[pts]
    r = np.where(w > 0, 1.0 - w * q.reshape(-1, 3), np.nan)
    return v, r, pts


def _diagonal(red: Reduced, Qu: np.ndarray | None, K: int, pts: np.ndarray) -> np.ndarray:
    """(Q_XX)_ii of the three coordinates of each point ``pts`` (3 c,): D^-1 + B^T S^-1 B."""
    cols = (3 * pts[:, None] + np.arange(3)).ravel()
    C = red.N_ap[:, cols].toarray()  # (nm M + K, 3c)
    Dinv = red.d_inv[pts]  # (c, 3, 3)
    B = np.einsum("aci,cij->acj", C.reshape(C.shape[0], pts.size, 3), Dinv).reshape(C.shape[0], -1)
    nmM = B.shape[0] - K
    Bm = B[:nmM][red.free]
    Bu = B[nmM:]
    q: np.ndarray = np.einsum("cii->ci", Dinv).ravel().copy()  # D^-1 diagonal
    if red.free.size:
        Y = red.lu.solve(Bm)  # N_mm^-1 B_m
        q += np.einsum("ij,ij->j", Bm, Y)
        if Qu is not None:
            g = Bu - red.N_mu.T @ Y
            q += np.einsum("ij,ij->j", g, Qu @ g)
    elif Qu is not None:
        q += np.einsum("ij,ij->j", Bu, Qu @ Bu)
    return q


# --- the snooping ---------------------------------------------------------------------------------


def snoop_control(fit: Callable[[dict[int, tuple[np.ndarray, np.ndarray]]], Fitted],
                  ctrl: dict[int, tuple[np.ndarray, np.ndarray]], block: Block, source: str,
                  alpha0: float, adjustment: str, max_rounds: int | None = None
                  ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], ControlTests, Fitted]:
    """Test the control ``ctrl`` (block point -> (xyz, sd)) at the adjustment ``fit`` makes
    of it; reject the point of the largest |w| beyond its critical value, adjust again without
    it, until none is rejected.

    Returns the control left, the record and the last adjustment.  A point is not rejected
    where the rest would no longer fix the datum (two planimetric and three height coordinates);
    more than half of the tested points failing at once is a datum problem: an
    :class:`~postcal.errors.InputError` naming ``source``.
    """
    ctrl = dict(ctrl)
    crit = {str(g): snooping_critical_value(alpha0, g) for g in (1, 2, 3)}
    rejected: list[ControlPoint] = []
    rounds = 0
    limit = max_rounds if max_rounds is not None else max(1, len(ctrl) // 3)
    while True:
        rounds += 1
        current = fit(ctrl)
        obs = current.obs
        if obs.datum != "control":
            return ctrl, _record(source, adjustment, alpha0, crit, current, [], rejected, block,
                                 None), current
        v, r, pts = control_statistics(current)
        # Pope's tau where the data are worse than their a priori sd, Baarda's a priori sigma
        # where better (a noise-free model would otherwise make every control error huge)
        s0 = max(current.sigma0() or 0.0, 1.0)
        sd = np.sqrt(1.0 / np.where(obs.ctrl_w[pts] > 0, obs.ctrl_w[pts], np.nan))
        ok = np.isfinite(r) & (r > MIN_REDUNDANCY)
        wn = np.where(ok, np.abs(v) / (s0 * sd * np.sqrt(np.where(ok, r, 1.0))), 0.0)
        group = np.isfinite(r).sum(axis=1)
        k = np.array([crit[str(max(int(g), 1))] for g in group])
        worst = wn.max(axis=1) if pts.size else np.zeros(0)
        failing = worst > k
        tested = int(ok.any(axis=1).sum())
        if tested >= 4 and failing.sum() > DATUM_SHARE * tested and not rejected:
            bad = [str(block.point_ids[obs.point_ids[p]]) for p in pts[failing]]
            raise InputError(
                f"{source}: the control fits the block only with large residuals at "
                f"{int(failing.sum())} of {tested} control points ({listing(bad)}; largest |w| "
                f"{float(worst.max()):.0f}, critical {k.max():.2f}): a datum problem, not "
                "blunders; check that control.csv and the block are in the same datum and "
                "units, the axis order (x, y, z) and the point ids")
        cands = np.flatnonzero(failing)
        cands = cands[np.argsort(-(worst[cands] / k[cands]), kind="stable")]
        chosen = None
        for i in cands:
            if _still_fixed(ctrl, int(obs.point_ids[pts[i]])):
                chosen = int(i)
                break
        if chosen is None or rounds > limit:
            best = int(np.argmax(worst / k)) if pts.size else -1
            kept = None if best < 0 else _point(block, obs, ctrl, int(pts[best]), v[best],
                                                r[best], float(worst[best]), s0, sd[best],
                                                rounds, alpha0)
            found = []
            if chosen is not None or cands.size:
                ids = [str(block.point_ids[obs.point_ids[pts[i]]]) for i in cands]
                found.append(Diagnostic(
                    "data.control-failing-kept", f"{source}: control point(s) {listing(ids)} "
                    "fail the control test but stay in the datum (the rest would not fix it, "
                    "or too many rounds); check them", tuple(ids)))
            untestable = [str(block.point_ids[obs.point_ids[p]])
                          for p, o in zip(pts, ok.any(axis=1)) if not o]
            return ctrl, _record(source, adjustment, alpha0, crit, current, untestable,
                                 rejected, block, kept, r, s0, sd, found), current
        j = int(chosen)
        rejected.append(_point(block, obs, ctrl, int(pts[j]), v[j], r[j], float(worst[j]), s0,
                               sd[j], rounds, alpha0))
        del ctrl[int(obs.point_ids[pts[j]])]


def _still_fixed(ctrl: dict[int, tuple[np.ndarray, np.ndarray]], drop: int) -> bool:
    """Whether the control without point ``drop`` still fixes a similarity."""
    sds = [sd for p, (xyz, sd) in ctrl.items() if p != drop]
    if not sds:
        return False
    has = np.isfinite(np.array(sds))
    return bool(has[:, :2].all(axis=1).sum() >= 2 and has[:, 2].sum() >= 3)


def _point(block: Block, obs: Observations, ctrl: dict[int, tuple[np.ndarray, np.ndarray]],
           p: int, v: np.ndarray, r: np.ndarray, w: float, s0: float, sd: np.ndarray,
           rounds: int, alpha0: float) -> ControlPoint:
    pid = int(obs.point_ids[p])
    mdb = minimal_detectable_blunder(np.nan_to_num(r), np.nan_to_num(sd), s0,
                                     baarda_delta0(alpha0))
    mdb = np.where(np.isfinite(r), mdb, np.nan)
    return ControlPoint(str(block.point_ids[pid]), as_xyz(ctrl[pid][0]), as_xyz(v), as_xyz(r), w,
                        as_xyz(mdb), rounds)


def _record(source: str, adjustment: str, alpha0: float, crit: dict[str, float], fit: Fitted,
            untestable: list[str], rejected: list[ControlPoint], block: Block,
            kept: ControlPoint | None, r: np.ndarray | None = None, s0: float = 0.0,
            sd: np.ndarray | None = None, found: list[Diagnostic] | None = None) -> ControlTests:
    mdb_m: dict[str, float | None] = {}
    if r is not None and sd is not None and r.size:
        mdb = minimal_detectable_blunder(np.nan_to_num(r), np.nan_to_num(sd), s0,
                                         baarda_delta0(alpha0))
        for i, a in enumerate("xyz"):
            good = np.isfinite(r[:, i]) & np.isfinite(mdb[:, i])
            mdb_m[a] = float(np.median(mdb[good, i])) if good.any() else None
    tested = 0 if r is None else int((np.isfinite(r) & (r > MIN_REDUNDANCY)).any(axis=1).sum())
    found = list(found or ())
    if rejected:
        ids = ", ".join(f"{p.point} (|w| {p.normalised_residual:.1f})" for p in rejected)
        found.append(Diagnostic(
            "data.control-rejected", f"{source}: the control test rejected {len(rejected)} "
            f"control point(s): {ids}; left out of the datum, see [[Control]]; check their "
            "coordinates", tuple(p.point for p in rejected)))
    return ControlTests(source, adjustment, alpha0, crit, fit.sigma0(), tested + len(rejected),
                        tuple(untestable), tuple(rejected), kept, mdb_m, tuple(found))


def plain_fit(block: Block, rows: np.ndarray, sd: tuple[float, float], max_iterations: int,
              tolerance: float) -> Callable[[dict[int, tuple[np.ndarray, np.ndarray]]], Fitted]:
    """The plain adjustment of ``rows`` of ``block`` (model sd ``sd``) with a given control:
    what ``postcal adjust`` tests its control in."""

    def fit(ctrl: dict[int, tuple[np.ndarray, np.ndarray]]) -> Fitted:
        obs = observations(block.xyz, block.row_model, block.row_point, rows, ctrl, sd,
                           model_strip=block.model_strip, ground=block.kind != KIND_PC)
        state, red, it, converged = iterate(obs, None, max_iterations, tolerance)
        return Fitted(obs, state, red, None, converged, it)

    return fit
