"""The interface of the two fitters, and the tie-pair rows they share.

A fitter turns the tie pairs of a strip, or of the strips used block-wide, into normal equations
of the deformation parameters (:class:`Fit`); :func:`postcal.fit.solve.solve` chooses and solves
the parameters from them the same way for both methods.  :class:`Fitter` is everything ``solve``
asks of a fitter (it looks at no other attribute and no class): :class:`~postcal.fit.direct.Direct`
and :class:`~postcal.fit.rigorous.Rigorous` implement it; what a fitter found besides the normal
equations it gives as one record (:class:`Findings`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from ..adjustment.stochastic import image_noise
from ..config import START_IMAGE_SD, Config, model_sd
from ..core.block import KIND_PC, Block
from ..core.design import TiePairs, ground_jacobian, pair_discrepancies, pair_rows, tie_pairs
from ..core.geometry import Geometry
from ..core.parameters import Parameterisation
from ..results.adjust_result import AdjustResult
from ..results.control import ControlTests
from ..results.messages import Diagnostic, Note
from ..results.records import Blunder, ComponentsRecord, Reliability
from ..stats.normals import Normals, gather, normals
from ..stats.snooping import snoop
from ..stats.whitening import cholesky3, inverse_lower3
from .selection import Setup, choose

__all__ = ["Findings", "Fit", "Fitter", "PairNoise", "Rows", "tie_rows"]


@dataclass(frozen=True)
class PairNoise:
    """The image noise of the tie pairs, where it is modelled: each pair's 3 x 3 covariance
    relative to the sd whitening (DX, DY, DZ divided by ``Rows.sd``),

        Sigma_p = s_xy diag(1, 1, 0) + s_z diag(0, 0, 1) + s_image G_p,
        G_p = sigma_t^2 (C_a + C_b) / (sd sd^T),

    with C the marginal image-noise covariance of each of its two model points (the independent
    part and the share of the model's RO error, :mod:`postcal.adjustment.stochastic`) and s = 1 a priori.
    The RO error of a model is common to all its points, so the pairs of one model are
    correlated; the pair tests neglect that correlation (each pair is whitened with its own
    3 x 3 block)."""

    G: np.ndarray  # (p, 3, 3) the image component per unit factor (sigma_t^2 at the start)
    chol: np.ndarray  # (p, 3, 3) Cholesky factor of the a priori Sigma_p (the whitening of Aw)
    sigma_t: float  # the a priori (or starting) tangent sd, image_sd / f
    estimated: bool  # camera.image_sd is null: its factor is estimated
    floor: np.ndarray  # (3,) floors of the factors xy, z, image (noise-free data)

    def components(self, idx: np.ndarray) -> np.ndarray:
        """V (3, g, 3, 3): the components xy, z, image of the pairs ``idx`` relative to the a
        priori whitened rows (their sum is the identity at s = 1)."""
        Li = inverse_lower3(self.chol[idx])
        g = idx.size
        V = np.zeros((3, g, 3, 3))
        V[0, :, 0, 0] = V[0, :, 1, 1] = 1.0
        V[1, :, 2, 2] = 1.0
        V[2] = self.G[idx]
        out: np.ndarray = Li[None] @ V @ Li.transpose(0, 2, 1)[None]
        return out


@dataclass(frozen=True)
class PairSource:
    """How the rows of tie pairs are made where they are not kept (:attr:`Rows.Aw` None): the
    design of the pairs (:func:`postcal.core.design.pair_rows`, the same numbers as kept) from
    the geometry, whitened by ``scale`` = 1 / sd per axis."""

    geom: Geometry
    block: Block
    y_convention: str
    pairs: TiePairs
    scale: np.ndarray  # (3,)

    def rows(self, which: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The sd-whitened rows (g, 3, K) of the pairs ``which``."""
        return pair_rows(self.geom, self.block, self.y_convention, self.pairs, self.scale,
                         which, out)


# the whitened design of the tie pairs is kept up to this size; a larger one (about 1.2 M
# pairs, 400,000 models) is made chunk by chunk where it is used (Rows.take): 0.9 GB at
# 1,000,000 models, which the memory target of such a block cannot hold
KEPT_DESIGN_BYTES = 320 * 2 ** 20


@dataclass(frozen=True)
class Rows:
    """Whitened observation rows of the tie pairs (3 per pair), grouped: the same-strip pairs of
    strip 0, of strip 1, ..., then the cross-strip pairs, so that each strip is one slice.

    The design is kept (``Aw``) or made where it is used from ``source`` (``Aw`` None, a large
    block): :meth:`design`, :meth:`take` and :meth:`window` give the rows either way, the
    same numbers."""

    Aw: np.ndarray | None  # (3p, K) whitened design in base parameters (None: see source)
    lw: np.ndarray  # (3p,) whitened discrepancies
    D: np.ndarray  # (p, 3) discrepancies, m
    sd: np.ndarray  # (3,) a priori sd of DX, DY, DZ, m (the whitening)
    strip: np.ndarray  # (p,) strip of the earlier model
    strip_b: np.ndarray  # (p,) strip of the later model
    same: np.ndarray  # (p,) same-strip pair
    bounds: np.ndarray  # (S + 1,) pairs of strip s are bounds[s]:bounds[s + 1]
    # the image noise of the pairs where it is modelled (Aw, lw then whitened pair by pair with
    # the Cholesky factor of each pair's covariance); None: the sd alone
    image: PairNoise | None = None
    source: PairSource | None = None  # how the rows are made where Aw is None

    @property
    def K(self) -> int:
        """Base parameters (columns of the design)."""
        if self.Aw is not None:
            return int(self.Aw.shape[1])
        assert self.source is not None
        return 5 + 2 * int(self.source.geom.y_nodes.size)

    def design3(self, which: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The whitened rows (g, 3, K) of the tie pairs ``which`` (``out``: where to make them,
        where they are not kept)."""
        if self.Aw is not None:
            rows: np.ndarray = self.Aw.reshape(-1, 3, self.K)[which]
            return rows
        assert self.source is not None
        A = self.source.rows(np.asarray(which), out)
        if self.image is not None:  # the pair-by-pair whitening of tie_rows
            A = inverse_lower3(self.image.chol[which]) @ A
        return A

    def design(self, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The whitened rows (3g, K) and discrepancies (3g,) of the tie pairs ``which``."""
        obs = (3 * np.asarray(which)[:, None] + np.arange(3)).ravel()
        return self.design3(which).reshape(-1, self.K), self.lw[obs]

    def take(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rows (c, m, 3, K), discrepancies (c, m, 3) and mask (c, m) of a padded piece of
        pairs ``index`` (-1: padding, zero rows), as :func:`~postcal.stats.normals.gather`."""
        K, lw3 = self.K, self.lw.reshape(-1, 3)
        if self.Aw is not None:
            return gather(self.Aw.reshape(-1, 3, K), lw3, index)
        mask = index >= 0
        A = np.zeros(index.shape + (3, K))
        L = np.zeros(index.shape + (3,))
        A[mask] = self.design3(index[mask])
        L[mask] = lw3[index[mask]]
        return A, L, mask

    def window(self, start: int, stop: int) -> Callable[[np.ndarray], tuple[np.ndarray, ...]]:
        """:meth:`take` of pieces of the pairs ``start:stop`` only, their rows made once (or
        a view of those kept)."""
        K, lw3 = self.K, self.lw.reshape(-1, 3)[start:stop]
        A3 = (self.Aw.reshape(-1, 3, K)[start:stop] if self.Aw is not None
              else self.design3(np.arange(start, stop)))

        def take(index: np.ndarray) -> tuple[np.ndarray, ...]:
            return gather(A3, lw3, np.where(index >= 0, index - start, -1))

        return take

    def unwhiten(self, pairs: np.ndarray, vw: np.ndarray) -> np.ndarray:
        """Residuals (g, 3) of DX, DY, DZ in m from whitened ones of the ``pairs``."""
        v = vw if self.image is None else np.einsum("gij,gj->gi", self.image.chol[pairs], vw)
        out: np.ndarray = v * self.sd
        return out

    @property
    def image_estimated(self) -> bool:
        """The image component is estimated from these data."""
        return self.image is not None and self.image.estimated

    def strip_slice(self, s: int) -> slice:
        """The pairs of strip ``s`` (its same-strip pairs)."""
        return slice(int(self.bounds[s]), int(self.bounds[s + 1]))


def tie_rows(block: Block, geom: Geometry, cfg: Config, image: bool = True,
             jacobian: bool = True, kept: bool | None = None) -> tuple[Rows, np.ndarray | None, TiePairs]:
    """The whitened rows of the tie pairs, the ground Jacobian of the rows that are not
    projection centres (``jacobian``; None without: the direct method needs it only for the
    correction, :func:`postcal.core.correction.corrections_of`, which computes it again chunk
    by chunk), and the tie pairs (in the order of the rows).  ``kept``: whether the design is
    kept in memory (None: up to :data:`KEPT_DESIGN_BYTES`; else made where it is used).

    Where image noise is modelled (``image``, camera.image_sd not 0 and some model with an
    overdetermined relative orientation, as the rigorous fitter decides it) each pair is
    whitened with the Cholesky factor of its 3 x 3 covariance (:class:`PairNoise`); else with
    the sd per axis."""
    pairs = tie_pairs(block)
    S = block.n_strips
    group = np.where(pairs.same_strip, pairs.strip, S)  # cross-strip pairs last
    pairs = pairs.select(np.argsort(group, kind="stable"))
    bounds = np.searchsorted(np.sort(group), np.arange(S + 1))
    # a discrepancy of two independent model coordinates has sqrt(2) times their sd
    sd_xy, sd_z = model_sd(cfg)
    sd = np.sqrt(2.0) * np.array([sd_xy, sd_xy, sd_z])
    D = pair_discrepancies(pairs, block.xyz)
    source = PairSource(geom, block, cfg.model.y_convention, pairs, 1.0 / sd)
    K = 5 + 2 * geom.y_nodes.size
    if kept is None:
        kept = pairs.size * 3 * K * 8 <= KEPT_DESIGN_BYTES
    # whitened as it is made, chunk by chunk of pairs: no Jacobian of every row, no copy
    Aw = source.rows(np.arange(pairs.size)).reshape(-1, K) if kept else None
    J = None
    if jacobian:
        J = ground_jacobian(geom, block, cfg.model.y_convention,
                            rows=np.flatnonzero(block.kind != KIND_PC))
    lw = (D / sd[None, :]).reshape(-1)
    strip_b = block.model_strip[block.row_model[pairs.row_b]]
    rows = Rows(Aw, lw, D, sd, pairs.strip, strip_b, pairs.same_strip, bounds, source=source)
    if image and _image_modelled(rows, block, geom, cfg, pairs):
        noise = _pair_noise(block, geom, cfg, pairs, sd, np.arange(pairs.size))
        if noise is not None:
            Li = inverse_lower3(noise.chol)
            if Aw is not None:
                Aw = (Li @ Aw.reshape(pairs.size, 3, -1)).reshape(Aw.shape)
            l3 = (Li @ lw.reshape(-1, 3, 1))[:, :, 0]
            rows = replace(rows, Aw=Aw, lw=l3.reshape(-1), image=noise)
    return rows, J, pairs


SCREEN_PAIRS = 3000  # tie pairs of the sub-block that decides whether image noise is there


def _image_modelled(rows: Rows, block: Block, geom: Geometry, cfg: Config,
                    pairs: TiePairs) -> bool:
    """Whether the pair tests carry the image noise: yes where camera.image_sd is given (> 0);
    no where it is 0; where it is null (estimated), where its component is significant on a
    sub-block (the same-strip pairs of the first strips, about SCREEN_PAIRS of them: the
    components xy, z and image all estimated inside a data snooping there).  A block formed without
    photos (model noise alone) thus keeps the sd whitening, and its cost."""
    image_sd = cfg.camera.image_sd
    if image_sd == 0 or pairs.size == 0:
        return False
    if image_sd is not None:
        return True
    same = int(rows.bounds[-1])  # the same-strip pairs come first, strip by strip
    if same == 0:
        sub = np.arange(min(pairs.size, SCREEN_PAIRS))
    else:
        k = min(int(np.searchsorted(rows.bounds, SCREEN_PAIRS)), rows.bounds.size - 1)
        sub = np.arange(int(rows.bounds[max(k, 1)]))
    noise = _pair_noise(block, geom, cfg, pairs, rows.sd, sub)
    if noise is None:
        return False
    Li = inverse_lower3(noise.chol)
    A0, l0 = rows.design(sub)
    A = (Li @ A0.reshape(sub.size, 3, -1)).reshape(A0.shape)
    l = (Li @ l0.reshape(-1, 3, 1)).reshape(-1)
    setup = Setup(cfg, geom.focal_length)
    param = choose(normals(A, l), setup)
    if not param.names or sub.size * 3 <= len(param.names) + 3:
        return False
    # all three components free here, given sd or not: the question is whether the image
    # component is there beside the model noise (with the model sd held, a wrong sd would be
    # taken for image noise)
    est = cfg.estimation
    res = snoop(A, l, param, geom.focal_length, est.rank_tolerance, est.snooping_alpha,
                pair_cov=noise.components(np.arange(sub.size)),
                pair_estimate=np.ones(3, dtype=bool), pair_floor=noise.floor)
    pc = res.pair_components
    return bool(pc is not None and pc.free_mask[2])


def _pair_noise(block: Block, geom: Geometry, cfg: Config, pairs: TiePairs,
                sd: np.ndarray, which: np.ndarray) -> PairNoise | None:
    """The image-noise covariance of the tie pairs ``which`` (None where it is not modelled:
    no model with an overdetermined relative orientation), from the rows of their models."""
    image_sd = cfg.camera.image_sd
    if image_sd == 0 or which.size == 0:
        return None
    a, b = pairs.row_a[which], pairs.row_b[which]
    involved = np.zeros(block.n_models, dtype=bool)
    involved[block.row_model[a]] = involved[block.row_model[b]] = True
    keep = np.flatnonzero(involved[block.row_model])  # the rows of those models
    g = geom if keep.size == block.kind.size else replace(
        geom, active=geom.active[keep], mL=geom.mL[keep], nL=geom.nL[keep],
        mR=geom.mR[keep], nR=geom.nR[keep], h=geom.h[keep], t=geom.t[keep])
    # the models numbered among those involved: the per-model sums of a screen of a few
    # thousand pairs then do not span the block's million models
    models = np.flatnonzero(involved)
    row_model = np.searchsorted(models, block.row_model[keep])
    noise = image_noise(g, row_model, models.size, cfg.model.y_convention)
    if not noise.usable.any():
        return None  # no model has an overdetermined relative orientation
    f = geom.focal_length
    sigma_t = (image_sd or START_IMAGE_SD) / f
    rows = np.searchsorted(keep, np.concatenate([a, b]))  # positions among the rows kept
    m = row_model[rows]
    ok = noise.usable[m]
    prior = np.zeros((rows.size, 5, 5))  # Cov(rho) per unit sigma_t: W^-1
    prior[ok] = np.linalg.inv(noise.W[m[ok]])
    sd_xy, sd_z = sd[0] / np.sqrt(2.0), sd[2] / np.sqrt(2.0)
    R_all, L_all = _similarity_free(noise.R, noise.L, block.xyz[keep], row_model, models.size,
                                    np.array([1.0, 1.0, (sd_xy / sd_z) ** 2]))
    L = L_all[rows]
    C = R_all[rows] + np.einsum("nij,njk,nlk->nil", L, prior, L)
    p = which.size
    G = sigma_t ** 2 * (C[:p] + C[p:]) / (sd[:, None] * sd[None, :])
    G = 0.5 * (G + G.transpose(0, 2, 1))
    chol = cholesky3(np.eye(3) + G)
    height = float(np.median(np.abs(geom.h[geom.active]))) if geom.active.any() else 1.0
    # noise-free data would drive the factors to zero: 1e-6 of the flying height for a model
    # coordinate, 0.2 um for an image coordinate (as the rigorous estimator)
    floor = np.array([(1e-6 * height / sd_xy) ** 2, (1e-6 * height / sd_z) ** 2,
                      (2e-4 / f / sigma_t) ** 2])
    return PairNoise(G, chol, sigma_t, image_sd is None, floor)


@dataclass(frozen=True)
class Fit:
    """Normal equations of one solution (a strip, or the block) and what they were made of."""

    normals: Normals  # of the deformation parameters (base parameters)
    n_obs: int  # observations behind them
    pairs: np.ndarray  # the tie pairs (indices into Rows) on which the solution is evaluated
    # the parameter set already chosen for these normals (None: choose from them)
    param: Parameterisation | None = None
    # the a priori normal equations of the rows of ``pairs`` per axis (DX, DY, DZ), where the
    # fit was solved with others (:mod:`postcal.fit.stacked`): N (3, K, K), n (3, K), lPl (3,)
    axes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class Findings:
    """What a fitter found besides the normal equations, for the result."""

    blunders: tuple[Blunder, ...] = ()  # the rejected tie pairs (or screened-out points)
    reliability: Reliability | None = None  # redundancy numbers and MDB of the tie pairs
    before: AdjustResult | None = None  # the plain adjustment of the input (rigorous)
    components: dict[str, ComponentsRecord] | None = None  # variance components per solution
    control_tests: ControlTests | None = None  # the data snooping of the control (rigorous)
    unconverged: tuple[str, ...] = ()  # the adjustments that did not converge, said
    # what it found unusual (the datum of the control, the control test), in order
    diagnostics: tuple[Diagnostic, ...] = ()
    notes: tuple[Note, ...] = ()  # what the report should say of how it solved (the datum held)


class Fitter(Protocol):
    """What :func:`postcal.fit.solve.solve` needs of a fitter."""

    def prepare(self) -> None:
        """Work before the strip solutions (blunder screening, variance components)."""

    def strip_fits(self) -> list[Fit] | None:
        """The fits of all strips at once (None: the fitter makes them one by one,
        :meth:`strip_normals`)."""

    def strip_normals(self, s: int, part: slice) -> Fit:
        """Normal equations of strip ``s`` (its tie pairs ``part`` of the rows)."""

    def congruency_normals(self, strip_neq: dict[int, Normals]) -> dict[int, Normals]:
        """The strips' normal equations as the congruency tests compare them."""

    def block_normals(self, used: np.ndarray, pairs: np.ndarray) -> Fit:
        """Normal equations of the block: the strips ``used`` (bool per strip), tie pairs
        ``pairs``."""

    @property
    def variance_estimated(self) -> bool:
        """True where the variance components were estimated from these data (the global test
        then does not apply)."""

    def readjust(self, block: Block) -> AdjustResult | None:
        """The corrected ``block`` adjusted as a user would (None: the method does not)."""

    def findings(self) -> Findings:
        """Blunders, reliability, the adjustment before, the variance components, the control
        test, the adjustments that did not converge, the diagnostics."""


def _similarity_free(R: np.ndarray, L: np.ndarray, xyz: np.ndarray, row_model: np.ndarray,
                     M: int, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image-noise covariance of every row less what a similarity of each model absorbs:
    the marginal blocks (n, 3, 3) of the independent part and the RO loadings (n, 3, 5).

    The tie-pair discrepancies are those of models placed by a similarity each (the block
    adjustment, or an absolute orientation), fitted to the model's own erroneous coordinates.
    Most of a relative-orientation error (the common part of the two photos' rotations) moves
    the model as a rigid body and is taken up by its similarity; what reaches the
    discrepancies is the rest, e_perp = P e with P = I - S (S^T W S)^-1 S^T W over the model's
    rows (S: 3 shifts, scale, 3 rotations about the centroid; W the a priori weights of X, Y,
    Z).  So L_perp = P L, and the marginal block of P R P^T (R block-diagonal) of row i is
    R_i - S_i K S_i^T W R_i - R_i W S_i K S_i^T + S_i K (sum_j S_j^T W R_j W S_j) K S_i^T,
    K = (S^T W S)^-1, all by 7 x 7 sums per model.  On a photo block of 5 um the RO part of a
    discrepancy's sd falls to about a fifth, and the predicted discrepancies match their
    scatter after the adjustment within 10-20 %.
    """
    n = row_model.size
    cnt = np.maximum(np.bincount(row_model, minlength=M), 1)
    c = np.stack([np.bincount(row_model, xyz[:, i], M) for i in range(3)], axis=1) / cnt[:, None]
    d = xyz - c[row_model]
    radius = np.sqrt(np.bincount(row_model, (d * d).sum(axis=1), M) / cnt)
    d = d / np.where(radius > 0, radius, 1.0)[row_model, None]  # conditioning of S^T W S
    S = np.zeros((n, 3, 7))
    S[:, :, :3] = np.eye(3)
    S[:, :, 3] = d
    S[:, 0, 5], S[:, 0, 6] = d[:, 2], -d[:, 1]
    S[:, 1, 4], S[:, 1, 6] = -d[:, 2], d[:, 0]
    S[:, 2, 4], S[:, 2, 5] = d[:, 1], -d[:, 0]
    WS = S * weight[None, :, None]
    WSt = WS.transpose(0, 2, 1)  # (n, 7, 3)
    StS = _sum_by(row_model, WSt @ S, M)
    StL = _sum_by(row_model, WSt @ L, M)
    StRS = _sum_by(row_model, WSt @ R @ WS, M)
    # a model with too few rows for a similarity (rank < 7) keeps its covariance
    ok = np.bincount(row_model, minlength=M) >= 3
    K = np.zeros((M, 7, 7))
    K[ok] = np.linalg.pinv(StS[ok], hermitian=True)
    SK = S @ K[row_model]  # S_i K (n, 3, 7)
    L_perp = L - SK @ StL[row_model]
    HR = SK @ WSt @ R  # S_i K S_i^T W R_i
    R_perp = R - HR - HR.transpose(0, 2, 1) + SK @ StRS[row_model] @ SK.transpose(0, 2, 1)
    return 0.5 * (R_perp + R_perp.transpose(0, 2, 1)), L_perp


def _sum_by(group: np.ndarray, X: np.ndarray, n_groups: int) -> np.ndarray:
    """Sums of the rows of X (n, ...) per group (0 for an empty group)."""
    order = np.argsort(group, kind="stable")
    g = group[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]]) if g.size else np.zeros(0, dtype=int)
    out = np.zeros((n_groups,) + X.shape[1:])
    if g.size:
        out[g[starts]] = np.add.reduceat(X[order], starts, axis=0)
    return out
