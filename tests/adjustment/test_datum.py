"""The free datum held where strips are hinged, the convergence rule, the warm starts
(docs/method.md section 6): the hinges found once as bridges of the strip graph, each held by
its roll exactly (no solve per hinge), flat blocks of many strips converging in a few
factorisations, and an adjustment that stalls stopping at once with the models, the direction
and the control that would hold it."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.adjustment.adjust import initial_state, observations, warm_state
from postcal.adjustment.hinges import find_hinges
from postcal.adjustment.iteration import iterate, update
from postcal.adjustment.normals import back_substitute, reduce
from postcal.config import model_sd
from postcal.core.block import KIND_PC
from postcal.io.block import block_from_table

warnings.simplefilter("ignore", postcal.PostcalWarning)


def _flat(strips: int, photos: int, seed: int = 1, control: str = "perimeter"):
    """A photo-simulated block on flat ground: neighbouring strips share one line of points."""
    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=strips, photos=photos),
                   points=replace(spec.points, relief=0.0, control=control))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    return block_from_table(sim.block, "flat"), cfg, sim


def _free_obs(block, cfg):
    return observations(block.xyz, block.row_model, block.row_point, np.arange(block.kind.size),
                        {}, model_sd(cfg), model_strip=block.model_strip,
                        ground=block.kind != KIND_PC)


@pytest.fixture(scope="module")
def flat_12x8():
    return _flat(12, 9)


def test_the_hinges_are_the_bridges_of_the_strip_graph(flat_12x8):
    """12 strips in a row, each joined to the next by one line of points: 11 hinges, each far
    side the strips beyond it, each held by a model of its far side on the line."""
    block, cfg, _ = flat_12x8
    obs = _free_obs(block, cfg)
    hinges = find_hinges(obs)
    assert len(hinges) == 11
    first = int(obs.strip[0])
    sides = sorted(int(h.far_side.sum()) for h in hinges)
    per_strip = np.bincount(obs.strip)
    # the far sides are nested: 1, 2, ..., 11 strips (the first model's strip is never beyond)
    assert sides == sorted(int(per_strip[:k].sum()) if first == obs.strip.max() else
                           int(per_strip[-k:].sum()) for k in range(1, 12))
    for h in hinges:
        assert h.far_side[h.holder] and not h.far_side[0]
        assert abs(np.linalg.norm(h.direction) - 1) < 1e-12
    # with relief the shared points are not on a line: no hinge
    block_r, cfg_r, _ = _flat_relief()
    assert find_hinges(_free_obs(block_r, cfg_r)) == []


def _flat_relief():
    spec = simulation.SimSpec(seed=3)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=6))
    sim = simulation.simulate(spec)
    return block_from_table(sim.block, "relief"), \
        postcal.config_from_mapping(simulation.postcal_yaml(spec)), sim


def test_a_row_of_points_bent_by_the_block_is_still_a_hinge():
    """The shared points of a long junction are tested for a line over windows of a few
    models: a row that the block's own deformation bends by tens of metres over its length is a
    hinge; points spread by relief are not."""
    from postcal.adjustment.hinges import WINDOW, _on_a_line

    x = np.linspace(0, 92_000, 101)
    bent = np.column_stack([x, 1e-5 * x, 120.0 * np.sin(np.pi * x / 92_000)])  # 120 m of bow
    assert _on_a_line(bent) is not None
    # one window straight, as a whole not: a global test would have refused it
    d = bent - bent.mean(axis=0)
    sv = np.linalg.svd(d, compute_uv=False)
    assert sv[1] > 1e-3 * sv[0]
    rng = np.random.default_rng(1)
    relief = bent.copy()
    relief[:, 2] = rng.normal(0, 30.0, x.size)  # the heights of 30 m of relief
    assert _on_a_line(relief) is None
    assert _on_a_line(bent[:WINDOW - 3]) is not None  # a short junction: one window


def test_the_held_solve_keeps_every_roll_exactly(flat_12x8):
    """Every step of the free datum keeps each holder's roll about its line: a^T dw_k = 0 to
    1e-8 of the step's largest turn (the conditions of the old formula, S^-1 from the factor of
    S itself, were off by 37 on a 100 x 25 block), and the step is that of the bordered system
    [[S, C], [C^T, 0]] solved densely."""
    block, cfg, _ = flat_12x8
    obs = _free_obs(block, cfg)
    hinges = find_hinges(obs)
    state = initial_state(obs)
    red = reduce(obs, state, None, hinges=hinges)
    dm, _ = back_substitute(red, np.zeros(0), obs.n_models)
    turn = np.abs(dm[:, 3:6]).max()
    for h in hinges:
        assert abs(h.direction @ dm[h.holder, 3:6]) <= 1e-8 * turn
    # against the dense bordered system of the same conditions
    plain = reduce(obs, state, None, hinges=[])
    S = plain.lu.solve(np.eye(plain.free.size))  # S^-1 of the unheld (nearly singular) system
    nm = obs.n_model_unknowns
    C = np.zeros((plain.free.size, len(hinges)))
    for j, h in enumerate(hinges):
        C[nm * h.holder + 3 - 7:nm * h.holder + 6 - 7, j] = h.direction
    Sm = np.linalg.inv(S)
    K = np.block([[Sm, C], [C.T, np.zeros((len(hinges), len(hinges)))]])
    x = np.linalg.solve(K, np.concatenate([plain.b_m, np.zeros(len(hinges))]))[:plain.free.size]
    got = dm.ravel()[7:]
    np.testing.assert_allclose(got, x, rtol=0, atol=1e-6 * np.abs(x).max())


def test_a_flat_block_of_many_strips_converges_in_few_factorisations(flat_12x8):
    """The free datum of a flat block (11 hinges) converges; each adjustment of the default
    run takes at most five factorisations (20 iterations each before, not converging from 2,500
    models up), and the report says how many each took."""
    block, cfg, _ = flat_12x8
    res = postcal.solve(block, cfg)
    assert res.adjustment_before is not None and res.adjustment_before.converged
    adj = res.solver.adjustments
    assert {a for a, _, _ in adj} >= {"the adjustment of the block", "the adjustment of the strips",
                                      "the plain adjustment of the input",
                                      "the plain adjustment of the corrected block"}
    assert all(1 <= f <= 5 for _, f, _ in adj), adj
    assert res.solver.factorisations == sum(f for _, f, _ in adj)


def test_every_step_below_its_sd_at_convergence(flat_12x8):
    """Converged means the next full Newton step is below 0.01 of every unknown's sd given the
    others (and the iteration goes on while it is not)."""
    block, cfg, _ = flat_12x8
    obs = _free_obs(block, cfg)
    hinges = find_hinges(obs)
    done = iterate(obs, None, 20, 0.01, hinges=hinges)
    assert done.converged and done.factorisations <= 5
    red = reduce(obs, done.state, None, hinges=hinges)
    dm, dp = back_substitute(red, np.zeros(0), obs.n_models)
    sd_m = 1 / np.sqrt(red.lu.diagonal())
    assert (np.abs(dm.ravel()[7:]) <= 0.01 * sd_m).all()
    sd_p = np.sqrt(np.einsum("pii->pi", red.d_inv))
    assert (np.abs(dp) <= 0.01 * sd_p).all()
    # one iteration fewer is not converged: the rule is not a loose one
    short = iterate(obs, None, done.factorisations - 1, 0.01, hinges=hinges)
    assert not short.converged


def test_a_warm_start_from_another_adjustment_reaches_the_same_state(flat_12x8):
    """The corrected block's plain adjustment starts from the input's solution (its rows
    centred otherwise, its models' centroids elsewhere): the same solution as from the block's
    own coordinates, in one or two factorisations instead of four."""
    block, cfg, _ = flat_12x8
    obs = _free_obs(block, cfg)
    hinges = find_hinges(obs)
    done = iterate(obs, None, 20, 1e-6, hinges=hinges)
    moved = replace(block, xyz=block.xyz + np.array([0.01, -0.02, 0.03]) * np.sin(block.xyz / 500))
    obs2 = _free_obs(moved, cfg)
    models = obs.block_models(block.row_model)
    warm = warm_state(obs2, models, obs2.block_points, obs, models, obs.block_points, done.state)
    cold = iterate(obs2, None, 20, 1e-6, hinges=find_hinges(obs2))
    hot = iterate(obs2, warm, 20, 1e-6, hinges=find_hinges(obs2))
    assert hot.converged and hot.factorisations < cold.factorisations
    np.testing.assert_allclose(hot.state.X, cold.state.X, rtol=0, atol=1e-5)


def test_a_stalled_adjustment_stops_at_once_naming_its_models(monkeypatch):
    """An adjustment whose steps do not shrink stops after three of them (not after 20
    iterations), and the error names the model that moves, its strip, the direction and what
    control would hold it: here every step turns model 3 about x by 1 mrad."""
    from postcal.adjustment import iteration

    block, cfg, _ = _flat(2, 6, control="ends")
    real = iteration.back_substitute

    def stuck(red, du, M):
        dm, dp = real(red, du, M)
        dm = np.zeros_like(dm)
        dm[3, 3] = 1e-3
        return dm, np.zeros_like(dp)

    monkeypatch.setattr(iteration, "back_substitute", stuck)
    obs = _free_obs(block, cfg)
    done = iterate(obs, None, 20, 0.01)
    assert not done.converged and done.stalled is not None
    assert done.iterations == 4 and done.stalled.models[0] == 3
    assert done.stalled.direction == "turn about x (roll)"
    with pytest.raises(postcal.ComputationError) as err:
        postcal.solve(block, cfg)
    msg = str(err.value)
    model = str(block.model_ids[np.unique(block.row_model[obs.rows])[3]])
    assert "did not shrink" in msg and model in msg
    assert "turn about x (roll)" in msg and "height control on both sides of strip" in msg


def test_update_composes_rotations():
    """update() composes the rotations exactly (a turn of 0.3 rad twice is one of 0.6)."""
    block, cfg, _ = _flat(1, 4)
    obs = _free_obs(block, cfg)
    s = initial_state(obs)
    dm = np.zeros((obs.n_models, 7))
    dm[:, 5] = 0.3
    twice = update(update(s, dm, np.zeros_like(s.X)), dm, np.zeros_like(s.X))
    once = update(s, 2 * dm, np.zeros_like(s.X))
    np.testing.assert_allclose(twice.Q, once.Q, atol=1e-12)


def test_projection_centres_are_judged_with_their_model(flat_12x8):
    """A projection centre is an exact point of its model (weighted by exact_sd): its sd given
    the model is that tiny weight's, so the convergence rule judges the ground points and the
    models, and a centre with the model it moves with."""
    block, cfg, _ = flat_12x8
    pc = block.kind == KIND_PC
    obs = observations(block.xyz, block.row_model, block.row_point, np.arange(block.kind.size),
                       {}, model_sd(cfg), model_strip=block.model_strip, ground=~pc,
                       exact=pc, exact_sd=1e-4)
    judged = obs.judged_points()
    centre_points = np.unique(obs.point[pc[obs.rows]])
    ground_points = np.unique(obs.point[~pc[obs.rows]])
    assert centre_points.size > 0 and not judged[centre_points].any()
    assert judged[ground_points].all()
    plain = _free_obs(block, cfg)
    assert plain.judged_points().all()
