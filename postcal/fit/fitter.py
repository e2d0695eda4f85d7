"""The interface of the two fitters, and the tie-pair rows they share.

A fitter turns the tie pairs of a strip, or of the strips used block-wide, into normal equations
of the deformation parameters (:class:`Fit`); :func:`postcal.pipeline.solve` chooses and solves
the parameters from them the same way for both methods.  :class:`Fitter` is what ``solve`` needs
of a fitter, nothing more: :class:`~postcal.fit.direct.Direct` and
:class:`~postcal.fit.rigorous.Rigorous` implement it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..config import Config, model_sd
from ..core.block import KIND_PC, Block
from ..core.design import TiePairs, ground_jacobian, pair_design, tie_pairs
from ..core.estimation import Normals
from ..core.geometry import Geometry
from ..core.parameters import Parameterisation
from ..records import Blunder, ComponentsRecord, Reliability
from ..results import AdjustResult

__all__ = ["Diagnostics", "Fit", "Fitter", "Rows", "tie_rows"]


@dataclass(frozen=True)
class Rows:
    """Whitened observation rows of the tie pairs (3 per pair), grouped: the same-strip pairs of
    strip 0, of strip 1, ..., then the cross-strip pairs, so that each strip is one slice."""

    Aw: np.ndarray  # (3p, K) whitened design in base parameters
    lw: np.ndarray  # (3p,) whitened discrepancies
    D: np.ndarray  # (p, 3) discrepancies, m
    sd: np.ndarray  # (3,) a priori sd of DX, DY, DZ, m (the whitening)
    strip: np.ndarray  # (p,) strip of the earlier model
    strip_b: np.ndarray  # (p,) strip of the later model
    same: np.ndarray  # (p,) same-strip pair
    bounds: np.ndarray  # (S + 1,) pairs of strip s are bounds[s]:bounds[s + 1]

    def strip_slice(self, s: int) -> slice:
        """The pairs of strip ``s`` (its same-strip pairs)."""
        return slice(int(self.bounds[s]), int(self.bounds[s + 1]))


def tie_rows(block: Block, geom: Geometry, cfg: Config) -> tuple[Rows, np.ndarray, TiePairs]:
    """The whitened rows of the tie pairs, the ground Jacobian of the rows that are not
    projection centres, and the tie pairs (in the order of the rows)."""
    pairs = tie_pairs(block)
    S = block.n_strips
    group = np.where(pairs.same_strip, pairs.strip, S)  # cross-strip pairs last
    pairs = pairs.select(np.argsort(group, kind="stable"))
    bounds = np.searchsorted(np.sort(group), np.arange(S + 1))
    active = np.flatnonzero(block.kind != KIND_PC)
    row_pos = np.full(block.kind.size, -1)
    row_pos[active] = np.arange(active.size)
    J = ground_jacobian(geom, block, cfg.model.y_convention, rows=active)
    A, D = pair_design(J, row_pos, pairs, block.xyz)
    # a discrepancy of two independent model coordinates has sqrt(2) times their sd
    sd_xy, sd_z = model_sd(cfg)
    sd = np.sqrt(2.0) * np.array([sd_xy, sd_xy, sd_z])
    A *= (1.0 / sd)[None, :, None]  # whiten in place: no second copy of the design
    Aw = A.reshape(-1, A.shape[2])
    lw = (D / sd[None, :]).reshape(-1)
    strip_b = block.model_strip[block.row_model[pairs.row_b]]
    return Rows(Aw, lw, D, sd, pairs.strip, strip_b, pairs.same_strip, bounds), J, pairs


@dataclass(frozen=True)
class Fit:
    """Normal equations of one solution (a strip, or the block) and what they were made of."""

    normals: Normals  # of the deformation parameters (base parameters)
    n_obs: int  # observations behind them
    pairs: np.ndarray  # the tie pairs (indices into Rows) on which the solution is evaluated
    # the parameter set already chosen for these normals (None: choose from them)
    param: Parameterisation | None = None


@dataclass(frozen=True)
class Diagnostics:
    """What a fitter found besides the normal equations, for the report."""

    blunders: tuple[Blunder, ...] = ()  # the rejected tie pairs (or screened-out points)
    reliability: Reliability | None = None  # redundancy numbers and MDB of the tie pairs
    before: AdjustResult | None = None  # the plain adjustment of the input (rigorous)
    components: dict[str, ComponentsRecord] | None = None  # variance components per solution


class Fitter(Protocol):
    """What :func:`postcal.pipeline.solve` needs of a fitter."""

    def prepare(self) -> None:
        """Work before the strip solutions (blunder screening, variance components)."""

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

    def diagnostics(self) -> Diagnostics:
        """Blunders, reliability, the adjustment before, the variance components."""
