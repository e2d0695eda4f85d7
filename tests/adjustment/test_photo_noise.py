"""The photo-level image noise of a formed block (postcal.adjustment.photo_noise) against a brute-force
propagation: every photo measurement moved in turn and the block formed again by postcal form."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.adjustment.photo_noise import model_photos, photo_noise
from postcal.adjustment.stochastic import exact_covariances
from postcal.core.geometry import build_geometry
from postcal.formation import form, inputs
from postcal.formation.camera import InteriorOrientation
from postcal.io.block import block_from_table

F = 152.0
H = 1e-4  # mm: the step of the finite differences


@pytest.fixture(scope="module")
def formed():
    spec = simulation.SimSpec(seed=5)
    spec = replace(spec, flight=replace(spec.flight, strips=2, photos=3),
                   points=replace(spec.points, pass_points=1))
    lay = simulation.photo_layout(spec, np.random.default_rng(spec.seed))
    ip, jp, xy = simulation.photo_measurements(spec, lay)
    meas = inputs.Measurements("m", np.array(lay.photo_ids, dtype=object)[ip],
                             np.array(lay.point_ids, dtype=object)[jp], xy,
                             np.full(ip.size, 0.003), np.arange(ip.size) + 2)
    flight = simulation.flight_of(lay)  # in flight order (the second strip flown back)
    camera = InteriorOrientation("c", F)
    settings = form.FormSettings(snooping=False)
    result = form.form_block(meas, camera, flight, settings)
    block = block_from_table(result.block.astype({"x": float, "y": float, "z": float}), "formed")
    return meas, camera, flight, settings, block


def _brute_force(meas, camera, flight, settings, block) -> np.ndarray:
    """(3n, 2m) d(row coordinates) / d(image x, y of each measurement), by forming the block
    again with each measurement moved; measurements of photos that share no model move
    together (one per photo of every third photo of a strip)."""
    base = block.xyz
    position = {p: i for _, photos in flight.strips for i, p in enumerate(photos)}
    cls = np.array([position[p] % 3 for p in meas.photo])
    slot = np.zeros(meas.photo.size, dtype=int)
    count: dict[str, int] = {}
    for i, p in enumerate(meas.photo):
        slot[i] = count.get(p, 0)
        count[p] = slot[i] + 1
    left, right = model_photos(block)
    out = np.zeros((3 * block.kind.size, 2 * meas.photo.size))
    for c in range(3):
        for s in range(slot.max() + 1):
            moved = np.flatnonzero((cls == c) & (slot == s))
            if moved.size == 0:
                continue
            of_photo = {meas.photo[i]: i for i in moved}
            for axis in range(2):
                xy = meas.xy.copy()
                xy[moved, axis] += H
                b = form.form_block(replace(meas, xy=xy), camera, flight, settings).block
                d = (b[["x", "y", "z"]].to_numpy(dtype=float) - base) / H
                for r in range(block.kind.size):
                    k = block.row_model[r]
                    for photo in (left[k], right[k]):
                        if photo in of_photo:
                            out[3 * r:3 * r + 3, 2 * of_photo[photo] + axis] = d[r]
    return out


def test_photo_covariance_matches_a_brute_force_propagation(formed):
    meas, camera, flight, settings, block = formed
    cfg = postcal.config_from_mapping({"camera": {"focal_length": F}})
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    noise = photo_noise(block, geom, "left")
    sd = 0.003
    cov = (sd / F) ** 2 * noise.covariance().toarray()
    Jb = _brute_force(meas, camera, flight, settings, block) * sd
    brute = Jb @ Jb.T
    scale = np.sqrt(np.outer(np.diag(brute), np.diag(brute))) + 1e-30
    active = np.repeat(block.kind != 3, 3)
    rel = np.abs(cov - brute)[np.ix_(active, active)] / scale[np.ix_(active, active)]
    same = np.equal.outer(np.repeat(block.row_model, 3), np.repeat(block.row_model, 3))
    across = ~same[np.ix_(active, active)]
    # the vertical-photo approximation (attitudes of 1 gon, points up to the format's edge):
    # 99 % of the entries within 0.07 of the correlation scale, none beyond 0.15; between
    # models (what the shared photos add) within 0.06
    assert np.percentile(rel, 99) < 0.07, np.percentile(rel, 99)
    assert rel.max() < 0.15, rel.max()
    assert rel[across].max() < 0.06, rel[across].max()
    # the rows of one point in two models that share a photo are correlated (about 0.25 in height here):
    # the correlation of their heights, by brute force and propagated
    left, right = model_photos(block)
    corr = []
    for a in range(block.n_models):
        for b in np.flatnonzero(left == right[a]):
            ra = np.flatnonzero((block.row_model == a) & (block.kind != 3))
            rb = np.flatnonzero((block.row_model == b) & (block.kind != 3))
            for ia in ra[np.isin(block.row_point[ra], block.row_point[rb])]:
                ib = rb[block.row_point[rb] == block.row_point[ia]][0]
                za, zb = 3 * ia + 2, 3 * ib + 2
                corr.append([m[za, zb] / np.sqrt(m[za, za] * m[zb, zb]) for m in (brute, cov)])
    corr_ = np.array(corr)
    assert corr_.shape[0] >= 4 and np.abs(corr_[:, 0]).min() > 0.2, corr_
    assert np.abs(corr_[:, 1] - corr_[:, 0]).max() < 0.02, corr_


def test_within_a_model_the_photo_covariance_is_the_model_covariance(formed):
    *_, block = formed
    cfg = postcal.config_from_mapping({"camera": {"focal_length": F}})
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    cov = photo_noise(block, geom, "left").covariance().toarray()
    rows = np.flatnonzero(block.kind != 3)
    for pos, blk in exact_covariances(geom, block.row_model, rows, "left"):
        eq = (3 * rows[pos][:, None] + np.arange(3)).ravel()
        np.testing.assert_allclose(cov[np.ix_(eq, eq)], blk, rtol=1e-4,
                                   atol=1e-4 * np.abs(blk).max())
