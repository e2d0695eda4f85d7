"""Degenerate model geometry and adjustments that do not converge (docs/method.md section 6.6).

Before adjusting: a model whose points cannot fix its similarity (fewer than three points, or
its points coincident or on one line) is refused, by id, with exit status 1 (a singular
adjustment, as a model not tied to the rest always was): its rotation about the line is not
determined, and an adjustment of it wanders (in one such block sigma0 came out 340 and the
residuals 26 m).  The points counted are those that enter the adjustment (seen in two models
or controlled); a model tied to two or more others whose points other than the projection
centres lie on one line is refused as well (its centres alone would hold its roll; an end model
of a strip, tied by one line of points and a centre to its neighbour, is how strips are built).

After adjusting: an adjustment that did not converge is an error (exit status 1) naming the
models with the largest residuals; nothing is written unless asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.block import KIND_PC, MAX_LISTED, Block, listing, noun, plural
from ..errors import ComputationError, SingularModels
from .adjust import Observations, State  # no scipy.sparse there: the direct method imports this module


@dataclass(frozen=True)
class Stalled:
    """Why an adjustment stopped: its steps did not shrink.  ``models`` (local) moved most in
    the last step; ``direction`` names their largest increment (a shift, a turn about an axis,
    the scale or the RO errors)."""

    iterations: int
    steps: tuple[float, ...]  # the largest move of each step, m
    models: tuple[int, ...]
    direction: str

__all__ = ["COLLINEAR", "Stalled", "check_models", "degenerate_models", "not_converged",
           "weakest_models", "worst_models"]

# the second principal extent of a model's points below COLLINEAR times the first: on a line
# (a point 1 m off a line of 1 km); the first below COINCIDENT times the block extent: one place
COLLINEAR = 1e-3
COINCIDENT = 1e-9
WEAK = 0.05  # s2/s1 below this (not yet on a line): the weakest models of an unconverged adjustment


def degenerate_models(block: Block, rows: np.ndarray | None = None,
                      controlled: np.ndarray | None = None, few: bool = True,
                      need_ground: bool = False) -> list[tuple[int, str]]:
    """Models whose entering points cannot fix a similarity: (model index, reason).

    Parameters
    ----------
    block : Block
    rows : array of int, optional
        The rows of the adjustment (default every row).
    controlled : array of int, optional
        Block point indices that are controlled (they enter even when seen in one model).
    few : bool
        Also the models with fewer than three such points (False: only the points on a line
        or coincident).
    need_ground : bool
        Also the models with fewer than three such points besides their projection centres:
        the self-calibrating adjustments of the rigorous method (the strips' among them) do not
        converge on them (measured: samples/block with a model left two tie points turns its
        strip about z, with or without the image noise), while the plain adjustment does.

    Returns
    -------
    list of (int, str)
        The model and why: "n point(s)", "coincident points" or "points on a line" (the
        ratio s2 / s1 of the principal extents, s_i the singular values of the centred points).
    """
    rows = np.arange(block.kind.size) if rows is None else np.asarray(rows)
    P = block.point_ids.size
    pts = block.row_point[rows]
    seen = np.bincount(pts, minlength=P)
    enter = seen[pts] >= 2
    if controlled is not None and controlled.size:
        ctl = np.zeros(P, dtype=bool)
        ctl[controlled] = True
        enter |= ctl[pts]
    used = rows[enter]
    extent = max(float(np.ptp(block.xyz, axis=0).max()), 1.0)
    n_all, s_all = _extents(block, used)
    ground = used[block.kind[used] != KIND_PC]
    n_gnd, s_gnd = _extents(block, ground)
    _, s_plan = _extents(block, ground, plan=True)
    # the other models each model shares ground points with: an end model of a strip shares one
    # line of points (and a projection centre) with its neighbour, which is how strips are
    # built; a model whose points on two or more sides lie on one line is degenerate
    others = _neighbours(block, ground)
    out: list[tuple[int, str]] = []
    for m in np.unique(block.row_model[rows]):
        if n_all[m] < 3:
            if few:
                    out.append((int(m), f"{plural(int(n_all[m]), 'point')} shared with other models or "
                                    "controlled"))
        elif need_ground and n_gnd[m] < 3:
            out.append((int(m), f"{plural(int(n_gnd[m]), 'point')} besides its projection "
                                "centres (the self-calibrating adjustment needs at least three)"))
        elif s_all[m, 0] <= COINCIDENT * extent:
            out.append((int(m), "its points coincide"))
        elif s_all[m, 1] <= COLLINEAR * s_all[m, 0]:
            out.append((int(m), f"its points lie on a line (s2/s1 = {s_all[m, 1] / s_all[m, 0]:.1e})"))
        elif n_gnd[m] >= 3 and others[m] >= 2 and s_gnd[m, 1] <= COLLINEAR * s_gnd[m, 0]:
            out.append((int(m), "its points other than the projection centres lie on a line "
                                f"(s2/s1 = {s_gnd[m, 1] / max(s_gnd[m, 0], 1e-300):.1e})"))
        elif n_gnd[m] >= 3 and others[m] >= 2 and s_plan[m, 1] <= COLLINEAR * s_plan[m, 0]:
            # in a vertical plane: only the terrain relief holds its roll about that line
            out.append((int(m), "its points other than the projection centres lie on one line in "
                                f"plan (s2/s1 = {s_plan[m, 1] / max(s_plan[m, 0], 1e-300):.1e}): "
                                "only the terrain relief would hold its roll about it"))
    return out


def weakest_models(block: Block, rows: np.ndarray, n: int = 3) -> list[tuple[str, float]]:
    """The ``n`` models of ``rows`` whose points other than the projection centres come nearest
    to one line, in space or in plan (model id, s2/s1 of those points), those below
    :data:`WEAK`: where an adjustment that does not converge is weakest."""
    used = rows[block.kind[rows] != KIND_PC]
    pts = block.row_point[rows]
    seen = np.bincount(pts, minlength=block.point_ids.size)
    used = used[seen[block.row_point[used]] >= 2]
    cnt, s3 = _extents(block, used)
    _, s2 = _extents(block, used, plan=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.fmin(s3[:, 1] / s3[:, 0], s2[:, 1] / s2[:, 0])
    models = np.unique(block.row_model[rows])
    models = models[(cnt[models] >= 3) & (ratio[models] < WEAK)]
    order = models[np.argsort(ratio[models], kind="stable")][:n]
    return [(str(block.model_ids[m]), float(ratio[m])) for m in order]


def _neighbours(block: Block, rows: np.ndarray) -> np.ndarray:
    """(M,) the number of other models each model shares a point of ``rows`` with."""
    mp = np.unique(np.column_stack([block.row_point[rows], block.row_model[rows]]), axis=0)
    p, k = mp[:, 0], mp[:, 1]  # sorted by point
    cnt = np.bincount(p, minlength=block.point_ids.size)[p]  # models of the row's point
    first = np.searchsorted(p, p)  # first entry of the row's point
    # every (model, other model of the same point): each entry against its point's entries
    i = np.repeat(np.arange(p.size), cnt)
    j = first[i] + (np.arange(i.size) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    links = np.unique(np.column_stack([k[i], k[j]])[k[i] != k[j]], axis=0)
    out: np.ndarray = np.bincount(links[:, 0], minlength=block.n_models) if links.size else \
        np.zeros(block.n_models, dtype=int)
    return out


def _extents(block: Block, rows: np.ndarray, plan: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Rows of each model (M,) and the principal extents (M, 3; ``plan``: (M, 2) of x, y) of
    their centred coordinates, descending: the singular values s1 >= s2 (>= s3), m."""
    M = block.n_models
    k = block.row_model[rows]
    x = block.xyz[rows][:, :2] if plan else block.xyz[rows]
    D = x.shape[1]
    cnt = np.bincount(k, minlength=M)
    mean = np.column_stack([np.bincount(k, x[:, i], M) for i in range(D)]) / np.maximum(cnt, 1)[:, None]
    d = x - mean[k]
    S = np.zeros((M, D, D))
    np.add.at(S, k, d[:, :, None] * d[:, None, :])
    s: np.ndarray = np.sqrt(np.clip(np.linalg.eigvalsh(S), 0.0, None))[:, ::-1]
    return cnt, s


def check_models(block: Block, rows: np.ndarray | None = None,
                 controlled: np.ndarray | None = None, few: bool = True,
                 need_ground: bool = False) -> None:
    """Refuse a block with a degenerate model (:func:`degenerate_models`): a
    :class:`~postcal.errors.ComputationError` (exit status 1, as every singular adjustment)
    naming the models by id and what to do."""
    bad = degenerate_models(block, rows, controlled, few, need_ground)
    if not bad:
        return
    listed = "; ".join(f"model {block.model_ids[m]}: {why}" for m, why in bad[:MAX_LISTED])
    more = f" and {len(bad) - MAX_LISTED} more" if len(bad) > MAX_LISTED else ""
    raise ComputationError(
        f"{block.source}: the block adjustment is singular: {plural(len(bad), 'model')} cannot fix "
        f"{'its' if len(bad) == 1 else 'their'} "
        "similarity (at least three points shared with other models or controlled, not on one "
        f"line, are needed): {listed}{more}; check {'its' if len(bad) == 1 else 'their'} "
        f"coordinates and point ids, or remove {'it' if len(bad) == 1 else 'these models'} "
        "from the block file")


def named(exc: SingularModels, block: Block, obs: Observations) -> ComputationError:
    """``exc`` with its models named by id (the model system numbers them locally)."""
    ids = np.unique(block.row_model[obs.rows])  # block model index of each local model
    names = [str(block.model_ids[ids[m]]) for m in exc.models if m < ids.size]
    where = f"; {noun(len(names), 'model')} {listing(names)}" if names else ""
    return ComputationError(f"{block.source}: {exc.head}{where}: check "
                            f"{'its' if len(names) == 1 else 'their'} tie points (at least "
                            "three, not on one line, shared with the neighbours)")


def worst_models(block: Block, obs: Observations, state: State, n: int = 3) -> list[tuple[str, float]]:
    """The ``n`` models of the adjustment with the largest residual RMS (model id, m)."""
    y = state.observed(obs)
    v = state.place(obs, y) - state.X[obs.point]
    M = obs.n_models
    cnt = np.maximum(np.bincount(obs.model, minlength=M), 1)
    rms = np.sqrt(np.bincount(obs.model, (v * v).sum(axis=1), M) / cnt)
    ids = np.unique(block.row_model[obs.rows])  # block model index of each local model
    order = np.argsort(-rms, kind="stable")[:n]
    return [(str(block.model_ids[ids[i]]), float(rms[i])) for i in order]


def not_converged(what: str, iterations: int, block: Block, obs: Observations,
                  state: State, stalled: Stalled | None = None) -> str:
    """Why ``what`` did not converge, in words: where its steps did not shrink, the models that
    moved most, in which direction and what control would fix it; else (the iterations ran out)
    the models with the largest residual RMS."""
    weak = weakest_models(block, obs.rows)
    weakest = ("; the weakest geometry: " + ", ".join(
        f"{m} (its points other than the projection centres within s2/s1 = {r:.2g} of a line)"
        for m, r in weak)) if weak else ""
    if stalled is None:
        worst_list = worst_models(block, obs, state)
        worst = ", ".join(f"{m} ({v:.3g} m)" for m, v in worst_list)
        return (f"{what} did not converge in {plural(iterations, 'iteration')}; largest "
                f"residual RMS in {noun(len(worst_list), 'model')} {worst}{weakest}")
    ids = np.unique(block.row_model[obs.rows])  # block model index of each local model
    models = [int(ids[k]) for k in stalled.models]
    strips = sorted({int(block.model_strip[m]) for m in models})
    names = listing([str(block.model_ids[m]) for m in models])
    where = listing([str(block.strip_ids[s]) for s in strips])
    steps = ", ".join(f"{x:.3g}" for x in stalled.steps[-STALL_SHOWN:])
    fix = _remedy(stalled.direction, obs.datum, f"{noun(len(strips), 'strip')} {where}")
    return (f"{what} stopped after {plural(stalled.iterations, 'iteration')}: its steps did "
            f"not shrink (largest moves {steps} m); the models that move most are {names} "
            f"({noun(len(strips), 'strip')} {where}), by a {stalled.direction}{weakest}; {fix}")


STALL_SHOWN = 4  # the last steps named in the message


def _remedy(direction: str, datum: str, strips: str) -> str:
    """What would hold a direction that the data leave free."""
    if direction.startswith("turn about x") or direction.startswith("turn about y") \
            or direction == "shift in z":
        need = f"height control on both sides of {strips}"
    elif direction == "relative orientation":
        return ("the models' relative orientation is not determined by their points: check "
                "their image measurements, or set camera.image_sd to 0")
    else:
        need = f"planimetric control in {strips}"
    if datum == "free":
        return f"a free datum leaves that direction to the noise: {need} would fix it"
    return f"the control does not hold it: {need} would fix it"
