"""The rigorous method's shortcuts give the numbers of the long way (docs/method.md section 6):
the strips adjusted together in one block-diagonal system give each strip's normal equations of
its own adjustment; the control test's rejections by downdates give the statistics of the
adjustment made again without the point."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.adjustment import control_tests
from postcal.adjustment.adjust import control_map, observations
from postcal.adjustment.iteration import iterate
from postcal.core.block import KIND_PC
from postcal.core.geometry import build_geometry
from postcal.fit.fitter import tie_rows
from postcal.fit.rigorous import Rigorous
from postcal.io.block import block_from_table

warnings.simplefilter("ignore", postcal.PostcalWarning)


@pytest.fixture(scope="module")
def photo():
    spec = simulation.SimSpec(seed=4)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=9))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    return block_from_table(sim.block, "photo"), cfg, sim.control_points()


def _rigorous(block, cfg, control):
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    rows, J, pairs = tie_rows(block, geom, cfg)
    return Rigorous(block, control, cfg, J, geom, rows, pairs), rows


@pytest.mark.parametrize("with_control", [True, False])
def test_the_strips_together_give_each_strip_its_own_normals(photo, with_control):
    """One system for all strips (each with its own datum: its control or its first model held)
    gives every strip the normal equations of its own adjustment, to 1e-7."""
    block, cfg, control = photo
    fitter, rows = _rigorous(block, cfg, control if with_control else None)
    together = fitter.strip_fits()
    assert together is not None and len(together) == block.n_strips
    for s in range(block.n_strips):
        alone = fitter.strip_normals(s, rows.strip_slice(s))
        a, b = together[s].normals, alone.normals
        scale = np.abs(b.N).max()
        np.testing.assert_allclose(a.N, b.N, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(a.n, b.n, rtol=0, atol=1e-7 * np.abs(b.n).max())
        assert a.lPl == pytest.approx(b.lPl, rel=1e-7)
        assert a.n_obs == b.n_obs and together[s].n_obs == alone.n_obs
        np.testing.assert_array_equal(together[s].pairs, alone.pairs)


def test_a_rejection_by_downdate_gives_the_statistics_of_the_adjustment_without_it(photo):
    """A control point 1 m off in height: the downdate that leaves it out gives the residuals,
    redundancy numbers and sigma0 of the adjustment made again without it (to 1e-3 of the
    control's sd: the adjustment without it is iterated from another linearisation point)."""
    block, cfg, control = photo
    ctrl, _, _ = control_map(block, control, cfg.adjustment)
    victim = sorted(ctrl)[len(ctrl) // 2]
    xyz, sd = ctrl[victim]
    ctrl = dict(ctrl)
    ctrl[victim] = (xyz + np.array([0.0, 0.0, 1.0]), sd)

    def fit(c):
        obs = observations(block.xyz, block.row_model, block.row_point,
                           np.arange(block.kind.size), c, (0.1, 0.15),
                           model_strip=block.model_strip, ground=block.kind != KIND_PC)
        done = iterate(obs, None, 50, 1e-8)
        return control_tests.Fitted(obs, done.state, done.red, None, done.converged)

    full = control_tests.Tested.of(fit(ctrl))
    j = int(np.flatnonzero(full.obs.point_ids[full.pts] == victim)[0])
    before = full.v.copy()
    full.leave_out(j)
    without = dict(ctrl)
    del without[victim]
    again = control_tests.Tested.of(fit(without))
    keep = np.flatnonzero(np.arange(full.pts.size) != j)
    assert np.array_equal(full.obs.point_ids[full.pts[keep]], again.obs.point_ids[again.pts])
    sd_v = np.sqrt(1 / np.where(again.w > 0, again.w, np.nan))
    ok = np.isfinite(again.v)
    assert np.nanmax(np.abs(full.v[keep] - again.v)[ok] / sd_v[ok]) < 1e-3
    # (the residuals before the downdate are far off: the test can fail)
    assert np.nanmax(np.abs(before[keep] - again.v)[ok] / sd_v[ok]) > 0.1
    # (the redundancy numbers and sigma0 move with the linearisation point: 1e-5 for a 1 m error)
    np.testing.assert_allclose(full.redundancy()[keep], again.redundancy(), rtol=1e-4, atol=1e-9)
    assert full.sigma0() == pytest.approx(again.sigma0(), rel=1e-4)
    assert full.dof == again.dof
