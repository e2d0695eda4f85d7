"""The rigorous fitter: the deformation parameters estimated with the independent-model
adjustment (docs/method.md section 6), unbiased after a block adjustment.

Blunders are screened first by the direct fitter's data snooping (:mod:`postcal.fit.direct`);
the variance components of the model coordinates are estimated block-wide where the
configuration leaves their sd null; the corrected block is re-adjusted for the report.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..adjustment import control_tests, variance
from ..adjustment.adjust import (
    Observations,
    State,
    control_map,
    observations,
    rebase,
    strip_observations,
    warm_state,
)
from ..adjustment.geometry_checks import named, not_converged
from ..adjustment.hinges import find_hinges
from ..adjustment.iteration import Iterated, iterate
from ..adjustment.normals import Reduced, reduce
from ..adjustment.photo_noise import formed_from_photos, photo_noise, photo_normals
from ..adjustment.result import adjust_result
from ..adjustment.stochastic import exact_covariances, image_noise
from ..config import START_IMAGE_SD, Config, model_sd
from ..core.block import KIND_PC, Block, Control, listing, plural
from ..core.design import TiePairs
from ..core.geometry import Geometry
from ..errors import ComputationError, SingularModels
from ..linalg.factors import record_adjustment
from ..results.adjust_result import AdjustResult
from ..results.control import ControlTests
from ..results.messages import Diagnostic, Note
from ..results.records import Blunder, ComponentsRecord
from ..stats.components import Components, records
from ..stats.normals import Normals, eliminate
from .direct import Direct
from .fitter import Findings, Fit, Rows
from .selection import Setup, choose

__all__ = ["COMPONENT_MODELS", "Rigorous"]

COMPONENT_MODELS = 100  # models of the sub-block that estimates the variance components
PHOTO_RUN = 10  # consecutive models of a strip in one photo-level covariance block


class Rigorous:
    """Normal equations of the self-calibrating independent-model adjustment (docs/method.md s. 6):
    models and points eliminated, the deformation parameters left.  Strip-wise: each strip
    adjusted on its own (its control, or a free datum); block-wide: the whole block with one
    parameter set for the strips in ``used``."""

    def __init__(self, block: Block, control: Control | None, cfg: Config, J_active: np.ndarray,
                 geom: Geometry, rows: Rows, pairs: TiePairs, unconverged: bool = False) -> None:
        self.block, self.cfg = block, cfg
        self.keep_unconverged = unconverged  # False: an adjustment that does not converge stops the solve
        self.rows, self.pairs = rows, pairs  # the tie pairs, for the blunder screening
        self.ctrl, self.check, datum = control_map(block, control, cfg.adjustment)
        self.control_source = control.source if control is not None else ""
        self.control_tests: ControlTests | None = None
        self.unconverged: list[str] = []  # the adjustments that did not converge, said
        self.diagnostics: list[Diagnostic] = list(datum)  # what it found unusual, in order
        # what a free datum needs to hold the hinges of the block (postcal.adjustment.hinges)
        self._hinge_info = {"model_strip": block.model_strip, "ground": block.kind != KIND_PC}
        self.J = np.zeros((block.kind.size,) + J_active.shape[1:])
        self.J[block.kind != KIND_PC] = J_active
        self.row_strip = block.model_strip[block.row_model]
        self.before: AdjustResult | None = None  # AdjustResult of the input (plain adjustment)
        self.excluded = np.zeros(block.kind.size, dtype=bool)  # rows of screened-out blunders
        self.blunders: list[Blunder] = []
        self.f = geom.focal_length
        self.geom = geom
        self.height = float(np.median(np.abs(geom.h[geom.active]))) if geom.active.any() else 1.0
        self.exact_sd = 1e-6 * self.height  # sd of a projection centre (1.5 mm at 1,500 m)
        image_sd = cfg.camera.image_sd
        self.noise = (None if image_sd == 0 else
                      image_noise(geom, block.row_model, block.n_models, cfg.model.y_convention))
        if self.noise is not None and not self.noise.usable.any():
            self.noise = None  # no model has an overdetermined relative orientation
        # a block formed from one measurement per photo and point (postcal form): the models
        # that share a photo share its image noise (postcal.adjustment.photo_noise)
        self.photos = (photo_noise(block, geom, cfg.model.y_convention)
                       if self.noise is not None and formed_from_photos(block) else None)
        sd_xy, sd_z = model_sd(cfg)
        sigma_t = 0.0 if self.noise is None else (image_sd or START_IMAGE_SD) / self.f
        self.sd = (sd_xy, sd_z, sigma_t)  # the rows' sd: given or starting, then estimated
        # the a priori sd (given or starting, never estimated): what is estimable is decided on
        # the normal equations with these weights and the model-level image noise, so that the
        # parameter set depends on the geometry and the control alone (not on the noise of the
        # run, the estimated variance components or the photo-level model)
        self.apriori = self.sd
        self.comp: Components | None = None  # the estimated variance components
        self.components: dict[str, ComponentsRecord] = {}
        self.state: State | None = None  # converged state of the whole block: a warm start (same rows)
        # the self-calibrating adjustment of the whole block with the final control (that of
        # the control test, or made for the strips' warm start): the block solution reuses it
        self._block_fit: tuple[Observations, State, Reduced] | None = None
        self._plain_fit: tuple[Observations, State] | None = None  # the plain adjustment of the input

    def _observations(self, rows: np.ndarray, sd: tuple[float, float, float] | None = None,
                      block: Block | None = None) -> Observations:
        sd_xy, sd_z, sigma_t = sd or self.sd
        xyz = (block or self.block).xyz
        # the projection centres are fixed points of their model's frame: no error of their own
        return observations(xyz, self.block.row_model, self.block.row_point, rows, self.ctrl,
                            (sd_xy, sd_z), self.noise, sigma_t,
                            exact=self.block.kind == KIND_PC, exact_sd=self.exact_sd,
                            **self._hinge_info)

    def _ranked(self, neq: Normals, obs: Observations, state: State, G: np.ndarray) -> Normals:
        """``neq`` with the normal matrix that decides what is estimable (:attr:`Normals.N_rank`):
        that of the same adjustment at ``state`` with the a priori weights and the model-level
        image noise, where ``neq`` has others (estimated variance components, or the
        photo-level model): the parameter set is then the same for every noise realisation."""
        if self._apriori_weights:
            return neq
        return replace(neq, N_rank=self._apriori_reduced(obs, state, G).normals.N)

    @property
    def _apriori_weights(self) -> bool:
        """True where the normal equations are made with the a priori weights."""
        return self.sd == self.apriori and self.photos is None

    def _apriori_reduced(self, obs: Observations, state: State, G: np.ndarray) -> Reduced:
        """The reduced system of the rows of ``obs`` at ``state`` with the a priori sd (one
        factorisation, no iteration: the linearisation point moves the singular values by
        the order of the deformation, 1e-4, far below any rank decision)."""
        b = self.block
        sd_xy, sd_z, sigma_t = self.apriori
        if obs.datum == "strips":
            prior = strip_observations(b.xyz, b.row_model, b.row_point, obs.rows, self.ctrl,
                                       (sd_xy, sd_z), b.model_strip, self.noise, sigma_t,
                                       exact=b.kind == KIND_PC, exact_sd=self.exact_sd)
        else:
            prior = self._observations(obs.rows, self.apriori)
        red = reduce(prior, state, G, hinges=find_hinges(prior))
        what = "the strips" if obs.datum == "strips" else "the block" if \
            np.unique(self.row_strip[obs.rows]).size > 1 else \
            f"strip {self.block.strip_ids[self.row_strip[obs.rows[0]]]}"
        record_adjustment(f"the a priori normals of {what} (estimability)", 1, 0)
        return red

    def estimate_variance(self) -> None:
        """Variance components of the model coordinates (those whose sd the configuration
        leaves null), block-wide with one parameter set, before the strip solutions."""
        cfg, start = self.cfg, self.sd
        estimate = (cfg.model.sd_xy is None, cfg.model.sd_z is None,
                    cfg.camera.image_sd is None and self.noise is not None)
        if not any(estimate):
            return
        every = np.flatnonzero(~self.excluded)
        sub = self._component_rows(every)
        # the linearisation point: the adjustment with the starting components
        rows = sub
        obs = self._observations(rows)
        G = self.J[obs.rows]
        done = self._iterate(obs, None, G, "the adjustment of the variance sub-block")
        state, red = done.state, done.red
        # the deformation columns the sub-block can estimate (as the solutions choose them): a
        # direction it cannot would fit noise through the weak remainder of its column
        param = choose(red.normals, Setup(self.cfg, self.f))
        G = np.einsum("nik,kj->nij", G, param.T)
        plain = observations(self.block.xyz, self.block.row_model, self.block.row_point, rows,
                             self.ctrl, (1.0, 1.0))
        if self.photos is None:
            blocks = exact_covariances(self.geom, self.block.row_model, plain.rows,
                                       cfg.model.y_convention)
        else:  # the models of a strip share photos: one covariance per run of models
            blocks = self._photo_blocks(plain.rows)
        b = self.block  # the probes drawn per model and point id: the file's order does not count
        ids = (b.model_ids[np.unique(b.row_model[plain.rows])], b.point_ids[plain.point_ids])
        self.comp = variance.estimate(
            plain, state, G, blocks, start, estimate, ids=ids,
            exact=self.block.kind[plain.rows] == KIND_PC, exact_sd=self.exact_sd,
            # noise-free data would drive the sd to zero: 1e-6 of the flying height (1.5 mm at
            # 1,500 m) for a model coordinate, 0.2 um for an image coordinate
            floor=(1e-6 * self.height, 1e-6 * self.height, 2e-4 / self.f))
        if rows.size == every.size:
            self.state = state  # the whole block: a warm start for the block solution
        s = self.comp.factor
        self.sd = (float(s[0]), float(s[1]), float(s[2]))
        image = self.noise is not None
        self.components["block"] = records(
            self.comp, "rigorous", start=start, image=(1.0, self.f) if image else None,
            method="BIQUE (REML) with the exact covariance of the image noise per model"
            if self.photos is None else "BIQUE (REML) with the covariance of the image noise of the "
            f"photo measurements (runs of {PHOTO_RUN} models of a strip)")[0]

    def _photo_blocks(self, rows: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """The photo-level covariance of ``rows`` (per unit sigma_t^2) as dense blocks of
        PHOTO_RUN consecutive models of a strip: [(positions into ``rows``, covariance), ...].
        Consecutive models share a photo; the correlation of the two models at the boundary of
        two runs is left out (the cost of a block grows with the cube of its rows)."""
        assert self.photos is not None
        b = self.block
        model = b.row_model[rows]
        first = np.searchsorted(b.model_strip, b.model_strip)  # first model of each model's strip
        run = b.model_strip.astype(np.int64) * b.n_models + (np.arange(b.n_models) - first) // PHOTO_RUN
        key = run[model]
        out = []
        for k in np.unique(key):
            pos = np.flatnonzero(key == k)
            out.append((pos, self.photos.covariance(rows[pos]).toarray()))
        return out

    def _component_rows(self, rows: np.ndarray) -> np.ndarray:
        """The rows on which the variance components are estimated: the whole block, or for
        large blocks a corner of it of about COMPONENT_MODELS models: in each of the first
        strips (at least two where there are two) the models nearest to the start of the first
        strip along its flight line (a sub-block of that size has a redundancy of a thousand and
        more: the components to a few %, at a fixed cost; the exact covariance is dense per
        model, so its cost grows faster than the models).

        The corner is chosen on the ground, not in file order: with alternate flight
        directions the first models of the second strip lie at the other end of the block, and
        two half strips joined by the few ties at the middle of the block make a hinge whose
        adjustment does not converge."""
        b = self.block
        if b.n_models <= COMPONENT_MODELS:
            return rows
        per_strip = np.bincount(b.model_strip, minlength=b.n_strips)
        n_strips = int(min(b.n_strips, max(2, round(COMPONENT_MODELS / max(np.median(per_strip), 1)))))
        length = int(np.ceil(COMPONENT_MODELS / n_strips))
        cnt = np.maximum(np.bincount(b.row_model, minlength=b.n_models), 1)
        centre = np.column_stack([np.bincount(b.row_model, b.xyz[:, i], b.n_models)
                                  for i in range(2)]) / cnt[:, None]
        first = np.flatnonzero(b.model_strip == 0)
        axis = centre[first[-1]] - centre[first[0]]
        axis = axis / max(float(np.hypot(*axis)), 1e-9)
        along = np.abs((centre - centre[first[0]]) @ axis)  # distance from the corner along the line
        chosen = np.zeros(b.n_models, dtype=bool)
        for s in range(n_strips):
            mine = np.flatnonzero(b.model_strip == s)
            chosen[mine[np.argsort(along[mine], kind="stable")[:length]]] = True
        sub: np.ndarray = rows[chosen[b.row_model[rows]]]
        return sub

    def plain(self, block: Block) -> AdjustResult:
        """The plain independent-model adjustment (a similarity per model, independent model
        coordinates with the configured sd, or their starting values) that a user runs before
        and after the correction: the numbers the re-adjustment will show."""
        rows = np.flatnonzero(~self.excluded)
        obs = observations(block.xyz, block.row_model, block.row_point, rows, self.ctrl,
                           model_sd(self.cfg), **self._hinge_info)
        if block is self.block:  # from the self-calibrating solution
            warm = None if self.state is None else replace(self.state, z=None)
        elif self._plain_fit is not None:  # the corrected block: from the input's
            src, state = self._plain_fit
            bm = obs.block_models(block.row_model)
            warm = warm_state(obs, bm, obs.block_points, src, src.block_models(block.row_model),
                              src.block_points, state)
        else:
            warm = None
        what = "input" if block is self.block else "corrected block"
        done = self._iterate(obs, warm, None, f"the plain adjustment of the {what}")
        if block is self.block:
            self._plain_fit = (obs, done.state)
        return adjust_result(block, obs, done.state, done.red, done.iterations, done.converged,
                             self.ctrl, self.check)

    # --- the Fitter interface -------------------------------------------------------------

    def prepare(self) -> None:
        """Blunders screened out, then the variance components estimated."""
        self.screen(self.rows, self.pairs, self.f)
        self.estimate_variance()
        self.test_control()

    def test_control(self) -> None:
        """Data snooping of the control (:mod:`postcal.adjustment.control_tests`) in the self-calibrating
        adjustment of the whole block; a rejected point leaves the datum of every solution."""
        est = self.cfg.estimation
        if not self.ctrl or not est.snooping:
            return
        rows = np.flatnonzero(~self.excluded)
        setup, c = Setup(self.cfg, self.f), self.sd
        made: list[tuple[Observations, State]] = []  # the adjustments of the test

        def fit(ctrl: dict[int, tuple[np.ndarray, np.ndarray]]) -> control_tests.Fitted:
            obs = observations(self.block.xyz, self.block.row_model, self.block.row_point, rows,
                               ctrl, (c[0], c[1]), self.noise, c[2],
                               exact=self.block.kind == KIND_PC, exact_sd=self.exact_sd,
                               **self._hinge_info)
            warm = None
            if made:  # the control left (after rejections): from the adjustment with all of it
                src, state = made[-1]
                b = self.block
                warm = warm_state(obs, obs.block_models(b.row_model), obs.block_points, src,
                                  src.block_models(b.row_model), src.block_points, state)
            elif self.state is not None and self.state.X.shape[0] == obs.point_ids.size:
                warm = self.state
            done = self._iterate(obs, warm, self.J[obs.rows], "the adjustment of the control test")
            made.append((obs, done.state))
            red = done.red
            param = choose(red.normals, setup)
            return control_tests.Fitted(obs, done.state, red, setup.solve(red.normals, param)
                                        if param.names else None, done.converged)

        self.ctrl, self.control_tests, last = control_tests.snoop_control(
            fit, self.ctrl, self.block, self.control_source, est.snooping_alpha,
            "self-calibrating")
        self.diagnostics += self.control_tests.diagnostics
        self.state = last.state  # the warm start (without the rejected points)
        if last.converged:  # the adjustment with the final control: the block solution's
            self._block_fit = (last.obs, last.state, last.red)

    def _block_adjustment(self) -> tuple[Observations, State, Reduced]:
        """The self-calibrating adjustment of the whole block (every row not screened out, the
        final control), made once: the block solution, and the warm start of the strips."""
        if self._block_fit is None:
            rows = np.flatnonzero(~self.excluded)
            obs = self._observations(rows)
            warm = self.state if self.state is not None and \
                self.state.X.shape[0] == obs.point_ids.size else None
            done = self._iterate(obs, warm, self.J[obs.rows], "the adjustment of the block")
            self._block_fit = (obs, done.state, done.red)
            self.state = done.state
        return self._block_fit

    def strip_fits(self) -> list[Fit] | None:
        """The strips adjusted together: one system, block-diagonal by strip, each strip with
        its own datum (its control, or its first model held), one factorisation per iteration
        for all of them and the normal equations of every strip from one solve of K + 1
        columns.  None where the block is formed from photo measurements (the photo-level
        normals are made strip by strip)."""
        if self.photos is not None:
            return None
        rows = np.flatnonzero(~self.excluded)
        b = self.block
        sd_xy, sd_z, sigma_t = self.sd
        obs = strip_observations(b.xyz, b.row_model, b.row_point, rows, self.ctrl, (sd_xy, sd_z),
                                 b.model_strip, self.noise, sigma_t, exact=b.kind == KIND_PC,
                                 exact_sd=self.exact_sd)
        bobs, bstate, _ = self._block_adjustment()
        warm = warm_state(obs, obs.block_models(b.row_model), obs.block_points, bobs,
                          bobs.block_models(b.row_model), bobs.block_points, bstate)
        assert obs.strip is not None and obs.held_models is not None
        point_strip = np.zeros(obs.point_ids.size, dtype=np.int64)
        point_strip[obs.point] = obs.strip[obs.model]
        for k in obs.held_models.tolist():  # each free strip where its own datum puts it
            s = obs.strip[k]
            rebase(warm, obs, np.flatnonzero(obs.strip == s), np.flatnonzero(point_strip == s), k)
        done = self._iterate(obs, warm, self.J[obs.rows], "the adjustment of the strips")
        neqs = done.red.group_normals()
        if not self._apriori_weights:
            prior = self._apriori_reduced(obs, done.state, self.J[obs.rows]).group_normals()
            neqs = [replace(n, N_rank=p.N) for n, p in zip(neqs, prior)]
        strip_rows = np.bincount(self.row_strip[obs.rows], minlength=b.n_strips)
        gp = np.zeros(obs.point_ids.size, dtype=np.int64)
        gp[obs.point] = obs.strip[obs.model] if obs.strip is not None else 0
        ctrl = np.bincount(gp, (obs.ctrl_w > 0).sum(axis=1), b.n_strips).astype(int)
        fits = []
        for s in range(b.n_strips):
            part = self.rows.strip_slice(s)
            n_obs = 3 * int(strip_rows[s]) + int(ctrl[s])
            fits.append(Fit(neqs[s], n_obs, np.arange(part.start, part.stop)))
        return fits

    def strip_normals(self, s: int, part: slice) -> Fit:
        neq, n_obs, _ = self._reduce(np.flatnonzero(self.row_strip == s))
        return Fit(neq, n_obs, np.arange(part.start, part.stop))

    def congruency_normals(self, strip_neq: dict[int, Normals]) -> dict[int, Normals]:
        """The strips' normal equations as they are (one weighting for all strips already)."""
        return strip_neq

    @staticmethod
    def _own_columns(G: np.ndarray, strip: np.ndarray, apply: np.ndarray) -> np.ndarray:
        """The deformation columns of the rows of strips ``strip`` where each strip takes
        ``apply`` (1 the block-wide parameters; 0 left out of them): after the K block-wide
        columns (G scaled by ``apply``) K more for each strip left out, its own parameters.

        A strip left out of the block-wide solution (not congruent with the rest) keeps its
        rows in the adjustment that ties its neighbours, but deformed by its own parameters
        (eliminated as nuisance, :func:`~postcal.stats.normals.eliminate`): held undeformed it
        would act as an undeformed reference and make block-wide parameters estimable that
        the congruent strips alone do not determine (a free datum's phi2)."""
        own = np.flatnonzero(apply == 0)
        own = own[np.isin(own, np.unique(strip))]
        cols = [G * apply[strip][:, None, None]]
        cols += [G * (strip == s)[:, None, None] for s in own]
        return np.concatenate(cols, axis=2)

    def block_normals(self, used: np.ndarray, pairs: np.ndarray) -> Fit:
        neq, n_obs, plain = self._reduce(np.arange(self.block.kind.size), used.astype(float))
        self.before = self.plain(self.block)
        return Fit(neq, n_obs, pairs)

    @property
    def variance_estimated(self) -> bool:
        """True where the variance components were estimated from these data."""
        return self.comp is not None and bool(self.comp.estimated_names)

    def readjust(self, block: Block) -> AdjustResult:
        """The corrected ``block`` adjusted plainly: what the re-adjustment will show."""
        return self.plain(block)

    def findings(self) -> Findings:
        return Findings(tuple(self.blunders), None, self.before, self.components or None,
                        self.control_tests, tuple(self.unconverged), tuple(self.diagnostics),
                        self._hinge_notes())

    def _hinge_notes(self) -> tuple[Note, ...]:
        """The hinges that the free datum of the block adjustment held, in words."""
        if self._block_fit is None:
            return ()
        obs = self._block_fit[0]
        hinges = find_hinges(obs)
        if not hinges:
            return ()
        ids = self.block.strip_ids[np.unique(self.block.model_strip[obs.block_models(
            self.block.row_model)])]
        far = sorted({str(ids[h.far]) for h in hinges}, key=lambda s: list(map(str, ids)).index(s))
        one = len(hinges) == 1
        return (Note("datum.hinges", f"datum: free, and {plural(len(hinges), 'strip junction')} "
                     f"tied by one line of points{'' if one else ' each'} (the roll of the "
                     "strips beyond it about that line is not determined by the data): each roll "
                     f"held at the block's own coordinates ({'strip' if len(far) == 1 else 'strips'}"
                     f" {listing(far)} beyond {'its line' if one else 'their lines'}); height control "
                     "on both sides of the junctions ({control}) would determine them"),)

    # --- the steps ----------------------------------------------------------------------------

    def screen(self, rows_: Rows, pairs: TiePairs, f: float) -> None:
        """Blunders first: data snooping (or robust weights) of the tie-pair discrepancies, as in
        the direct method; both model points of a rejected pair leave the adjustment.  (The
        direct fit's parameters are biased after an adjustment, its residuals are not: a gross
        error shows in them all the same.)"""
        est = self.cfg.estimation
        if not est.snooping and est.robust == "none":
            return
        direct = Direct(rows_, pairs, self.block, Setup(self.cfg, f))
        for s in range(self.block.n_strips):
            direct.strip_normals(s, slice(int(rows_.bounds[s]), int(rows_.bounds[s + 1])))
        everything = np.flatnonzero(rows_.same if est.pairs == "same-strip" else np.ones_like(rows_.same))
        direct.block_normals(np.ones(self.block.n_strips, dtype=bool), everything)
        bad = self._keep_models_tied(np.flatnonzero(direct.rejected), pairs)
        self.excluded[pairs.row_a[bad]] = True
        self.excluded[pairs.row_b[bad]] = True
        kept = set(bad.tolist())
        for b, pair in zip(direct.blunders, direct.rejected_order):
            note = " (tie-pair screening)" if pair in kept else \
                " (tie-pair screening; kept in the adjustment: its models need the point)"
            self.blunders.append(replace(b, found_in=b.found_in + note))

    def _keep_models_tied(self, bad: np.ndarray, pairs: TiePairs) -> np.ndarray:
        """Rejected pairs whose removal leaves every junction of two consecutive models of a
        strip with two shared points besides the projection centre; a pair whose removal
        would leave a junction hinged (the centre and the nadir point lie on one vertical: the
        strip's tail could turn about it) stays in: a gross error is better reported than a
        block that cannot be adjusted."""
        blk = self.block
        same = pairs.same_strip
        ma, mb = blk.row_model[pairs.row_a], blk.row_model[pairs.row_b]
        _, key = np.unique(ma * blk.n_models + mb, return_inverse=True)  # junction of each pair
        full = np.bincount(key[same], minlength=key.max() + 1 if key.size else 1)
        keep = same.copy()
        keep[bad] = False
        left = np.bincount(key[keep], minlength=full.size)
        restore = set()
        for j in np.flatnonzero((left < 2) & (full >= 2)):
            # restore the junction's last rejected pairs first (the weakest evidence)
            mine = [p for p in bad if same[p] and key[p] == j]
            restore.update(mine[::-1][:2 - left[j]])
        return np.array([p for p in bad if p not in restore], dtype=int)

    def _iterate(self, obs: Observations, warm: State | None, G: np.ndarray | None,
                 what: str) -> Iterated:
        """One adjustment to convergence, recorded for the report; one that does not converge
        stops the solve at once (:mod:`postcal.adjustment.geometry_checks` says why), unless
        unconverged results were asked for (then it is kept: never a result)."""
        a = self.cfg.adjustment
        try:
            done = iterate(obs, warm, a.max_iterations, a.convergence, G)
        except SingularModels as exc:  # named by id
            raise named(exc, self.block, obs) from None
        record_adjustment(what, done.factorisations, done.iterations)
        if not done.converged:
            msg = not_converged(what, done.iterations, self.block, obs, done.state, done.stalled)
            if not self.keep_unconverged:
                raise ComputationError.with_settings(
                    f"{self.block.source}: {msg}: nothing written; check these models (and the "
                    "control), or write it anyway with {unconverged}")
            if msg not in self.unconverged:
                self.unconverged.append(msg)
        return done

    def _reduce(self, rows: np.ndarray, apply: np.ndarray | None = None
                ) -> tuple[Normals, int, tuple[Observations, State, Reduced, int, bool]]:
        rows = rows[~self.excluded[rows]]
        every = rows.size == int((~self.excluded).sum())
        if every and (apply is None or bool(np.all(apply == 1))) and self.photos is None:
            obs, state, red = self._block_adjustment()  # made already: reused
            n_obs = 3 * obs.rows.size + int((obs.ctrl_w > 0).sum())
            return self._ranked(red.normals, obs, state, self.J[obs.rows]), n_obs, \
                (obs, state, red, 0, True)
        obs = self._observations(rows)
        G = self.J[obs.rows]
        K = G.shape[2]
        if apply is not None:
            G = self._own_columns(G, self.row_strip[obs.rows], apply)
        # the reduced system at the converged plain adjustment, with the deformation columns;
        # its Omega and redundancy (u = 0) are those of the plain adjustment
        warm = self.state if self.state is not None and self.state.X.shape[0] == \
            obs.point_ids.size and rows.size == int((~self.excluded).sum()) else None
        strips = np.unique(self.row_strip[obs.rows])
        label = (f"strip {self.block.strip_ids[strips[0]]}" if strips.size == 1 else "the block")
        done = self._iterate(obs, warm, G, f"the adjustment of {label}")
        state, red, it, converged = done.state, done.red, done.iterations, done.converged
        if warm is not None or self.state is None and rows.size == int((~self.excluded).sum()):
            self.state = state
        red0 = red
        n_obs = 3 * obs.rows.size + int((obs.ctrl_w > 0).sum())
        neq = red.normals
        if self.photos is not None:
            c = self.sd
            neq = photo_normals(obs, state, G, self.photos, c[2], (c[0], c[1]),
                                self.block.kind[obs.rows] == KIND_PC, self.exact_sd)
        # the left-out strips' own parameters eliminated (their redundancy leaves neq.n_obs)
        neq = eliminate(self._ranked(neq, obs, state, G), K)
        return neq, n_obs, (obs, state, red0, it, converged)
