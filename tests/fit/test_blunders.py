"""Data snooping, reliability and the statistical tests of the parameters."""

from __future__ import annotations

import io
import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal.simulation import BlockSpec, simulate_block

from ..conftest import TRUE, config_for, named_truth

SD = (0.05, 0.08)  # model-coordinate noise in XY and Z, m
SPEC = BlockSpec(strips=4, photos=40, params=TRUE, model_noise=SD, relief=20.0, seed=11)


def _config(**estimation):
    # the discrepancy of two independent model points has sqrt(2) times their sd
    return config_for(SPEC, sd_xy=SD[0], sd_z=SD[1], **estimation)


def _blundered(share=0.01, seed=5):
    """1 % of the tie points get a gross error of 10 to 50 sigma in one coordinate of one of the
    models that hold them; only points that enter a same-strip pair (the paper's observations)
    are candidates: a blunder elsewhere does not reach the estimation and cannot be found."""
    table, truth = simulate_block(SPEC)
    rng = np.random.default_rng(seed)
    tie = np.flatnonzero((table["kind"] == "tie").to_numpy())
    paired = table.iloc[tie].groupby(["strip", "point"])["model"].transform("size").to_numpy() > 1
    points = np.unique(table["point"].to_numpy()[tie[paired]])
    chosen = rng.choice(points, size=max(1, int(share * points.size)), replace=False)
    hit = np.array([rng.choice(tie[paired][table["point"].to_numpy()[tie[paired]] == p])
                    for p in chosen])
    axis = rng.integers(0, 3, size=hit.size)
    sigma = np.sqrt(2) * np.array([SD[0], SD[0], SD[1]])[axis]
    size = rng.uniform(10, 50, size=hit.size) * sigma * rng.choice([-1, 1], size=hit.size)
    for r, a, s in zip(hit, axis, size):
        table.iloc[r, table.columns.get_loc("xyz"[a])] += s
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    return block, truth, set(chosen), points.size


def _within_3_sigma(sol, truth):
    out = {}
    for p in sol.parameters:
        if p.status.is_unknown:
            out[p.name] = abs(p.value - named_truth(p.name, truth)) / p.sigma
    return out


def test_snooping_finds_the_blunders_and_keeps_the_good_points():
    block, truth, bad, n_tie = _blundered()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, _config(), method="direct")
    found = {b.point for b in result.blunders}
    assert bad <= found, f"missed {bad - found}"
    false = found - bad
    assert len(false) <= 0.005 * n_tie
    z = _within_3_sigma(result.block, truth["parameters"])
    assert max(z.values()) < 3, z
    assert 0.85 < result.block.sigma0 < 1.15
    assert result.block.global_test.passed
    b = result.blunders[0]
    assert set(b.to_dict()) == {"point", "models", "residual", "normalised_residual",
                                "redundancy", "found_in"}
    assert b.normalised_residual > 3.59 and len(b.models) == 2


def test_without_snooping_the_same_block_fails():
    block, truth, bad, _ = _blundered()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, _config(snooping=False), method="direct")
    assert result.blunders == ()
    assert result.block.sigma0 > 1.2  # inflated by the gross errors
    assert not result.block.global_test.passed


def test_clean_block_rejects_almost_nothing():
    table, truth = simulate_block(SPEC)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, _config(), method="direct")
    assert len(result.blunders) <= 0.005 * (table["kind"] == "tie").sum()
    rel = result.reliability
    assert 0.5 < rel.redundancy["mean"] <= 1.0
    # MDB = delta0 sigma0 sd / sqrt(r): about 4.13 * 0.07 m for a redundancy near 1
    assert 0.25 < rel.mdb_m["x"]["median"] < 0.5
    assert rel.per_pair is not None and len(rel.per_pair["index"]) == rel.pairs


def test_global_test_flags_wrong_a_priori_sd():
    table, _ = simulate_block(SPEC)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    cfg = config_for(SPEC, sd_xy=0.02 / np.sqrt(2), sd_z=0.03 / np.sqrt(2))  # far too optimistic
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the library issues no warning: its findings are records
        result = postcal.solve(block, cfg, method="direct")
    found = [d for d in result.diagnostics if d.code == "data.global-test-failed"]
    assert len(found) == 1 and "global test" in found[0].text
    assert found[0].category is postcal.DataWarning
    assert not result.block.global_test.passed
    assert result.block.global_test.sigma0_ratio > 2


def test_t_tests_and_auto_significant():
    """pb13 is estimable with all pairs but truly zero: insignificant, and auto-significant
    removes it (and only insignificant ones)."""
    spec = BlockSpec(strips=3, photos=12, params=TRUE, model_noise=SD, seed=2)
    table, truth = simulate_block(spec)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        auto = postcal.solve(block, config_for(spec, pairs="all"), method="direct")
        sig = postcal.solve(block, config_for(spec, pairs="all", params="auto-significant"), method="direct")
    pb = auto.block.parameter("pb13")
    assert pb.status == "tied" and pb.significant is False
    assert auto.block.parameter("phi1").significant is True
    kept = {p.name for p in sig.block.parameters if p.status.has_value}
    assert "pb13" not in kept and {"phi1", "kappa1", "omega2", "kappa2"} <= kept
    dropped = {p.name for p in auto.block.parameters
               if p.status.is_unknown} - kept
    assert all(auto.block.parameter(n).significant is False for n in dropped)
    assert all(p.significant for p in sig.block.parameters
               if p.status.is_unknown)
    # the rows of what the t tests removed: fixed, saying why (not "not determined")
    for n in ("pb1", "pb3"):
        p = sig.block.parameter(n)
        assert p.status == "fixed" and "not significant (as pb13)" in p.note, (n, p)


