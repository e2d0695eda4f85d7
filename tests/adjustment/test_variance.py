"""Variance components of the rigorous method (postcal.adjustment.variance) against what was simulated."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.adjustment.stochastic import S, exact_covariances, intersection_jacobian, tangent_jacobian
from postcal.core.geometry import build_geometry
from postcal.io.block import block_from_table
from postcal.simulation import BlockSpec

from ..conftest import block_of, config_for


def test_exact_covariance_is_the_propagation_of_the_image_noise():
    """Against T T^T with T = A - C N^-1 B^T s^T written out densely for each model."""
    spec = BlockSpec(strips=1, photos=4, relief=40.0, seed=3)
    block, _, _ = block_of(spec)
    geom = build_geometry(block, config_for(spec).camera.focal_length, config_for(spec).p_field)
    rows = np.arange(block.kind.size)
    for pos, cov in exact_covariances(geom, block.row_model, rows, spec.y_convention):
        rr, n = rows[pos], pos.size
        k = block.row_model[rr[0]]
        act = geom.active[rr]
        A = intersection_jacobian(geom.mL[rr], geom.nL[rr], geom.mR[rr], geom.nR[rr], geom.h[rr],
                                  geom.t[rr], spec.y_convention)
        A[~act] = 0.0
        C = A @ tangent_jacobian(geom.mL[rr], geom.nL[rr], geom.mR[rr], geom.nR[rr])
        B = np.column_stack([-geom.mL[rr] * geom.nL[rr], -geom.mL[rr], geom.mR[rr] * geom.nR[rr],
                             1 + geom.nR[rr] ** 2, geom.mR[rr]]) * act[:, None]
        big, Sb = np.zeros((3 * n, 4 * n)), np.zeros((n, 4 * n))
        for i in range(n):
            big[3 * i:3 * i + 3, 4 * i:4 * i + 4], Sb[i, 4 * i:4 * i + 4] = A[i], S
        T = np.kron(np.eye(n), geom.R[k]) @ (big - C.reshape(3 * n, 5) @ np.linalg.solve(B.T @ B, B.T @ Sb))
        assert np.allclose(cov, T @ T.T, rtol=1e-9, atol=1e-9 * np.abs(cov).max())


def _photo(seed: int, noise: float, model_noise: tuple[float, float] = (0.0, 0.0),
           strips: int = 2, photos: int = 8):
    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=strips, photos=photos),
                   errors=replace(spec.errors, noise=noise))
    sim = simulation.simulate(spec.without_systematic_errors())
    table = sim.block.copy()
    pts = (table["kind"] != "pc").to_numpy()
    rng = np.random.default_rng(100 + seed)
    sd = np.array([model_noise[0], model_noise[0], model_noise[1]])
    table.loc[pts, ["x", "y", "z"]] += rng.normal(size=(int(pts.sum()), 3)) * sd
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec)).with_overrides(
        estimation={"snooping": False})
    res = postcal.solve(block_from_table(table, "sim"), cfg, control=sim.control_points())
    vc = res.variance_components["block"]
    return vc


def test_image_noise_alone_leaves_the_model_components_at_their_floor():
    """5 um of image noise and nothing else: the image component near 5 um (within 3 of its
    sd), the planimetric and height components not significant (the split covariance gave
    2-3 cm for each)."""
    for seed in (1, 2, 3):
        vc = _photo(seed, 5.0)
        assert abs(vc.image_sd_mm - 0.005) < 3 * vc.image_sd_mm_sd, seed
        for k in ("sd_xy_m", "sd_z_m"):
            sd = getattr(vc, f"{k}_sd")
            v = getattr(vc, k)
            assert v < 0.003 or (sd is not None and v < 2.5 * sd), (seed, k, v, sd)


def test_added_model_noise_is_found_beside_the_image_noise():
    """Image noise 3 um and independent model-coordinate noise of 4 cm in X, Y and 8 cm in Z
    (a plotter's own noise), 4 strips of 12 photos: all three components recovered within 3 of
    their sd.  (On 2 strips of 8 photos the image and model components cannot be told apart:
    one of them takes the other's variance.)"""
    vc = _photo(4, 3.0, (0.04, 0.08), strips=4, photos=12)
    assert vc.held == ()
    assert abs(vc.image_sd_mm - 0.003) < 3 * vc.image_sd_mm_sd
    assert abs(vc.sd_xy_m - 0.04) < 3 * vc.sd_xy_m_sd
    assert abs(vc.sd_z_m - 0.08) < 3 * vc.sd_z_m_sd
    assert vc.sd_xy_m_sd < 0.02 and vc.sd_z_m_sd < 0.04  # and not vacuously wide


@pytest.mark.parametrize("noise", [5.0])
def test_precision_of_the_image_component_matches_its_scatter(noise):
    """The reported sd of the image component against its scatter over 12 seeds: within a
    factor 1.8 (12 seeds leave about 20 % on the empirical sd)."""
    got = [_photo(s, noise) for s in range(10, 22)]
    est = np.array([g.image_sd_mm for g in got])
    rep = np.mean([g.image_sd_mm_sd for g in got])
    ratio = rep / est.std(ddof=1)
    assert 1 / 1.8 < ratio < 1.8, ratio
    assert abs(est.mean() - noise / 1000) < 4 * est.std(ddof=1) / np.sqrt(len(est))


def test_model_noise_of_a_plain_block_is_found_by_the_rigorous_default():
    """A block with 1 cm / 2.5 cm of independent model-coordinate noise and nothing else (exact
    projection centres, no deformation, free datum): the default run finds both within 3 of
    their sd and holds the image component.  (Counted into the components, the noise-free
    projection centres pulled them to 5 and 6 mm; all eleven deformation columns, most of them
    not estimable in a free datum, took up the rest of the noise.)"""
    spec = BlockSpec(strips=6, photos=20, model_noise=(0.01, 0.025), seed=1)
    block, _, _ = block_of(spec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = postcal.solve(block, config_for(spec))
    vc = res.variance_components["block"]
    assert abs(vc.sd_xy_m - 0.01) < 3 * vc.sd_xy_m_sd and vc.sd_xy_m_sd < 0.001
    assert abs(vc.sd_z_m - 0.025) < 3 * vc.sd_z_m_sd and vc.sd_z_m_sd < 0.003
    assert vc.held == ("image",)
