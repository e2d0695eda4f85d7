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
import scipy.sparse as sp

from ..core.block import KIND_PC, Block, listing, noun, plural
from ..errors import InputError, SingularModels
from ..results.control import ControlPoint, ControlTests
from ..results.messages import Diagnostic
from ..results.records import as_xyz
from ..stats.distributions import baarda_delta0, snooping_critical_value
from ..stats.normals import Estimate, Normals, residual_ss
from ..stats.snooping import minimal_detectable_blunder
from .adjust import Observations, State, observations
from .geometry_checks import Stalled, named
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
    stalled: Stalled | None = None  # why it did not converge, where it stopped early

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
    tested = Tested.of(fit)
    return tested.v, tested.redundancy(), tested.pts


@dataclass
class Tested:
    """The controlled points of an adjustment as the test sees them, kept up to date when
    points are rejected: residuals v = adjusted - reference (c, 3), cofactor blocks Q_XX (c, 3,
    3), Omega and the degrees of freedom, and the weights.

    Leaving out the controlled coordinates a of a point (weights W) changes every estimate by
    Q A^T M v_a and the cofactors by Q A^T M A Q, with M = (W^-1 - Q_aa)^-1, and Omega by
    -v_a^T M v_a (the rank-|a| downdate of the normal equations): the next round of the test
    without a new adjustment.  The cross cofactors Q_qp of the point left out come from three
    solves with the factor (:class:`Cofactors`)."""

    obs: Observations
    pts: np.ndarray  # (c,) local controlled points
    v: np.ndarray  # (c, 3)
    Q: np.ndarray  # (c, 3, 3)
    w: np.ndarray  # (c, 3) weights, 0 where not controlled (or left out)
    omega: float
    dof: int
    cof: Cofactors | None
    updates: list[tuple[np.ndarray, np.ndarray]]  # (U (3c, m), M (m, m)) of each point left out

    @classmethod
    def of(cls, fit: Fitted) -> Tested:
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
        neq = fit.neq
        if fit.estimate is None:
            dof, omega = neq.n_obs, neq.lPl
        else:
            dof, omega = neq.n_obs - fit.estimate.rank, residual_ss(neq, fit.estimate)
        if pts.size == 0:
            return cls(obs, pts, v, np.zeros((0, 3, 3)), np.zeros((0, 3)), omega, dof, None, [])
        cof = Cofactors(red, Qu, K, pts, obs.n_model_unknowns)
        return cls(obs, pts, v, cof.blocks(), obs.ctrl_w[pts].copy(), omega, dof, cof, [])

    def redundancy(self) -> np.ndarray:
        """(c, 3) r = 1 - w (Q_XX)_ii, NaN where not controlled."""
        q = np.einsum("cii->ci", self.Q)
        return np.where(self.w > 0, 1.0 - self.w * q, np.nan)

    def sigma0(self) -> float | None:
        """sqrt(Omega / dof) of the adjustment, the points left out not counted."""
        return float(np.sqrt(max(self.omega, 0.0) / self.dof)) if self.dof > 0 else None

    def _cross(self, j: int) -> np.ndarray:
        """(3c, 3) the cofactors of every controlled coordinate with point j's three, now."""
        assert self.cof is not None
        out = self.cof.cross(j).reshape(-1, 3)  # rows (q, axis), columns j's axes
        for U, Mx in self.updates:
            out = out + U @ (Mx @ U[3 * j:3 * j + 3].T)
        return out

    def leave_out(self, j: int) -> None:
        """Point j (an index into ``pts``) leaves the control: the downdate above."""
        a = np.flatnonzero(self.w[j] > 0)
        C = self._cross(j)[:, a]  # (3c, m): Q columns of its controlled coordinates
        Qaa = C[3 * j + a]
        Mx = np.linalg.inv(np.diag(1.0 / self.w[j, a]) - Qaa)
        va = self.v[j, a]
        shift = (C @ (Mx @ va)).reshape(-1, 3)
        self.v = np.where(np.isfinite(self.v), self.v + shift, np.nan)
        self.Q = self.Q + _diag_blocks(C, Mx)
        self.omega -= float(va @ Mx @ va)
        self.dof -= int(a.size)
        self.updates.append((C, Mx))
        self.w[j] = 0.0
        self.v[j] = np.nan


def _diag_blocks(C: np.ndarray, Mx: np.ndarray) -> np.ndarray:
    """(c, 3, 3) the diagonal 3 x 3 blocks of C Mx C^T for C (3c, m)."""
    Cr = C.reshape(-1, 3, C.shape[1])
    out: np.ndarray = np.einsum("cim,mn,cjn->cij", Cr, Mx, Cr)
    return out


