"""The rigorous (self-calibrating) method against the direct one, on adjusted blocks."""

from __future__ import annotations

import functools
import io
import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.adjustment.plain import adjust_block
from postcal.core.block import Control
from postcal.io.block import block_from_table
from postcal.simulation import BlockSpec, simulate_block

from ..conftest import TRUE, config_for, named_truth

warnings.simplefilter("ignore", postcal.PostcalWarning)
RO = ("phi1", "kappa1", "phi2", "omega2", "kappa2")


def _estimated(sol):
    return {p.name: p for p in sol.parameters
            if p.status.is_unknown}


def _adjusted_strip():
    """model.md section 5: one strip of 10 photos from the exact forward model, full control on
    the points of the first and last photo, adjusted as independent models."""
    spec = BlockSpec(strips=1, photos=10, params=TRUE)
    table, truth = simulate_block(spec)
    ends = table["point"].str.startswith(("T000", "T009"))
    table.loc[ends, "kind"] = "control"
    ids = sorted(set(table.loc[ends, "point"]))
    ctrl = Control("control.csv", np.array(ids, dtype=object),
                   np.array([truth["points"][i] for i in ids]), np.full((len(ids), 3), 0.001))
    # equal weights of model X, Y, Z: the setting the figures of model.md section 5 were made with
    cfg = config_for(spec, sd_xy=0.1, sd_z=0.1)
    first = adjust_block(postcal.read_block(io.StringIO(table.to_csv(index=False))), ctrl, cfg)
    table[["x", "y", "z"]] = first.transformed
    return postcal.read_block(io.StringIO(table.to_csv(index=False))), ctrl, cfg, truth


def test_direct_is_biased_rigorous_is_not_after_an_adjustment():
    block, ctrl, cfg, truth = _adjusted_strip()
    direct = _estimated(postcal.solve(block, cfg, method="direct").block)
    rigorous = _estimated(postcal.solve(block, cfg, method="rigorous", control=ctrl).block)
    ratio_d = {n: p.value / named_truth(n, truth["parameters"]) for n, p in direct.items()}
    # model.md section 5: -0.15, -0.17, -0.32, 1.07, -0.30 for the orientation, pa13 2.00
    assert ratio_d["phi1"] == pytest.approx(-0.15, abs=0.02)
    assert ratio_d["kappa2"] == pytest.approx(-0.30, abs=0.02)
    assert ratio_d["pa13"] == pytest.approx(2.00, abs=0.02)
    assert sum(r < 0 for r in ratio_d.values()) >= 5  # five of seven wrong in sign
    for n in RO + ("pa2",):
        assert rigorous[n].value == pytest.approx(named_truth(n, truth["parameters"]), rel=0.01)
    pa = rigorous.get("pa13") or rigorous["pa1"]
    assert pa.value == pytest.approx(8.0, rel=0.01)


def test_free_datum_loses_what_the_similarities_absorb():
    """Without control (model.md section 5): phi2, kappa2 and the common part of pa go."""
    block, _, cfg, truth = _adjusted_strip()
    result = postcal.solve(block, cfg, method="rigorous", control=None)
    assert result.adjustment_before.datum == "free"
    est = _estimated(result.block)
    assert "phi2" not in est and "kappa2" not in est
    assert result.block.parameter("phi2").status == "not_estimable"
    for n in ("phi1", "kappa1", "omega2"):
        assert est[n].value == pytest.approx(named_truth(n, truth["parameters"]), rel=0.02)


@functools.cache
def _photo_block(seed: int, strips: int, photos: int, noise: float, attitude: float = 1.0):
    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=strips, photos=photos,
                                        attitude_sd=attitude),
                   errors=replace(spec.errors, noise=noise))
    if noise == 0:  # noise-free: the control exact too
        spec = replace(spec, formation=replace(spec.formation, control_sd=1e-6))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    ctrl = sim.control_points()
    block = block_from_table(sim.block, "simulated")
    return spec, sim, block, ctrl, cfg


def _truth_of(name: str, truth: dict) -> float:
    return named_truth(name, truth)


