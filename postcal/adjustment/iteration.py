"""The Gauss-Newton iteration of the independent-model adjustment (docs/method.md section 6).

Increments applied to a state (shift, composed rotation, scale, points), the largest move they
make, and :func:`iterate`, the plain adjustment (u = 0) to convergence, each step's reduced
system (:mod:`postcal.adjustment.normals`) with a free datum's hinges held
(:mod:`postcal.adjustment.hinges`).
"""

from __future__ import annotations

import numpy as np

from .. import progress
from ..core.rotations import rodrigues
from .adjust import Observations, State, initial_state
from .hinges import find_hinges
from .normals import Reduced, back_substitute, reduce


def update(state: State, dm: np.ndarray, dp: np.ndarray) -> State:
    """Apply increments: shift, composed rotation, scale, points."""
    z = None if state.z is None else state.z + dm[:, 7:12]
    return State(state.t + dm[:, :3], rodrigues(dm[:, 3:6]) @ state.Q, state.s * (1 + dm[:, 6]),
                 state.c, state.X + dp, z)


def model_radius(obs: Observations) -> np.ndarray:
    """(M,) largest distance of a model's points from their centroid, m."""
    M = obs.n_models
    cnt = np.maximum(np.bincount(obs.model, minlength=M), 1)
    c = np.column_stack([np.bincount(obs.model, obs.x[:, i], M) for i in range(3)]) / cnt[:, None]
    r = np.zeros(M)
    np.maximum.at(r, obs.model, np.linalg.norm(obs.x - c[obs.model], axis=1))
    return r


def largest_change(obs: Observations, radius: np.ndarray, dm: np.ndarray, dp: np.ndarray) -> float:
    """The largest move of a coordinate that the increments make, m: a point's own increment,
    or a model point's move by its similarity, |dt| + r (|dw| + |ds|) with r the model's radius,
    or by its RO error, |L dz| (a rotation moves the points of its model, not of the block:
    measured against the block extent it kept a converged adjustment iterating)."""
    sim = (np.linalg.norm(dm[:, :3], axis=1)
           + radius * (np.linalg.norm(dm[:, 3:6], axis=1) + np.abs(dm[:, 6])))
    ro = 0.0
    if obs.ro_L is not None and dm.shape[1] >= 12:
        ro = float(np.linalg.norm(np.einsum("nij,nj->ni", obs.ro_L, dm[obs.model, 7:12]),
                                  axis=1).max(initial=0))
    return max(float(sim.max(initial=0)), float(np.abs(dp).max(initial=0)), ro)


def iterate(obs: Observations, state: State | None = None, max_iter: int = 20,
            tol: float = 1e-7, G: np.ndarray | None = None) -> tuple[State, Reduced, int, bool]:
    """Plain adjustment (u = 0) to convergence: the largest change below ``tol`` times the
    block extent.  Returns the state, the reduced system at it (with the deformation columns
    ``G`` if given), iterations and convergence.  Every reduction carries the deformation
    columns, and the last one, whose increments are below the tolerance, is returned with its
    state: the output of a real block adjustment (near the solution already) costs one
    factorisation, not two."""
    state = state or initial_state(obs)
    extent = max(float(np.ptp(obs.x, axis=0).max()), 1.0)
    radius = model_radius(obs)
    n_u = 0 if G is None else G.shape[2]
    n_unknowns = obs.n_model_unknowns * obs.n_models
    hinges = find_hinges(obs)  # once: the datum stays the same while the adjustment moves
    with progress.stage(f"adjustment of {obs.n_models:,} models",
                        large=obs.n_models >= progress.LARGE) as say:
        for it in range(1, max_iter + 1):
            say(f"iteration {it}, factorising {n_unknowns:,} unknowns")
            red = reduce(obs, state, G, hinges=hinges)  # a free datum's hinges held
            dm, dp = back_substitute(red, np.zeros(n_u), obs.n_models)
            change = largest_change(obs, radius, dm, dp)
            state = update(state, dm, dp)
            if change < tol * extent:
                # the reduction of the last step serves (its increments are below the
                # tolerance); the state takes the step
                return state, red, it, True
            say(f"iteration {it}, largest change {change:.3g} m")
            del red  # not kept while the next is formed (the band of a large block is GBs)
        return state, reduce(obs, state, G, hinges=hinges), max_iter, False