class Cofactors:
    """The cofactor blocks Q_XX of the controlled points ``pts`` of a reduced system:

        Q_XX = D^-1 + B_m^T N_mm^-1 B_m + g^T Q_u g,   B = N_ap[:, point] D^-1,
        g = B_u - N_mu^T N_mm^-1 B_m,

    :meth:`blocks` the 3 x 3 block of every point, the model part from selected elements of
    N_mm^-1 (the blocks of the models that see each point, Takahashi's recurrences on the
    factor: about the work of one factorisation for all points together,
    :meth:`postcal.linalg.sparse.Factor.inverse_sets`), the deformation part from K solves
    (one per parameter, shared by every point); :meth:`cross` the cofactors of every point with
    one of them (three solves)."""

    def __init__(self, red: Reduced, Qu: np.ndarray | None, K: int, pts: np.ndarray,
                 nm: int) -> None:
        c = pts.size
        self.red, self.Qu, self.K, self.nm, self.c = red, Qu, K, nm, c
        cols = (3 * pts[:, None] + np.arange(3)).ravel()
        self.Dinv = red.d_inv[pts]  # (c, 3, 3)
        C = red.N_ap.tocsc()[:, cols]  # (nm M + K, 3c)
        Dblk = sp.block_diag(list(self.Dinv), format="csc") if c else sp.csc_matrix((0, 0))
        B = (C @ Dblk).tocsc()
        nmM = B.shape[0] - K
        self.Bm = B[:nmM][red.free].tocsc()  # (free, 3c)
        Bu = B[nmM:].toarray()  # (K, 3c)
        self.g: np.ndarray | None = None
        if Qu is not None and K:
            Y = red.lu.solve(red.N_mu) if red.free.size else np.zeros((0, K))  # N_mm^-1 N_mu
            self.g = Bu - np.asarray(self.Bm.T @ Y).T  # (K, 3c)

    def _u_part(self, j: int | None = None) -> np.ndarray:
        """g^T Q_u g: the (c, 3, 3) diagonal blocks, or the cross blocks with point j."""
        assert self.g is not None and self.Qu is not None
        G3 = self.g.T.reshape(self.c, 3, self.K)
        if j is None:
            out: np.ndarray = G3 @ self.Qu @ G3.transpose(0, 2, 1)
            return out
        cross: np.ndarray = G3 @ (self.Qu @ G3[j].T)
        return cross

    def cross(self, j: int) -> np.ndarray:
        """(c, 3, 3) Q_XX between every point (rows: its axes) and point j (columns)."""
        red = self.red
        out = np.zeros((self.c, 3, 3))
        if red.free.size:
            Bj = self.Bm[:, 3 * j:3 * j + 3].toarray()
            Y = red.lu.solve(Bj)
            out += np.asarray(self.Bm.T @ Y).reshape(self.c, 3, 3)
        if self.g is not None:
            out += self._u_part(j)
        out[j] += self.Dinv[j]
        return out

    def blocks(self) -> np.ndarray:
        """(c, 3, 3) the cofactor block of every point."""
        red, nm, c = self.red, self.nm, self.c
        Q: np.ndarray = np.array(self.Dinv, dtype=float, copy=True)
        if self.g is not None:
            Q += self._u_part()
        if red.free.size == 0 or c == 0:
            return Q
        # the models (free numbering) that see each point: the rows of its three columns
        Bcoo = self.Bm.tocoo()
        point_of = Bcoo.col // 3
        model_of = Bcoo.row // nm
        pm = np.unique(np.column_stack([point_of, model_of]), axis=0)
        per = np.bincount(pm[:, 0], minlength=c)
        rmax = int(per.max(initial=1))
        first = np.searchsorted(pm[:, 0], np.arange(c))
        # every point's models, padded to rmax by repeating its last model (its rows of B are 0)
        slot = np.minimum(np.arange(rmax)[None, :], np.maximum(per, 1)[:, None] - 1)
        models = pm[np.minimum(first[:, None] + slot, pm.shape[0] - 1), 1]  # (c, rmax)
        U = (nm * models[:, :, None] + np.arange(nm)).reshape(c, rmax * nm)
        Z = red.lu.inverse_sets(U)  # (c, rmax nm, rmax nm)
        # every nonzero of B_m into its point's block: row (slot of its model) x nm + unknown
        span = int(model_of.max(initial=0)) + 1
        key = point_of.astype(np.int64) * span + model_of
        pkey = pm[:, 0].astype(np.int64) * span + pm[:, 1]
        slot_of = np.searchsorted(pkey, key) - first[point_of]
        Bj = np.zeros((c, rmax * nm, 3))
        Bj[point_of, slot_of * nm + Bcoo.row % nm, Bcoo.col % 3] = Bcoo.data
        Q += Bj.transpose(0, 2, 1) @ Z @ Bj
        out: np.ndarray = 0.5 * (Q + Q.transpose(0, 2, 1))
        return out


# --- the snooping ---------------------------------------------------------------------------------