def test_noise_free_photo_block_within_two_percent():
    """Vertical photos, relief, image x-error field, orientation bias: every estimated parameter
    within 2 % of the largest true value of its kind (the linearisation)."""
    _, sim, block, ctrl, cfg = _photo_block(2, 4, 12, 0.0, attitude=0.0)
    truth = sim.truth["parameters"]
    est = _estimated(postcal.solve(block, cfg, method="rigorous", control=ctrl).block)
    assert set(RO) <= set(est) and {"pa2", "pa13"} <= set(est)
    scale_ro = max(abs(truth[n]) for n in RO)
    scale_p = max(abs(v) for n, v in truth.items() if n[:2] in ("pa", "pb"))
    for n, p in est.items():
        scale = scale_ro if n in RO else scale_p
        assert abs(p.value - _truth_of(n, truth)) < 0.02 * scale, n


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_noisy_photo_block_within_three_sigma(seed):
    _, sim, block, ctrl, cfg = _photo_block(seed, 4, 16, 3.0)
    truth = sim.truth["parameters"]
    result = postcal.solve(block, cfg, method="rigorous", control=ctrl)
    est = _estimated(result.block)
    assert set(RO) <= set(est)
    for n, p in est.items():
        assert abs(p.value - _truth_of(n, truth)) < 3 * p.sigma, n
    direct = _estimated(postcal.solve(block, cfg, method="direct").block)
    worst = max(abs(p.value - _truth_of(n, truth)) / p.sigma for n, p in direct.items())
    assert worst > 5  # the direct method on the same data is far off


def test_check_points_reach_the_error_free_block():
    """After correction and re-adjustment the check-point RMSE is close to that of the same block
    simulated without systematic errors (same noise): within 1.2 times, as the RMS over 6
    seeds, in X, Y and Z (single seeds scatter, see the README).  The blocks hold no blunders;
    snooping is off here because on these blocks (image noise correlated through the relative
    orientation) it also rejects 2-3 % of the good tie pairs, which costs some accuracy (README)."""
    after, base, before = [], [], []
    for seed in range(1, 7):
        spec, sim, block, ctrl, cfg = _photo_block(seed, 4, 16, 3.0)
        cfg = cfg.with_overrides(estimation={"snooping": False})
        clean = simulation.simulate(spec.without_systematic_errors())
        result = postcal.solve(block, cfg, method="rigorous", control=ctrl)
        after.append(result.adjustment_after.check_rmse)
        before.append(result.adjustment_before.check_rmse)
        base.append(clean.adjustment.check_rmse)
    rms = [np.sqrt(np.mean(np.square(v), axis=0)) for v in (after, base, before)]
    ratio = rms[0] / rms[1]
    assert (ratio < 1.2).all(), ratio
    assert rms[2][2] > 2.5 * rms[1][2]  # the systematic errors mattered in the first place


def test_rigorous_report_has_the_direct_schema_and_the_adjustment():
    _, _, block, ctrl, cfg = _photo_block(1, 2, 8, 3.0)
    rep = postcal.solve(block, cfg, method="rigorous", control=ctrl).to_dict()
    assert rep["method"] == "rigorous"
    for key in ("block", "strips", "congruency", "discrepancies", "correction"):
        assert key in rep
    assert rep["block"]["parameters"]["phi1"]["status"] == "estimated"
    assert set(rep["adjustment"]) == {"before", "after"}
    assert rep["check_points"]["rmse_after"]["z"] < rep["check_points"]["rmse_before"]["z"]


@pytest.mark.parametrize("control, lost", [("ends", ["pb1", "pb3"]), ("perimeter", [])])
def test_the_run_says_what_more_control_would_determine(control, lost):
    """Control at the strip ends cannot fix the bending of the strips (pb13 against phi2, pa2,
    pb2): the notes name pb1, pb3 and what control would determine them; with control along the
    block edges nothing is missing and nothing is said."""
    spec = simulation.SimSpec(seed=1)
    spec = replace(spec, flight=replace(spec.flight, strips=2, photos=10),
                   points=replace(spec.points, control=control))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    res = postcal.solve(block_from_table(sim.block, "sim"), cfg, control=sim.control_points())
    notes = [n.text for n in res.notes if "not determined here" in n.text]
    if lost:
        assert len(notes) == 1 and f"with this control, {', '.join(lost)} are not determined" \
            in notes[0]
        assert "height control inside the strips" in notes[0]
    else:
        assert notes == []


def test_component_sub_block_is_a_corner_on_the_ground_with_alternate_directions():
    """Strips flown in alternate directions: the sub-block of the variance components takes,
    in the second strip, the models beside those of the first (in file order its first models
    lie at the other end of the block: two half strips joined by the few ties at the middle,
    whose adjustment did not converge on a 50 x 100 block), and it converges."""
    from types import SimpleNamespace

    from postcal.adjustment.adjust import control_map, observations
    from postcal.adjustment.iteration import iterate
    from postcal.config import model_sd
    from postcal.fit.rigorous import COMPONENT_MODELS, Rigorous

    spec = simulation.SimSpec(seed=2)
    spec = replace(spec, flight=replace(spec.flight, strips=2, photos=121, alternate=True))
    sim = simulation.simulate(spec)
    block = block_from_table(sim.block, "sim")
    sub = Rigorous._component_rows(SimpleNamespace(block=block), np.arange(block.kind.size))  # type: ignore[arg-type]
    models = np.unique(block.row_model[sub])
    assert 0.8 * COMPONENT_MODELS <= models.size <= 1.2 * COMPONENT_MODELS
    xs = [block.xyz[sub][block.model_strip[block.row_model[sub]] == s, 0] for s in (0, 1)]
    lo, hi = max(x.min() for x in xs), min(x.max() for x in xs)
    assert hi - lo > 0.8 * min(np.ptp(x) for x in xs)  # side by side, not end to end
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    ctrl, _, _ = control_map(block, sim.control_points(), cfg.adjustment)
    obs = observations(block.xyz, block.row_model, block.row_point, sub, ctrl, model_sd(cfg))
    assert iterate(obs, None, 20).converged


