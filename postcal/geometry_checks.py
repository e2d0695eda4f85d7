"""Degenerate model geometry and adjustments that do not converge (docs/method.md section 6.6).

Before adjusting: a model whose points cannot fix its similarity (fewer than three points, or
its points coincident or on one line) is refused, by id, with exit status 2: its rotation
about the line is not determined, and an adjustment of it wanders (in one such block the
coordinates moved by kilometres in 20 iterations).  The points counted are those that enter
the adjustment (seen in two models or controlled) other than the projection centres: the
centres are fixed points of their model's frame, not observations of the ground.

After adjusting: an adjustment that did not converge is an error (exit status 1) naming the
models with the largest residuals; nothing is written unless asked for.
"""

from __future__ import annotations

import numpy as np

from .adjustment import Observations, State
from .core.block import KIND_PC, MAX_LISTED, Block
from .errors import InputError

__all__ = ["COLLINEAR", "check_models", "degenerate_models", "not_converged", "worst_models"]

# the second principal extent of a model's points below COLLINEAR times the first: on a line
# (a point 1 m off a line of 1 km); the first below COINCIDENT times the block extent: one place
COLLINEAR = 1e-3
COINCIDENT = 1e-9


def degenerate_models(block: Block, rows: np.ndarray | None = None,
                      controlled: np.ndarray | None = None) -> list[tuple[int, str]]:
    """Models whose entering points cannot fix a similarity: (model index, reason).

    Parameters
    ----------
    block : Block
    rows : array of int, optional
        The rows of the adjustment (default every row).
    controlled : array of int, optional
        Block point indices that are controlled (they enter even when seen in one model).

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
    ground = rows[enter & (block.kind[rows] != KIND_PC)]
    M = block.n_models
    k = block.row_model[ground]
    x = block.xyz[ground]
    cnt = np.bincount(k, minlength=M)
    mean = np.column_stack([np.bincount(k, x[:, i], M) for i in range(3)]) / np.maximum(cnt, 1)[:, None]
    d = x - mean[k]
    S = np.zeros((M, 3, 3))
    np.add.at(S, k, d[:, :, None] * d[:, None, :])
    s = np.sqrt(np.clip(np.linalg.eigvalsh(S), 0.0, None))[:, ::-1]  # (M, 3) descending
    extent = max(float(np.ptp(block.xyz, axis=0).max()), 1.0)
    models = np.unique(block.row_model[rows])
    out: list[tuple[int, str]] = []
    for m in models:
        if cnt[m] < 3:
            out.append((int(m), f"{int(cnt[m])} point(s) shared with other models or controlled"))
        elif s[m, 0] <= COINCIDENT * extent:
            out.append((int(m), "its points coincide"))
        elif s[m, 1] <= COLLINEAR * s[m, 0]:
            out.append((int(m), f"its points lie on a line (s2/s1 = {s[m, 1] / s[m, 0]:.1e})"))
    return out


def check_models(block: Block, rows: np.ndarray | None = None,
                 controlled: np.ndarray | None = None) -> None:
    """Refuse a block with a degenerate model (:func:`degenerate_models`): an
    :class:`~postcal.errors.InputError` (exit status 2) naming the models and what to do."""
    bad = degenerate_models(block, rows, controlled)
    if not bad:
        return
    listed = "; ".join(f"model {block.model_ids[m]}: {why}" for m, why in bad[:MAX_LISTED])
    more = f" and {len(bad) - MAX_LISTED} more" if len(bad) > MAX_LISTED else ""
    raise InputError(
        f"{block.source}: {len(bad)} model(s) cannot fix their similarity (at least three points "
        f"not on one line, besides the projection centres, are needed): {listed}{more}; check "
        "their coordinates, or remove these models from the block file")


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
                  state: State) -> str:
    """'<what> did not converge in N iterations; largest residual RMS in models A (x m), ...'."""
    worst = ", ".join(f"{m} ({v:.3g} m)" for m, v in worst_models(block, obs, state))
    return (f"{what} did not converge in {iterations} iterations; largest residual RMS in "
            f"model(s) {worst}")
