"""The Gauss-Newton iteration of the independent-model adjustment (docs/method.md section 6).

Increments applied to a state (shift, composed rotation, scale, points), the largest move they
make, and :func:`iterate`, the plain adjustment (u = 0) to convergence, each step's reduced
system (:mod:`postcal.adjustment.normals`) with a free datum's hinges held
(:mod:`postcal.adjustment.hinges`).

Converged means: every increment below ``convergence`` (0.01) times its sd, the sd of an
unknown given the others (1/sqrt of its diagonal in the model system, sqrt of the diagonal of
its point block's inverse; smaller than its sd, so the rule is the stricter).  Where no normal
equations of the deformation are wanted (a plain adjustment), a step below one sd is followed by
the next one solved with the factor already made (a simplified Newton step: the right-hand side
at the new state, the last factorisation): where that is small the adjustment has converged
without another factorisation.  Not further: on these systems (weak directions: a free datum,
strips joined by few points) a factor a step old is far from the new one along the weak
directions, and a chord step with it went astray (measured: 0.63 m against Newton's 0.035 m).
An adjustment whose steps do not shrink for three iterations stops at once
(:class:`~postcal.adjustment.geometry_checks.Stalled` says where and in which direction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import progress
from ..core.rotations import rodrigues
from .adjust import Observations, State, initial_state
from .geometry_checks import Stalled
from .hinges import Hinge, find_hinges
from .normals import Reduced, back_substitute, reduce

CONVERGENCE = 0.01  # every increment below this share of its sd: converged
STALL = 3  # iterations whose step does not shrink (by SHRINK at least) before giving up
SHRINK = 0.9
CHECK = 1.0  # the simplified Newton check after a step below this many sd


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
    or by its RO error, |L dz| (a rotation moves the points of its model, not of the block)."""
    sim = (np.linalg.norm(dm[:, :3], axis=1)
           + radius * (np.linalg.norm(dm[:, 3:6], axis=1) + np.abs(dm[:, 6])))
    ro = 0.0
    if obs.ro_L is not None and dm.shape[1] >= 12:
        ro = float(np.linalg.norm(np.einsum("nij,nj->ni", obs.ro_L, dm[obs.model, 7:12]),
                                  axis=1).max(initial=0))
    return max(float(sim.max(initial=0)), float(np.abs(dp).max(initial=0)), ro)


def relative_step(red: Reduced, dm: np.ndarray, dp: np.ndarray,
                  judged: np.ndarray | None = None) -> float:
    """The largest increment in units of its sd given the other unknowns (a priori, sigma0 = 1):
    |dx_i| sqrt(N_ii) for the free model unknowns, |dX| / sqrt((D_p^-1)_ii) for the points
    (those ``judged``: a projection centre, an exact point of its model, moves with the model,
    and its sd given the model is its tiny weight's)."""
    model = 0.0
    if red.free.size:
        d = np.abs(dm.ravel()[red.free]) * np.sqrt(np.maximum(red.lu.diagonal(), 0.0))
        model = float(d.max(initial=0.0))
    sd_p = np.sqrt(np.maximum(np.einsum("pii->pi", red.d_inv), 1e-300))
    rel = np.abs(dp) / sd_p
    if judged is not None:
        rel = rel[judged]
    return max(model, float(rel.max(initial=0.0)))


def _direction(dm: np.ndarray, radius: np.ndarray, k: int) -> str:
    """The largest part of model k's increment, in words."""
    moves = {"shift in x": abs(dm[k, 0]), "shift in y": abs(dm[k, 1]), "shift in z": abs(dm[k, 2]),
             "turn about x (roll)": radius[k] * abs(dm[k, 3]),
             "turn about y (pitch)": radius[k] * abs(dm[k, 4]),
             "turn about z (yaw)": radius[k] * abs(dm[k, 5]), "scale": radius[k] * abs(dm[k, 6])}
    if dm.shape[1] >= 12:
        moves["relative orientation"] = radius[k] * float(np.abs(dm[k, 7:12]).max())
    return max(moves, key=lambda m: moves[m])


@dataclass(frozen=True)
class Iterated:
    """The outcome of :func:`iterate`: the state, the reduced system at it (or within the
    convergence of it), and how it went."""

    state: State
    red: Reduced
    iterations: int  # steps taken (full and simplified)
    converged: bool
    factorisations: int
    stalled: Stalled | None = None


def iterate(obs: Observations, state: State | None = None, max_iter: int = 20,
            convergence: float = CONVERGENCE, G: np.ndarray | None = None,
            hinges: list[Hinge] | None = None) -> Iterated:
    """Plain adjustment (u = 0) to convergence (module docstring).  Returns the state, the
    reduced system (with the deformation columns ``G`` if given) at a state within the
    convergence of it, iterations and convergence.  The output of a real block adjustment (near
    its solution already) costs one factorisation."""
    state = state or initial_state(obs)
    radius = model_radius(obs)
    hinges = find_hinges(obs) if hinges is None else hinges  # once: the datum stays the same
    n_unknowns = obs.n_model_unknowns * obs.n_models
    n_u = 0 if G is None else G.shape[2]
    steps: list[float] = []
    factorisations = 0
    judged = obs.judged_points()
    with progress.stage(f"adjustment of {obs.n_models:,} models",
                        large=obs.n_models >= progress.LARGE) as say:
        it = 0
        while it < max_iter:
            say(f"iteration {it + 1}, factorising {n_unknowns:,} unknowns")
            red = reduce(obs, state, G, hinges=hinges)
            factorisations += 1
            dm, dp = back_substitute(red, np.zeros(n_u), obs.n_models)
            state, it = update(state, dm, dp), it + 1
            rel = relative_step(red, dm, dp, judged)
            if rel < convergence:
                return Iterated(state, red, it, True, factorisations)
            steps.append(largest_change(obs, radius, dm, dp))
            if _stalled(steps):
                return Iterated(state, red, it, False, factorisations,
                                _stall(obs, radius, dm, it, steps))
            say(f"iteration {it}, largest change {steps[-1]:.3g} m")
            if G is None and rel < CHECK:
                # near: the next step solved with this factor (a simplified Newton step, the
                # right-hand side at the new state); where it is small the adjustment has
                # converged without another factorisation (only where no normal equations of
                # the deformation are wanted: those must be formed at the state itself)
                simple = reduce(obs, state, None, hinges=hinges, factor=red.lu)
                dm, dp = back_substitute(simple, np.zeros(0), obs.n_models)
                if relative_step(simple, dm, dp, judged) < convergence:
                    return Iterated(update(state, dm, dp), simple, it + 1, True, factorisations)
            del red  # not kept while the next is formed (the band of a large block is GBs)
        final = reduce(obs, state, G, hinges=hinges)
        return Iterated(state, final, it, False, factorisations + 1)


def _stalled(steps: list[float]) -> bool:
    """The last STALL steps did not shrink by SHRINK each."""
    if len(steps) <= STALL:
        return False
    last = steps[-STALL - 1:]
    return all(b > SHRINK * a for a, b in zip(last[:-1], last[1:]))


def _stall(obs: Observations, radius: np.ndarray, dm: np.ndarray, it: int,
           steps: list[float]) -> Stalled:
    move = np.linalg.norm(dm[:, :3], axis=1) + radius * np.linalg.norm(dm[:, 3:7], axis=1)
    worst = np.argsort(-move, kind="stable")[:5]
    return Stalled(it, tuple(steps), tuple(int(k) for k in worst), _direction(dm, radius, int(worst[0])))