@pytest.mark.parametrize("strips, photos", [(3, 120), (30, 6), (1, 150)])
def test_component_sub_block_stays_small_and_spans_strips(strips, photos):
    """The variance components are estimated on a corner of a large block: about
    COMPONENT_MODELS models, two strips or more where there are two, whatever the strip length
    (the exact covariance is dense per model: its cost must not grow with the block)."""
    from types import SimpleNamespace

    from postcal.fit.rigorous import COMPONENT_MODELS, Rigorous

    table, _ = simulate_block(BlockSpec(strips=strips, photos=photos, seed=1))
    block = block_from_table(table, "sim")
    rows = np.arange(block.kind.size)
    sub = Rigorous._component_rows(SimpleNamespace(block=block), rows)  # type: ignore[arg-type]
    models = np.unique(block.row_model[sub])
    assert 0.8 * COMPONENT_MODELS <= models.size <= 1.2 * COMPONENT_MODELS
    assert np.unique(block.model_strip[models]).size == min(strips, max(2, round(COMPONENT_MODELS / (photos - 1))))
    # whole models, and the first ones of their strips
    assert set(np.flatnonzero(np.isin(block.row_model, models))) == set(sub)
    for s in np.unique(block.model_strip[models]):
        in_strip = np.flatnonzero(block.model_strip == s)
        assert np.array_equal(np.sort(models[block.model_strip[models] == s]),
                              in_strip[:np.sum(block.model_strip[models] == s)])


@pytest.mark.parametrize("control", [True, False])
def test_block_wise_reduction_equals_the_assembled_one(control, monkeypatch):
    """reduce() forms the normal equations block by block; on every reduction of a rigorous
    solve (12 unknowns per model with the RO errors, 7 in the plain adjustments; control or free
    datum) it equals the reduction through the sparse design (N = A^T A)."""
    from postcal.adjustment import normals as adj

    _, _, block, ctrl, cfg = _photo_block(1, 3, 8, 3.0)
    seen = []
    real = adj._reduce_blocks

    def both(obs, state, G, hinges, factor=None):
        red = real(obs, state, G, hinges, factor)
        if factor is not None or obs.datum == "strips":
            return red
        ref = adj._reduce_assembled(obs, state, G, hinges=hinges)
        seen.append((obs.n_model_unknowns, obs.datum, G is not None))
        scale = np.abs(ref.normals.N).max(initial=1.0)
        # (the projection centres weigh some 4,000 times a model point: the two orders of
        # summation agree to about 1e-8 of the largest entry)
        np.testing.assert_allclose(red.normals.N, ref.normals.N, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(red.normals.n, ref.normals.n, rtol=0,
                                   atol=1e-7 * np.abs(ref.normals.n).max(initial=1.0))
        assert red.normals.lPl == pytest.approx(ref.normals.lPl, rel=1e-9)
        assert red.normals.n_obs == ref.normals.n_obs
        np.testing.assert_array_equal(red.free, ref.free)
        for a, b in ((red.b_m, ref.b_m), (red.N_mu, ref.N_mu), (red.b_p, ref.b_p),
                     (red.d_inv, ref.d_inv), (red.N_ap.toarray(), ref.N_ap.toarray())):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-7 * np.abs(b).max(initial=1.0))
        du = np.zeros(red.normals.n.size)
        for x, y in zip(adj.back_substitute(red, du, obs.n_models),
                        adj.back_substitute(ref, du, obs.n_models)):
            # (near convergence the steps are of the size of the rounding: 1e-11 m or rad)
            np.testing.assert_allclose(x, y, rtol=0, atol=max(1e-6 * np.abs(y).max(initial=0), 1e-11))
        return red

    monkeypatch.setattr(adj, "_reduce_blocks", both)
    postcal.solve(block, cfg, method="rigorous", control=ctrl if control else None)
    assert {(12, "control" if control else "free", True), (7, "control" if control else "free",
                                                            False)} <= set(seen)