def test_strong_correlation_is_a_warning():
    table, _ = simulate_block(SPEC)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    result = postcal.solve(block, _config(correlation_warning=0.5), method="direct")
    found = [d for d in result.diagnostics if d.code == "correlation.above-limit"]
    assert found and all("correlated" in d.text and len(d.ids) == 2 for d in found)
    assert all(d.text in result.to_dict()["warnings"] for d in found)


@pytest.mark.parametrize("method", ["huber", "danish"])
def test_robust_alternative(method):
    block, truth, bad, _ = _blundered()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, _config(snooping=False, robust=method), method="direct")
    z = _within_3_sigma(result.block, truth["parameters"])
    assert max(z.values()) < 3, z
    if method == "danish":  # redescending: the gross errors end with (almost) no weight
        assert bad <= {b.point for b in result.blunders}


def test_rigorous_method_screens_blunders_first():
    """A gross error in an adjusted block: found on the tie pairs, its model points left out of
    the self-calibrating adjustment, the parameters unharmed."""
    from postcal import simulation
    from postcal.io.block import block_from_table

    spec = simulation.SimSpec(seed=3)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=12),
                   errors=replace(spec.errors, noise=0.5))
    sim = simulation.simulate(spec)
    table = sim.block.copy()
    tie = np.flatnonzero((table["kind"] == "tie").to_numpy())
    hit = tie[len(tie) // 2]
    table.iloc[hit, table.columns.get_loc("z")] += 1.5  # metres
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    ctrl = sim.control_points()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clean = postcal.solve(block_from_table(sim.block, "clean"), cfg, method="rigorous", control=ctrl)
        bad = postcal.solve(block_from_table(table, "blunder"), cfg, method="rigorous", control=ctrl)
        off = postcal.solve(block_from_table(table, "blunder"), cfg.with_overrides(
            estimation={"snooping": False}), method="rigorous", control=ctrl)
    assert table["point"].iloc[hit] in {b.point for b in bad.blunders}
    for n in ("phi1", "kappa1", "omega2"):
        ref = clean.block.parameter(n)
        assert abs(bad.block.parameter(n).value - ref.value) < ref.sigma
    # left in, the gross error is taken for height noise (the components are estimated): the
    # height component and the sd of the parameters grow
    vc_off, vc_bad = off.variance_components["block"], bad.variance_components["block"]
    assert vc_off.sd_z_m > 5 * vc_bad.sd_z_m
    assert off.block.parameter("phi1").sigma > 3 * bad.block.parameter("phi1").sigma


def test_screening_never_leaves_a_junction_hinged():
    """Gross errors in both side points of one junction: rejecting both would leave the two
    models tied by the nadir point and the projection centre only (one vertical line) and the
    free strip's tail could turn; one of them stays in, reported as such."""
    spec = BlockSpec(strips=1, photos=10, params=TRUE, model_noise=(0.01, 0.01), seed=4)
    table, _ = simulate_block(spec)
    hit = (table["model"] == "S1M05") & table["point"].isin(["T005_-01", "T005_+01"])
    table.loc[hit, "z"] += 2.0
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    cfg = _config().with_overrides(p_field={"x_node": spec.x_node, "y_node": spec.y_node})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, cfg, method="rigorous", control=None)
    notes = {b.point: b.found_in for b in result.blunders}
    assert {"T005_-01", "T005_+01"} <= set(notes)
    assert sum("kept in the adjustment" in n for n in notes.values()) == 1


def test_variance_components_recover_the_noise_of_each_group():
    """Model noise 2 cm in XY and 6 cm in Z, equal a priori weights: the components give the
    two sd (a discrepancy has sqrt(2) times them) and sigma0 near 1 after reweighting."""
    spec = BlockSpec(strips=3, photos=30, params=TRUE, model_noise=(0.02, 0.06), seed=8)
    table, truth = simulate_block(spec)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    cfg = config_for(spec, snooping=False)  # sd not given: estimated
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, cfg, method="direct")
    vc = result.variance_components["block"]
    assert vc.sd_xy_m == pytest.approx(0.02, rel=0.1)  # sd of one model coordinate
    assert vc.sd_z_m == pytest.approx(0.06, rel=0.1)
    assert 0.9 < result.block.sigma0 < 1.1
    z = _within_3_sigma(result.block, truth["parameters"])
    assert max(z.values()) < 3
    assert "[[Variance components]]" in postcal.summary(result)
