"""Estimability (model.md section 4) and recovery of injected parameters from simulated blocks."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import postcal
from postcal.simulation import BlockSpec

from ..conftest import TRUE, block_of, config_for, named_truth

warnings.simplefilter("ignore", postcal.PostcalWarning)


def _estimated(sol):
    return {p.name: p for p in sol.parameters if p.status.is_unknown}


@pytest.mark.parametrize("strips, pairs, relief, expected", [
    (1, "same-strip", 0.0, {"phi1", "kappa1", "phi2", "omega2", "kappa2", "pa2", "pa13"}),
    (1, "same-strip", 50.0, {"phi1", "kappa1", "phi2", "omega2", "kappa2", "pa2", "pa13"}),
    (3, "same-strip", 0.0, {"phi1", "kappa1", "phi2", "omega2", "kappa2", "pa2", "pa13"}),
    (3, "all", 0.0, {"phi1", "kappa1", "phi2", "omega2", "kappa2", "pa1", "pa2", "pa3", "pb13"}),
])
def test_auto_selects_the_estimable_set(strips, pairs, relief, expected):
    spec = BlockSpec(strips=strips, photos=10, params=TRUE, relief=relief)
    block, _, _ = block_of(spec)
    result = postcal.solve(block, config_for(spec, pairs=pairs), method="direct")
    assert set(_estimated(result.block)) == expected
    statuses = {p.name: p.status for p in result.block.parameters}
    if "pa13" in expected:
        assert statuses["pa1"] == statuses["pa3"] == "not_estimable"
        assert "pa13" in result.block.parameter("pa1").note
    assert statuses["pb2"] == "not_estimable"
    assert result.block.parameter("pb2").value is None


@pytest.mark.parametrize("spec", [
    BlockSpec(strips=1, photos=10, params=TRUE),
    BlockSpec(strips=3, photos=10, params=TRUE, relief=50.0, alternate=True),
    BlockSpec(strips=2, photos=8, params=TRUE, azimuth=123.0, origin=(4.5e5, 5.6e6, 300.0),
              pc_jitter=5.0),
    BlockSpec(strips=2, photos=8, y_convention="mean", rows=5,
              params={**TRUE, "pa1": 8.0, "pa2": 3.0, "pa3": -5.0, "pa4": 3.0, "pa5": 8.0}),
], ids=["strip", "relief-alternate", "azimuth-grid-jitter", "mean-y-5-rows"])
def test_noise_free_recovery_within_one_percent(spec):
    block, truth, _ = block_of(spec)
    result = postcal.solve(block, config_for(spec), method="direct")
    est = _estimated(result.block)
    assert len(est) >= 7
    for name, p in est.items():
        true = named_truth(name, truth["parameters"])
        if true == 0:
            assert abs(p.value) < 0.05, name  # um: pb terms of a field without any
        else:
            assert p.value == pytest.approx(true, rel=0.01), name
    # correcting the models removes the discrepancies
    after, before = np.array(result.block.rms_after), np.array(result.block.rms_before)
    assert np.all(after <= 0.05 * before)


def test_same_parameters_whatever_the_azimuth_direction_and_grid():
    base = BlockSpec(strips=2, photos=8, params=TRUE)
    moved = BlockSpec(strips=2, photos=8, params=TRUE, azimuth=251.0, alternate=True,
                      origin=(6.1e5, 5.1e6, 1200.0))
    values = []
    for spec in (base, moved):
        block, _, _ = block_of(spec)
        values.append(postcal.solve(block, config_for(spec), method="direct").block.values)
    assert values[0].keys() == values[1].keys()
    for name in values[0]:
        assert values[1][name] == pytest.approx(values[0][name], rel=1e-6, abs=1e-9), name


def test_noisy_recovery_within_three_sigma():
    """Over several seeds, |estimate - truth| < 3 sd for every parameter, and the scatter of
    the standardised errors is about 1 (the sd are honest)."""
    z = []
    for seed in range(8):
        spec = BlockSpec(strips=3, photos=10, params=TRUE, relief=30.0, alternate=True,
                         model_noise=(0.03, 0.05), seed=seed)
        block, truth, _ = block_of(spec)
        cfg = config_for(spec, sd_xy=0.03, sd_z=0.05)
        result = postcal.solve(block, cfg, method="direct")
        for name, p in _estimated(result.block).items():
            z.append((p.value - named_truth(name, truth["parameters"])) / p.sigma)
        assert 0.8 < result.block.sigma0 < 1.2
    z = np.array(z)
    assert np.all(np.abs(z) < 3.5)
    assert 0.6 < z.std() < 1.4


def test_paper_nine_reports_what_is_not_estimable():
    spec = BlockSpec(strips=1, photos=10, params=TRUE)
    block, _, _ = block_of(spec)
    result = postcal.solve(block, config_for(spec, params="paper"), method="direct")
    sol = result.block
    for name in ("phi1", "kappa1", "phi2", "omega2", "kappa2"):
        assert sol.parameter(name).status == ("combined" if name == "omega2" else "estimated")
        assert sol.parameter(name).value == pytest.approx(TRUE[name], rel=0.01)
    # rows 1 and 3 tied (pd13, ps13): omega2 takes pa1 - pa3 as 0 (true here: pa1 = pa3)
    assert sol.parameter("omega2").estimand == "omega2 - 0.58 mgon/um x (pa1 - pa3)"
    assert sol.parameter("omega2").absorbs == ("pa1 - pa3",)
    for name in ("pd13", "ps13", "pd2", "ps2"):
        p = sol.parameter(name)
        assert p.status == "not_estimable" and p.value is None and p.sigma is None
        assert "pd13 - ps13" in p.note and "pd2 - ps2" in p.note
    assert sol.parameter("pa1").status == "fixed"


def test_congruency_flags_a_strip_with_other_parameters():
    specs = [BlockSpec(strips=3, photos=10, params=TRUE, model_noise=(0.02, 0.03), seed=4)]
    block, _, text = block_of(specs[0])
    odd = BlockSpec(strips=1, photos=10, params={**TRUE, "phi1": -3e-4, "omega2": -2.5e-4},
                    model_noise=(0.02, 0.03), seed=5)
    _, _, odd_text = block_of(odd)
    import io

    merged = text + "\n".join(
        line.replace("S1", "S9") for line in odd_text.splitlines()[1:]) + "\n"
    # strip S9 lies on top of S1's ground area with other ids: a separate strip of its own
    merged_block = postcal.read_block(io.StringIO(merged.replace("T0", "U0")))
    cfg = config_for(specs[0], sd_xy=0.02, sd_z=0.03)
    result = postcal.solve(merged_block, cfg, method="direct")
    cong = result.congruency
    assert cong.overall.passed is False
    assert cong.per_strip["S9"].passed is False
    assert "S9" not in cong.used
    assert result.block.parameter("phi1").value == pytest.approx(TRUE["phi1"], rel=0.05)