def snoop_control(fit: Callable[[dict[int, tuple[np.ndarray, np.ndarray]]], Fitted],
                  ctrl: dict[int, tuple[np.ndarray, np.ndarray]], block: Block, source: str,
                  alpha0: float, adjustment: str, max_rounds: int | None = None
                  ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], ControlTests, Fitted]:
    """Test the control ``ctrl`` (block point -> (xyz, sd)) at the adjustment ``fit`` makes
    of it; reject the point of the largest |w| beyond its critical value, test again without
    it (a downdate of the adjustment, :class:`Tested`), until none is rejected; where points
    were rejected the control left is adjusted once more.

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
    current = fit(ctrl)
    obs = current.obs
    if obs.datum != "control":
        return ctrl, _record(source, adjustment, alpha0, crit, current.sigma0(), [], [], block,
                             None), current
    tested = Tested.of(current)
    pts = tested.pts
    while True:
        rounds += 1
        v, r = tested.v, tested.redundancy()
        # Pope's tau where the data are worse than their a priori sd, Baarda's a priori sigma
        # where better (a noise-free model would otherwise make every control error huge)
        s0 = max(tested.sigma0() or 0.0, 1.0)
        sd = np.sqrt(1.0 / np.where(tested.w > 0, tested.w, np.nan))
        ok = np.isfinite(r) & (r > MIN_REDUNDANCY)
        wn = np.where(ok, np.abs(np.nan_to_num(v)) / (s0 * np.nan_to_num(sd, nan=1.0)
                                                      * np.sqrt(np.where(ok, r, 1.0))), 0.0)
        group = np.isfinite(r).sum(axis=1)
        k = np.array([crit[str(max(int(g), 1))] for g in group])
        worst = wn.max(axis=1) if pts.size else np.zeros(0)
        failing = worst > k
        n_ok = int(ok.any(axis=1).sum())
        if n_ok >= 4 and failing.sum() > DATUM_SHARE * n_ok and not rejected:
            bad = [str(block.point_ids[obs.point_ids[p]]) for p in pts[failing]]
            raise InputError(
                f"{source}: the control fits the block only with large residuals at "
                f"{int(failing.sum())} of {n_ok} control points ({listing(bad)}; largest |w| "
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
            live = np.flatnonzero((tested.w > 0).any(axis=1))
            best = int(live[np.argmax((worst / k)[live])]) if live.size else -1
            kept = None if best < 0 else _point(block, obs, ctrl, int(pts[best]), v[best],
                                                r[best], float(worst[best]), s0, sd[best],
                                                rounds, alpha0)
            found = []
            if chosen is not None or cands.size:
                ids = [str(block.point_ids[obs.point_ids[pts[i]]]) for i in cands]
                found.append(Diagnostic(
                    "data.control-failing-kept", f"{source}: {noun(len(ids), 'control point')} {listing(ids)} "
                    f"{'fails' if len(ids) == 1 else 'fail'} the control test but "
                    f"{'stays' if len(ids) == 1 else 'stay'} in the datum (the rest would not fix "
                    f"it, or too many rounds); check {'it' if len(ids) == 1 else 'them'}",
                    tuple(ids)))
            live_any: np.ndarray = np.asarray((tested.w > 0).any(axis=1))
            testable: np.ndarray = np.asarray(ok.any(axis=1))
            untestable = [str(block.point_ids[obs.point_ids[p]])
                          for p in pts[live_any & ~testable].tolist()]
            record = _record(source, adjustment, alpha0, crit, tested.sigma0(), untestable,
                             rejected, block, kept, r[live], s0, sd[live], found)
            # the adjustment with the control that is left (the test went on by downdates)
            return ctrl, record, fit(ctrl) if rejected else current
        j = int(chosen)
        rejected.append(_point(block, obs, ctrl, int(pts[j]), v[j], r[j], float(worst[j]), s0,
                               sd[j], rounds, alpha0))
        del ctrl[int(obs.point_ids[pts[j]])]
        tested.leave_out(j)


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


def _record(source: str, adjustment: str, alpha0: float, crit: dict[str, float],
            sigma0: float | None,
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
            "data.control-rejected", f"{source}: the control test rejected "
            f"{plural(len(rejected), 'control point')}: {ids}; left out of the datum, see "
            f"[[Control]]; check {'its' if len(rejected) == 1 else 'their'} coordinates",
            tuple(p.point for p in rejected)))
    return ControlTests(source, adjustment, alpha0, crit, sigma0, tested + len(rejected),
                        tuple(untestable), tuple(rejected), kept, mdb_m, tuple(found))


def plain_fit(block: Block, rows: np.ndarray, sd: tuple[float, float], max_iterations: int,
              convergence: float) -> Callable[[dict[int, tuple[np.ndarray, np.ndarray]]], Fitted]:
    """The plain adjustment of ``rows`` of ``block`` (model sd ``sd``) with a given control:
    what ``postcal adjust`` tests its control in."""

    def fit(ctrl: dict[int, tuple[np.ndarray, np.ndarray]]) -> Fitted:
        obs = observations(block.xyz, block.row_model, block.row_point, rows, ctrl, sd,
                           model_strip=block.model_strip, ground=block.kind != KIND_PC)
        try:
            done = iterate(obs, None, max_iterations, convergence)
        except SingularModels as exc:  # named by id
            raise named(exc, block, obs) from None
        return Fitted(obs, done.state, done.red, None, done.converged, done.iterations, done.stalled)

    return fit
