"""The independent-model adjustment against exact synthetic cases (model.md section 7)."""

from __future__ import annotations

import io
import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal.adjustment.plain import adjust_block
from postcal.core.block import Control
from postcal.core.rotations import rotate
from postcal.simulation import BlockSpec, similarity_fit, simulate_block

warnings.simplefilter("ignore", postcal.PostcalWarning)


def _perturbed(spec: BlockSpec, seed: int = 4, shift: float = 0.5, angle: float = 1e-3):
    """A block whose every model is moved by a random, known similarity."""
    table, truth = simulate_block(spec)
    rng = np.random.default_rng(seed)
    for _, g in table.groupby("model"):
        xyz = g[["x", "y", "z"]].to_numpy()
        c = xyz.mean(axis=0)
        s = 1 + rng.normal(0, angle)
        table.loc[g.index, ["x", "y", "z"]] = (c + rng.normal(0, shift, 3)
                                               + s * rotate(xyz - c, rng.normal(0, angle, 3)))
    return table, truth


def _with_control(table, truth, control_cols=("T000", "T009"), check_col="T005", sd=0.001):
    pts = truth["points"]
    table = table.copy()
    table.loc[table["point"].str.startswith(control_cols), "kind"] = "control"
    table.loc[table["point"].str.startswith(check_col), "kind"] = "check"
    ids = sorted(set(table.loc[table["kind"].isin(["control", "check"]), "point"]))
    ctrl = Control("control.csv", np.array(ids, dtype=object), np.array([pts[i] for i in ids]),
                   np.full((len(ids), 3), sd))
    return table, ctrl


def _read(table):
    return postcal.read_block(io.StringIO(table.to_csv(index=False)))


CFG = postcal.config_from_mapping({"camera": {"focal_length": 152.0}})
SPEC = BlockSpec(strips=2, photos=10, relief=30.0, origin=(500000.0, 5200000.0, 300.0), seed=3)


def test_known_similarities_are_undone():
    table, truth = _perturbed(SPEC)
    table, ctrl = _with_control(table, truth)
    result = adjust_block(_read(table), ctrl, CFG)
    assert result.converged and result.iterations <= 5
    assert result.datum == "control"
    # undeformed models: every row back on its true point, zero residuals, sigma0 ~ 0
    truth_xyz = np.array([truth["points"].get(p, [np.nan] * 3) for p in table["point"]])
    tie = np.isfinite(truth_xyz[:, 0])
    assert np.abs(result.transformed[tie] - truth_xyz[tie]).max() < 1e-6
    assert np.nanmax(np.abs(result.residuals)) < 1e-6
    assert result.sigma0 < 1e-6
    assert max(result.check_rmse) < 1e-6 and result.counts["check_points"] == 5


def test_converged_output_is_a_fixed_point():
    table, truth = _perturbed(replace(SPEC, params={"phi1": 2e-4, "pa2": -6.0}))
    table, ctrl = _with_control(table, truth)
    first = adjust_block(_read(table), ctrl, CFG)
    again = table.copy()
    again[["x", "y", "z"]] = first.transformed
    second = adjust_block(_read(again), ctrl, CFG)
    assert second.iterations == 1
    assert np.abs(second.transformed - first.transformed).max() < 1e-6
    assert second.sigma0 == pytest.approx(first.sigma0, rel=1e-6)


def test_free_datum_keeps_the_shape():
    table, truth = _perturbed(SPEC)
    result = adjust_block(_read(table), None, CFG)
    assert result.datum == "free"
    assert np.nanmax(np.abs(result.residuals)) < 1e-6
    # the datum is the first model's: the points equal the truth up to one similarity
    ids = [p for p in result.point_ids if p in truth["points"]]
    idx = [list(result.point_ids).index(p) for p in ids]
    P, T = result.points[idx], np.array([truth["points"][p] for p in ids])
    assert np.abs(similarity_fit(P, T) - T).max() < 1e-6


def test_sigma0_matches_the_model_coordinate_noise():
    """Independent model-coordinate noise of known sd: sigma0 near 1 with those weights."""
    spec = replace(SPEC, strips=3, photos=14, model_noise=(0.1, 0.15), seed=5)
    table, truth = _perturbed(spec)
    table, ctrl = _with_control(table, truth, check_col="T007")
    result = adjust_block(_read(table), ctrl, CFG)
    assert 0.85 < result.sigma0 < 1.15
    # check-point RMSE computed from the reported errors, by hand
    e = np.array(list(result.check_errors.values()))
    assert result.check_rmse == pytest.approx(tuple(np.sqrt((e ** 2).mean(axis=0))))


def test_unconnected_model_is_a_computation_error():
    table, truth = _perturbed(SPEC)
    lone = table["model"] == "S1M05"
    table.loc[lone & (table["kind"] != "pc"), "point"] += "_alone"
    with pytest.raises(postcal.ComputationError, match="singular"):
        adjust_block(_read(table), None, CFG)
