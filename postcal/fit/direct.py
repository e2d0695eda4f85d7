"""The direct fitter: the paper's method, the tie-pair discrepancies fitted directly.

Right for models that were not adjusted; biased after a block adjustment (docs/method.md
section 6), where :mod:`postcal.fit.rigorous` is the method.  Its data snooping of the tie pairs
also screens the blunders for the rigorous fitter.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..core.block import Block
from ..core.design import TiePairs
from ..core.parameters import Parameterisation
from ..results.adjust_result import AdjustResult
from ..results.records import Blunder, ComponentsRecord, Reliability
from ..stats.components import Components, estimate_pair_components, stacked_components
from ..stats.components import estimate_components as pair_components
from ..stats.components import records as component_records
from ..stats.distributions import snooping_critical_value
from ..stats.estimability import stacked_select_auto
from ..stats.normals import PIECE_PAIRS, Normals, Pieces, normals, stacked_solve_normals
from ..stats.snooping import (
    Snooping,
    first_test,
    reliability,
    robust_weights,
    snoop,
    stacked_snoop,
)
from ..stats.whitening import pair_whitening, whiten_pairs
from .fitter import Findings, Fit, Rows
from .selection import Setup, choose
from .stacked import AxisNormals, Take, axis_normals, batches, windows
from .statistics import truncation, variance_estimated

__all__ = ["Direct"]

WINDOW_PAIRS = 8 * PIECE_PAIRS  # pairs of strips whose rows are made at once (a design not kept)


class Direct:
    """Normal equations of the paper's method: the tie-pair discrepancies fitted directly, after
    data snooping of the pairs (each strip, then the block with what the strips kept)."""

    def __init__(self, rows: Rows, pairs: TiePairs, block: Block, setup: Setup) -> None:
        self.rows, self.pairs, self.blk, self.setup = rows, pairs, block, setup
        self.cfg, self.f = setup.config, setup.focal_length
        self.rejected = np.zeros(rows.D.shape[0], dtype=bool)
        self.tested = np.zeros(rows.D.shape[0], dtype=bool)  # pairs tested in a strip solution
        self.rejected_order: list[int] = []  # rejected pairs, in the order of self.blunders
        self.components: dict[str, ComponentsRecord] = {}  # variance components per solution label
        # per strip: a priori normals of the kept DX, DY rows and of the DZ rows, and the strip's
        # components (what the congruency tests reweight with one pooled set)
        self.split: dict[str, tuple[Normals, Normals, Components]] = {}
        self._pool = np.zeros((2, 2))  # sum of s_sc^2 r_sc and of r_sc over the strips in split
        # while the strips are solved together, their terms of the sums by strip (added in
        # strip order after, whatever order the windows and snooping rounds made them in)
        self._terms: dict[str, np.ndarray] | None = None
        # with image noise: per strip the kept pairs and their components; sum of s_k r_k s_k
        # and of s_k r_k (the redundancy each component takes) over those strips
        self.split_image: dict[str, tuple[np.ndarray, Components]] = {}
        self._pool_image = np.zeros((2, 3))
        self.blunders: list[Blunder] = []
        self.reliability: Reliability | None = None

    # --- the Fitter interface -------------------------------------------------------------

    def prepare(self) -> None:
        """Nothing before the strip solutions: the snooping runs in each of them."""

    def strip_normals(self, s: int, part: slice) -> Fit:
        return self._snooped(np.arange(part.start, part.stop), str(self.blk.strip_ids[s]), False)

    def strip_fits(self) -> list[Fit] | None:
        """:meth:`strip_normals` of every strip, the strips solved together
        (:meth:`_stacked`); a strip whose data snooping rejects a pair (or that the stacked
        form cannot decide: no pairs, nothing chosen, noise-free residuals) is solved on its
        own.  None where the configuration has no stacked form (robust weights, no snooping,
        image noise, ``auto-significant``): then strip by strip."""
        if not self._stackable():
            return None
        S = self.blk.n_strips
        b = self.rows.bounds
        groups = [np.arange(b[s], b[s + 1]) for s in range(S)]
        labels = [str(sid) for sid in self.blk.strip_ids]
        hints: dict[int, tuple[Parameterisation, np.ndarray | None]] = {}
        done: dict[int, Fit] = {}
        self._terms = {}
        kept = self.rows.Aw is not None
        for part, start, stop in windows(groups, None if kept else WINDOW_PAIRS):
            take = self.rows.window(start, stop)  # the rows of these strips, made once
            found: dict[int, tuple[Parameterisation, np.ndarray | None]] = {}
            got = self._stacked([groups[s] for s in part], [labels[s] for s in part], False,
                                None, found, take)
            done.update({part[j]: fit for j, fit in got.items()})
            mine = {part[j]: hint for j, hint in found.items()}
            hints.update(mine)
            # the strips whose first test rejected a pair: their snooping batched too
            done.update(self._resnooped([s for s, (_, s2) in mine.items() if s2 is not None],
                                        groups, labels, hints, take))
        terms, self._terms = self._terms, None
        for label in labels:  # the sums in strip order: the same for any windows
            if label in terms:
                self._pool += terms[label]
        fits = [done[s] if s in done else self._snooped(groups[s], labels[s], False,
                                                        hints.get(s))
                for s in range(S)]
        # the records in strip order, as one solution after the other makes them
        order = {lab: i for i, lab in enumerate(labels)}
        self.components = dict(sorted(self.components.items(),
                                      key=lambda kv: order.get(kv[0], S)))
        return fits

    def block_normals(self, used: np.ndarray, pairs: np.ndarray) -> Fit:
        if self._stackable():
            kept = pairs[~self.rejected[pairs]]
            done = self._stacked([kept], ["block"], True, self._start())
            if 0 in done:
                return done[0]
        return self._snooped(pairs, "block", True)

    @property
    def variance_estimated(self) -> bool:
        """False: the direct solutions report their own global tests (with components estimated
        the test is marked not applicable in each solution)."""
        return False

    def readjust(self, block: Block) -> AdjustResult | None:
        """None: the direct method does not re-adjust."""
        return None

    def findings(self) -> Findings:
        return Findings(tuple(self.blunders), self.reliability, None, self.components or None)

    def congruency_normals(self, strip_neq: dict[int, Normals]) -> dict[int, Normals]:
        """The strips' normal equations with one weighting for all of them.

        Each strip is weighted by its own variance components in its own solution; an F test
        comparing strips needs one variance model for all, or a strip whose (few) residuals
        happen to be small gets too large a weight and looks incongruent.  The pooled factors are
        those of the strip-wise fits (the alternative hypothesis of the tests):
        s_c^2 = sum_s s_sc^2 r_sc / sum_s r_sc (at convergence v_sc^T P v_sc = s_sc^2 r_sc).
        """
        labels = {s: str(self.blk.strip_ids[s]) for s in strip_neq}
        have = [lab for s, lab in labels.items() if strip_neq[s].n_obs > 0]
        if self.rows.image is not None:
            return self._congruency_image(strip_neq, labels, have)
        s2 = self._pooled()
        if s2 is None or not have or any(lab not in self.split for lab in have):
            return strip_neq  # sd given (or no components anywhere): the a priori weights
        red = self._pool[1]
        sd = self.rows.sd / np.sqrt(2)
        self.components["congruency"] = component_records(
            Components(s2, red), "pooled", (sd[0], sd[2]), pooled_from="the strip-wise solutions")[0]
        out = dict(strip_neq)
        for s, lab in labels.items():
            if lab in self.split:
                xy, z, _ = self.split[lab]
                w = Normals(xy.N / s2[0] + z.N / s2[1], xy.n / s2[0] + z.n / s2[1],
                            xy.lPl / s2[0] + z.lPl / s2[1], xy.n_obs + z.n_obs)
                out[s] = replace(w, N_rank=xy.N + z.N)
        return out

    # --- many solutions at once ----------------------------------------------------------------

    def _stackable(self) -> bool:
        """The solutions have the stacked form of :meth:`_stacked`: data snooping with the sd
        whitening (no image noise), no robust weights, a parameter choice without t tests."""
        est = self.cfg.estimation
        return (est.snooping and est.robust == "none" and self.rows.image is None
                and est.params != "auto-significant")

    def _stacked(self, groups: list[np.ndarray], labels: list[str], record: bool,
                 start: np.ndarray | None,
                 hints: dict[int, tuple[Parameterisation, np.ndarray | None]] | None = None,
                 take: Take | None = None) -> dict[int, Fit]:
        """:meth:`_snooped` of the tie pairs of many ``groups`` (all kept) at once.

        The per-axis normal equations of every group are accumulated in one pass over the
        rows (:func:`~postcal.fit.stacked.axis_normals`); the parameter choice
        (:func:`~postcal.stats.estimability.stacked_select_auto`), the variance components xy and
        z (:func:`~postcal.stats.components.stacked_components`, iterated until their ratios are
        1 within 1e-8, tighter than the group-by-group 1e-5 whose start was pooled from the
        strips before), the solution of the snooping and its first test (the largest
        normalised residual |w| = |v| / (s_c sqrt(r)) of each group, a second pass over the
        rows: :func:`~postcal.stats.snooping.first_test`) are batched over the groups.  A group
        whose first test rejects nothing is done: its fit, components and record are those of
        :meth:`_snooped` (which re-estimates and re-tests only after a rejection).  The others
        are not in the result (and not recorded): :meth:`_snooped` solves them, from their
        parameter set and factors put in ``hints``.  ``start``: starting factors (2,) of the
        components (None: 1); ``take``: the rows of a piece of pairs (default
        :meth:`~postcal.fit.fitter.Rows.take`)."""
        rows, est = self.rows, self.cfg.estimation
        f, tol = self.f, est.rank_tolerance
        take = rows.take if take is None else take
        ax = axis_normals(take, rows.K, Pieces.of(groups))
        N1 = ax.N.sum(axis=1)
        params = self._choose_stacked(N1, ax)
        estimated = variance_estimated(self.cfg)
        by: dict[tuple[str, ...], list[int]] = {}
        for g, prm in enumerate(params):
            n_obs = 3 * int(ax.pairs[g])
            if n_obs == 0 or not prm.names or (estimated and n_obs <= len(prm.names) + 2):
                continue  # no snooping, or no components: group by group
            by.setdefault(prm.names, []).append(g)
        k = snooping_critical_value(est.snooping_alpha, 3)
        out: dict[int, Fit] = {}
        for members in by.values():
            m = np.array(members)
            prm = params[m[0]]
            Nc, nc, lc, cnt = AxisNormals(ax.N[m], ax.n[m], ax.lPl[m], ax.pairs[m]).components()
            if estimated:
                s0 = None if start is None else np.tile(start, (m.size, 1))
                sc, flat = stacked_components(Nc, nc, lc, cnt, prm, f, tol, s0, rtol=1e-8)
                s2, red_c = sc.variance, sc.redundancy
            else:
                s2, red_c, flat = np.ones((m.size, 2)), np.zeros((m.size, 2)), np.zeros(m.size, bool)
            w = 1.0 / s2
            sol = stacked_solve_normals((Nc * w[:, :, None, None]).sum(axis=1),
                                        (nc * w[:, :, None]).sum(axis=1), prm, f, tol)
            x, Qb = sol.base_values, sol.base_cofactor
            vv = (lc - 2.0 * np.einsum("ak,ack->ac", x, nc)
                  + np.einsum("ak,acki,ai->ac", x, Nc, x)) * w
            red = cnt - np.einsum("aki,acik->ac", Qb, Nc) * w
            dof = 3 * ax.pairs[m] - sol.rank
            # the a posteriori variance of each row's component (one component without them)
            if estimated:
                live = red > 1e-9
                post = np.where(live, vv / np.where(live, red, 1.0), np.inf)
            else:
                tot = red.sum(axis=1)
                post = np.repeat(np.where(tot > 1e-9, vv.sum(axis=1) / np.where(
                    tot > 1e-9, tot, 1.0), np.inf)[:, None], 2, axis=1)
                flat = vv.sum(axis=1) <= 1e-11 * lc.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                sigma0 = np.sqrt(np.maximum(vv.sum(axis=1), 0.0) / np.where(dof > 0, dof, 1))
            axis = [0, 0, 1]
            worst, redundancy = first_test(
                take, Pieces.of([groups[g] for g in m]), x, sol.base_root(), s2[:, axis],
                post[:, axis], ~self.tested, np.full(m.size, record))
            ok = ~flat & (dof > 0) & ((worst <= k) | (sigma0 == 0))
            if hints is not None:
                for j in np.flatnonzero(~ok):
                    hints[int(m[j])] = (prm, s2[j].copy() if estimated and not flat[j] else None)
            n1 = nc.sum(axis=1)
            l1 = lc.sum(axis=1)
            Nw = (Nc * w[:, :, None, None]).sum(axis=1)
            nw = (nc * w[:, :, None]).sum(axis=1)
            lw_ = (lc * w).sum(axis=1)
            records = self._components_many(s2, red_c) if estimated else []
            for j in np.flatnonzero(ok):
                g = int(m[j])
                idx = groups[g]
                n_obs = 3 * int(ax.pairs[g])
                vc = Components(s2[j], red_c[j]) if estimated else None
                res = Snooping(np.ones(idx.size, dtype=bool), (), k,
                               redundancy.get(int(j), np.zeros(0)), float(sigma0[j]), vc, 1)
                self._record(res, idx, labels[g], record)
                axes = (ax.N[g], ax.n[g], ax.lPl[g])
                first = Normals(N1[g], n1[j], float(l1[j]), n_obs)
                if vc is None:
                    out[g] = Fit(first, n_obs, idx, prm, axes)
                    continue
                label = labels[g]
                self.components[label] = records[j]
                if label != "block":
                    self.split[label] = (Normals(Nc[j, 0], nc[j, 0], float(lc[j, 0]), 2 * n_obs // 3),
                                         Normals(Nc[j, 1], nc[j, 1], float(lc[j, 1]), n_obs // 3),
                                         vc)
                    self._add_pool(label, vc)
                neq = Normals(Nw[j], nw[j], float(lw_[j]), n_obs, N_rank=first.N)
                out[g] = Fit(neq, n_obs, idx, prm, axes)
        return out

    def _resnooped(self, which: list[int], groups: list[np.ndarray], labels: list[str],
                   hints: dict[int, tuple[Parameterisation, np.ndarray | None]],
                   take: Take) -> dict[int, Fit]:
        """:meth:`_snooped` of the groups ``which`` (whose first test in :meth:`_stacked`
        rejected a pair; ``hints``: their parameter set and components), batched: the whole
        data snooping of many groups at once (:func:`~postcal.stats.snooping.stacked_snoop`),
        in padded batches of about :data:`~postcal.stats.normals.PIECE_PAIRS` pairs of groups
        of one parameter set.  The fits carry their per-axis normals and parameter set (chosen
        from the kept pairs, as :func:`~postcal.fit.solve._estimate` would), so that they are
        solved together too.  A noise-free group is left to :meth:`_snooped`."""
        est = self.cfg.estimation
        by: dict[tuple[str, ...], list[int]] = {}
        for s in which:
            by.setdefault(hints[s][0].names, []).append(s)
        out: dict[int, Fit] = {}
        for members in by.values():
            prm = hints[members[0]][0]
            for batch in batches([groups[s].size for s in members]):
                sel = [members[b] for b in batch]
                index = np.full((len(sel), max(groups[s].size for s in sel)), -1, dtype=np.intp)
                for j, s in enumerate(sel):
                    index[j, :groups[s].size] = groups[s]
                A, L, mask = take(index)
                eligible = mask & ~self.tested[np.where(mask, index, 0)]
                start = np.stack([np.asarray(hints[s][1], dtype=float) for s in sel])
                found = stacked_snoop(A, L, mask, eligible, prm, self.f, est.rank_tolerance,
                                      est.snooping_alpha, start)
                for j, s in enumerate(sel):
                    res = found[j]
                    if res is None:
                        continue  # noise-free: group by group
                    size = groups[s].size
                    res = replace(res, keep=res.keep[:size], redundancy=res.redundancy[:3 * size])
                    self._record(res, groups[s], labels[s], False)
                    assert res.components is not None
                    out[s] = self._kept_fit(groups[s][res.keep], labels[s], A[j, :size][res.keep],
                                            L[j, :size][res.keep], res.components)
        if out:  # the parameter sets of the kept pairs' normals, chosen together
            keys = list(out)
            stack = np.stack([out[s].normals.rank_matrix for s in keys])
            for s, prm in zip(keys, self._choose_many(stack, out[keys[0]].normals)):
                out[s] = replace(out[s], param=prm)
        return out

    def _kept_fit(self, pairs: np.ndarray, label: str, A: np.ndarray, L: np.ndarray,
                  vc: Components) -> Fit:
        """:meth:`_weighted` of the kept ``pairs`` of a strip (their a priori whitened rows
        A (g, 3, K), L (g, 3)), with the per-axis normals of the rows for the batched solve."""
        K = A.shape[2]
        fit = self._weighted(A.reshape(-1, K), L.reshape(-1), np.ones(pairs.size, dtype=bool),
                             pairs, label, vc)
        At = A.transpose(1, 2, 0)  # (3, K, g)
        axes = (At @ A.transpose(1, 0, 2), (At @ L.T[..., None])[..., 0], (L * L).sum(axis=0))
        return replace(fit, axes=axes)

    def _choose_many(self, N: np.ndarray, sample: Normals) -> list[Parameterisation]:
        """:func:`~postcal.fit.selection.choose` of a priori normal matrices N (S, K, K)."""
        if self.cfg.estimation.params == "auto":
            return stacked_select_auto(N, self.setup.rows, self.f, self.setup.tolerance)
        return [choose(sample, self.setup)] * N.shape[0]

    def _choose_stacked(self, N: np.ndarray, ax: AxisNormals) -> list[Parameterisation]:
        """:func:`~postcal.fit.selection.choose` of the normal matrices N (S, K, K) (the
        automatic choice batched; a given list or the paper's nine are the same for all)."""
        setup = self.setup
        if self.cfg.estimation.params == "auto":
            return stacked_select_auto(N, setup.rows, self.f, setup.tolerance)
        one = choose(ax.normals(0), setup)
        return [one] * N.shape[0]

    # --- the snooping and the weights ----------------------------------------------------------

    def _snooped(self, idx: np.ndarray, label: str, record: bool,
                 hint: tuple[Parameterisation, np.ndarray | None] | None = None) -> Fit:
        """Normal equations of the tie pairs ``idx`` after data snooping (or robust weights),
        reweighted by variance components where the sd are not given; with the parameter set
        chosen where the snooping rejected nothing (it is still the choice for these normals).
        ``hint``: the parameter set already chosen for these pairs and the variance factors to
        start from (what :meth:`_stacked` found before its first test rejected a pair)."""
        Aw, lw = self.rows.design(idx)
        keep = ~self.rejected[idx]
        first = normals(Aw[np.repeat(keep, 3)], lw[np.repeat(keep, 3)])
        est = self.cfg.estimation
        param: Parameterisation | None
        if hint is not None:
            param = hint[0]
        else:
            param = choose(first, self.setup) if idx.size else None
        if param is None or not param.names:
            return Fit(first, first.n_obs, idx[keep])
        if est.robust != "none":
            return self._reweighted(idx, Aw, lw, param, keep, label)
        if self.rows.image is not None:
            return self._snooped_image(idx, Aw, lw, param, keep, label, record)
        estimated = variance_estimated(self.cfg) and keep.sum() * 3 > len(param.names) + 2
        comp = np.tile([0, 0, 1], idx.size) if estimated else None  # DX, DY: xy; DZ: z
        if not est.snooping:
            vc = None
            if comp is not None:  # estimated
                rows = np.repeat(keep, 3)
                vc = pair_components(Aw[rows], lw[rows], param, self.f, est.rank_tolerance,
                                     comp[rows], 2)
            return self._weighted(Aw, lw, keep, idx, label, vc)
        # with the sd not given the components are estimated inside the snooping, before the
        # first test and again after rejections: a wrong ratio of the planimetric and height
        # sd would otherwise flag the pairs of the worse-fitting component
        res = snoop(Aw, lw, param, self.f, est.rank_tolerance, est.snooping_alpha, keep,
                    eligible=~self.tested[idx], components=comp, n_components=2,
                    start=(hint[1] if hint is not None and hint[1] is not None else self._start())
                    if estimated else None)
        self._record(res, idx, label, record)
        fit = self._weighted(Aw, lw, res.keep, idx, label, res.components)
        return fit if res.rejected else replace(fit, param=param)

    def _record(self, res: Snooping, idx: np.ndarray, label: str, record: bool) -> None:
        """What a snooping of the pairs ``idx`` found: its pairs tested, its blunders, and (for
        the solution that ``record``s it) the reliability."""
        self.tested[idx] = True
        for g, w, v, r in res.rejected:
            self._reject(int(idx[g]), self._blunder(int(idx[g]), w, v, r, label))
        if record and res.sigma0:
            self.reliability = reliability(self.rows.sd, idx, res, self.cfg.estimation.snooping_alpha)

    def _image_mask(self) -> np.ndarray:
        """Which of the components xy, z, image are estimated (the model sd as now: both where
        either is not given)."""
        m = self.cfg.model
        noise = self.rows.image
        model = m.sd_xy is None or m.sd_z is None
        return np.array([model, model, noise is not None and noise.estimated])

    def _snooped_image(self, idx: np.ndarray, Aw: np.ndarray, lw: np.ndarray,
                       param: Parameterisation, keep: np.ndarray, label: str,
                       record: bool) -> Fit:
        """:meth:`_snooped` where image noise is modelled: the rows are whitened pair by pair
        (:class:`~postcal.fit.fitter.PairNoise`); with the sd not given the components xy, z
        and image are estimated inside the snooping (estimate, test, re-estimate) with the 3 x 3
        pair blocks (:func:`~postcal.stats.components.estimate_pair_components`); a component
        that is not significant is held at its floor block-wide only (in a strip of a few dozen
        pairs a real component can miss the test, and held at its floor it would weight its
        rows a hundred times too much)."""
        est = self.cfg.estimation
        noise = self.rows.image
        assert noise is not None
        mask = self._image_mask()
        estimated = bool(mask.any()) and keep.sum() * 3 > len(param.names) + 3
        V = noise.components(idx) if estimated else None
        if not est.snooping:
            pc = None
            if V is not None:
                rows = np.repeat(keep, 3)
                pc = estimate_pair_components(Aw[rows], lw[rows], V[:, keep], param, self.f,
                                              est.rank_tolerance, mask, noise.floor,
                                              start=self._pooled_image(), hold=label == "block")
            return self._weighted_image(Aw, lw, keep, idx, label, pc, V)
        res = snoop(Aw, lw, param, self.f, est.rank_tolerance, est.snooping_alpha, keep,
                    eligible=~self.tested[idx], pair_cov=V, pair_estimate=mask,
                    pair_floor=noise.floor, pair_hold=label == "block",
                    start=self._pooled_image() if estimated else None)
        self._record(res, idx, label, record)
        fit = self._weighted_image(Aw, lw, res.keep, idx, label, res.pair_components, V)
        return fit if res.rejected else replace(fit, param=param)

    def _weighted_image(self, Aw: np.ndarray, lw: np.ndarray, keep: np.ndarray, idx: np.ndarray,
                        label: str, pc: Components | None, V: np.ndarray | None) -> Fit:
        """Normal equations of the kept pairs whitened with the estimated pair covariances
        (the a priori normals kept as N_rank)."""
        rows = np.repeat(keep, 3)
        Ak, lk = Aw[rows], lw[rows]
        if pc is None or V is None:
            neq = normals(Ak, lk)
            return Fit(neq, neq.n_obs, idx[keep])
        self.components[label] = self._components_image(pc)
        if label != "block":
            self.split_image[label] = (idx[keep], pc)
            self._pool_image += np.array([pc.variance * pc.share, pc.share])
        F, _ = pair_whitening(V[:, keep], pc.variance)
        A, l = whiten_pairs(F, Ak, lk)
        neq = replace(normals(A, l), N_rank=Ak.T @ Ak)
        return Fit(neq, neq.n_obs, idx[keep])

    def _pooled_image(self) -> np.ndarray | None:
        """The factors xy, z, image pooled over the strips done so far:
        sum_s s_k r_sk / sum_s r_sk with r_sk = s_k tr(R U_k) the redundancy share."""
        if not self.split_image:
            return None
        pooled: np.ndarray = np.where(self._pool_image[1] > 0, self._pool_image[0] / np.maximum(
            self._pool_image[1], 1e-300), 1.0)
        return pooled

    def _congruency_image(self, strip_neq: dict[int, Normals], labels: dict[int, str],
                          have: list[str]) -> dict[int, Normals]:
        """:meth:`congruency_normals` with image noise: each strip's kept pairs whitened with
        the pooled factors of the three components."""
        s2 = self._pooled_image()
        noise = self.rows.image
        if s2 is None or noise is None or not have or any(lab not in self.split_image
                                                          for lab in have):
            return strip_neq
        sd = self.rows.sd / np.sqrt(2)
        red = self._pool_image[1]
        self.components["congruency"] = component_records(
            Components(s2, red, estimated=self._image_mask()), "pooled", (sd[0], sd[2]),
            image=(noise.sigma_t, self.f), pooled_from="the strip-wise solutions")[0]
        out = dict(strip_neq)
        for s, lab in labels.items():
            if lab in self.split_image:
                pairs = self.split_image[lab][0]
                Ak, lk = self.rows.design(pairs)
                F, _ = pair_whitening(noise.components(pairs), s2)
                A, l = whiten_pairs(F, Ak, lk)
                out[s] = replace(normals(A, l), N_rank=Ak.T @ Ak)
        return out

    def _components_image(self, pc: Components) -> ComponentsRecord:
        """The report of the components xy, z, image of one solution."""
        noise = self.rows.image
        assert noise is not None
        sd = self.rows.sd / np.sqrt(2)
        return component_records(pc, "direct", (sd[0], sd[2]), truncation(self.cfg, "direct"),
                                 image=(noise.sigma_t, self.f))[0]

    def _reject(self, pair: int, blunder: Blunder) -> None:
        self.rejected[pair] = True
        self.rejected_order.append(pair)
        self.blunders.append(blunder)

    @staticmethod
    def _factor(vc: Components | None) -> np.ndarray:
        """Weight factor 1/s_c of the rows DX, DY, DZ (ones without components)."""
        return np.ones(3) if vc is None else 1.0 / vc.factor[[0, 0, 1]]

    def _weighted(self, Aw: np.ndarray, lw: np.ndarray, keep: np.ndarray, idx: np.ndarray,
                  label: str, vc: Components | None) -> Fit:
        """Normal equations of the kept pairs, reweighted by the variance components of the
        planimetric and height discrepancies where they were estimated (the a priori normals
        kept as N_rank: estimability does not depend on the estimated factors)."""
        rows = np.repeat(keep, 3)
        Aw, lw = Aw[rows], lw[rows]
        if vc is None:
            neq = normals(Aw, lw)
            return Fit(neq, neq.n_obs, idx[keep])
        self.components[label] = self._components(vc)
        z = np.tile([False, False, True], lw.size // 3)
        if label != "block":
            self.split[label] = (normals(Aw[~z], lw[~z]), normals(Aw[z], lw[z]), vc)
            self._add_pool(label, vc)  # running sums
        w = np.tile(self._factor(vc), lw.size // 3)
        neq = replace(normals(Aw * w[:, None], lw * w), N_rank=Aw.T @ Aw)
        return Fit(neq, neq.n_obs, idx[keep])

    def _components_many(self, s2: np.ndarray, red: np.ndarray) -> list[ComponentsRecord]:
        """:meth:`_components` of many solutions at once (factors s2 (S, 2), redundancies
        (S, 2)), the same numbers by array operations."""
        sd = self.rows.sd / np.sqrt(2)
        return component_records(Components(s2, red), "direct", (sd[0], sd[2]),
                                 truncation(self.cfg, "direct"))

    def _components(self, vc: Components) -> ComponentsRecord:
        """The report of the variance components of one solution."""
        sd = self.rows.sd / np.sqrt(2)  # a priori sd of one model coordinate (start values)
        return component_records(vc, "direct", (sd[0], sd[2]), truncation(self.cfg, "direct"))[0]

    def _reweighted(self, idx: np.ndarray, Aw: np.ndarray, lw: np.ndarray,
                    param: Parameterisation, keep: np.ndarray, label: str) -> Fit:
        """Robust IRLS: pairs whose weight falls below 0.1 are reported as blunders."""
        est = self.cfg.estimation
        w, s0 = robust_weights(Aw, lw, param, self.f, est.rank_tolerance, est.robust, keep)
        wp = w.reshape(-1, 3)
        sw = np.sqrt(w)
        neq = normals(Aw * sw[:, None], lw * sw)
        v = (lw - Aw @ self.setup.solve(neq, param).base_values).reshape(-1, 3)
        for g in np.flatnonzero(keep & (wp.min(axis=1) < 0.1)):
            if not self.rejected[idx[g]]:
                self._reject(int(idx[g]), self._blunder(
                    int(idx[g]), float(np.abs(v[g]).max() / s0), v[g], wp[g],
                    label + f" ({est.robust}: weights)"))
        return Fit(neq, int((w > 0).sum()), idx[(wp > 0).all(axis=1)])

    def _blunder(self, pair: int, w: float, v: np.ndarray, r: np.ndarray,
                 label: str) -> Blunder:
        a, b = self.pairs.row_a[pair], self.pairs.row_b[pair]
        blk = self.blk
        res, red = self.rows.unwhiten(np.array([pair]), v[None, :])[0], r
        return Blunder(str(blk.point_ids[blk.row_point[a]]),
                       (str(blk.model_ids[blk.row_model[a]]), str(blk.model_ids[blk.row_model[b]])),
                       (float(res[0]), float(res[1]), float(res[2])), float(w),
                       (float(red[0]), float(red[1]), float(red[2])), label)

    def _add_pool(self, label: str, vc: Components) -> None:
        """Strip ``label``'s terms of the pooled sums (kept for strip order while the strips
        are solved together)."""
        term = np.array([vc.variance * vc.redundancy, vc.redundancy])
        if self._terms is None:
            self._pool += term
        else:
            self._terms[label] = term

    def _start(self) -> np.ndarray | None:
        """Starting variance factors: pooled from the strips done so far (only the iterations
        needed depend on the start, not the converged components)."""
        return self._pooled()

    def _pooled(self) -> np.ndarray | None:
        """Variance factors pooled over the strip solutions: sum s_sc^2 r_sc / sum r_sc."""
        if not self.split:
            return None
        pooled: np.ndarray = self._pool[0] / np.maximum(self._pool[1], 1e-300)
        return pooled

