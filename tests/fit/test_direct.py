"""The direct fitter (postcal.fit.direct.Direct) against independent computations: the normal
equations rebuilt with numpy from the whitened tie-pair rows, least squares solved with numpy,
a hand-built design with a known null space, Helmert's variance components iterated here, and
simulated blocks with a known truth (docs/method.md sections 5, 6.1 and 8)."""

from __future__ import annotations

import io
import math
import warnings

import numpy as np
import pytest
from scipy.stats import norm

import postcal
from postcal.core.geometry import build_geometry
from postcal.core.parameters import Parameterisation, base_names
from postcal.fit.direct import Direct
from postcal.fit.fitter import Rows, tie_rows
from postcal.fit.selection import Setup
from postcal.simulation import BlockSpec, simulate_block

from ..conftest import TRUE, config_for, named_truth
from ..reference import Z_PAIR_0_001, Z_POWER_0_80

# the critical |w| of a pair at alpha0 = 0.001 (Sidak over its 3 rows), full precision for the
# closed-form truncation below; the 5 digits of the table would move tau by ~4e-7
K_PAIR = float(norm.isf((1.0 - (1.0 - 0.001) ** (1.0 / 3.0)) / 2.0))

F = 152.0
K = len(base_names(3))
RO5 = ("phi1", "kappa1", "phi2", "omega2", "kappa2")
SD = (0.03, 0.05)  # model noise of the seeded blocks: sd of one model coordinate XY, Z (m)


def _read(table):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # points seen in one model only: not part of the test
        return postcal.read_block(io.StringIO(table.to_csv(index=False)))


def _direct(block, cfg):
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    rows, _, pairs = tie_rows(block, geom, cfg)
    return Direct(rows, pairs, block, Setup(cfg, geom.focal_length)), rows, pairs


def _obs(pairs: np.ndarray) -> np.ndarray:
    """The three rows (DX, DY, DZ) of each tie pair."""
    return (3 * np.asarray(pairs)[:, None] + np.arange(3)).ravel()


def _assert_normals(neq, A: np.ndarray, l: np.ndarray) -> None:
    """``neq`` equals A^T A, A^T l, l^T l: the same sums in another order, so agreement to
    1e-10 of the largest entry (rounding of ~1e2 terms of O(1e8) is ~1e-14 relative)."""
    N, n = A.T @ A, A.T @ l
    assert neq.n_obs == l.size
    np.testing.assert_allclose(neq.N, N, rtol=0, atol=1e-10 * np.abs(N).max())
    np.testing.assert_allclose(neq.n, n, rtol=0, atol=1e-10 * np.abs(n).max())
    assert neq.lPl == pytest.approx(float(l @ l), rel=1e-10)


# --- the normal equations -----------------------------------------------------------------

def test_the_critical_value_is_the_table_value():
    assert K_PAIR == pytest.approx(Z_PAIR_0_001, abs=1e-4)


def test_strip_and_block_normals_are_those_of_the_whitened_rows():
    spec = BlockSpec(strips=3, photos=8, params=TRUE, model_noise=SD, seed=4)
    table, _ = simulate_block(spec)
    block = _read(table)
    cfg = config_for(spec, *SD)
    d, rows, _ = _direct(block, cfg)
    # the whitening, independently: a discrepancy of two model coordinates has sqrt(2) sd
    sd = math.sqrt(2.0) * np.array([SD[0], SD[0], SD[1]])
    np.testing.assert_allclose(rows.lw, (rows.D / sd).ravel(), rtol=1e-12)
    fits = d.strip_fits()  # the stacked path (sd given, snooping, auto)
    assert fits is not None and len(fits) == 3
    for s, fit in enumerate(fits):
        part = rows.strip_slice(s)
        assert fit.pairs.tolist() == list(range(part.start, part.stop))  # nothing rejected
        o = _obs(fit.pairs)
        _assert_normals(fit.normals, rows.Aw[o], rows.lw[o])
        # the per-axis sums of the stacked path, each against its own rows
        assert fit.axes is not None
        for a in range(3):
            oa = o[a::3]
            np.testing.assert_allclose(fit.axes[0][a], rows.Aw[oa].T @ rows.Aw[oa],
                                       atol=1e-10 * np.abs(fit.normals.N).max())
        # the strip on its own (the path of a strip whose snooping rejects) gives the same
        _assert_normals(d.strip_normals(s, part).normals, rows.Aw[o], rows.lw[o])
    every = np.arange(rows.D.shape[0])
    blk = d.block_normals(np.ones(3, dtype=bool), every)
    assert blk.pairs.size == every.size and not d.blunders
    _assert_normals(blk.normals, rows.Aw, rows.lw)
    # a deliberately wrong whitening (the height sd for X, Y too) is caught by the same check
    wrong = (rows.D / (math.sqrt(2.0) * SD[1])).ravel()
    with pytest.raises(AssertionError):
        _assert_normals(blk.normals, rows.Aw, wrong)


def _strip_fits(d: Direct, stacked: bool) -> list:
    """The strip solutions: all at once (the stacked form, each strip done there) or one by one
    (the path of a strip whose snooping rejects)."""
    if stacked:
        fits = d.strip_fits()
        assert fits is not None and all(f.axes is not None for f in fits)
        return fits
    return [d.strip_normals(s, d.rows.strip_slice(s)) for s in range(d.blk.n_strips)]


@pytest.mark.parametrize("stacked", [True, False], ids=["stacked", "one-by-one"])
def test_normals_with_estimated_components_are_the_rows_reweighted(stacked):
    spec = BlockSpec(strips=2, photos=10, params=TRUE, model_noise=SD, seed=6)
    table, _ = simulate_block(spec)
    d, rows, _ = _direct(_read(table), config_for(spec))  # sd not given: components xy, z
    fits = _strip_fits(d, stacked)
    tau = _tau(K_PAIR)
    for s, fit in enumerate(fits):
        rec = d.components[str(d.blk.strip_ids[s])]
        # the record reports s^2 / tau (kept pairs); the rows were weighted by 1 / s^2
        s2 = np.array([rec.variance_factor["xy"], rec.variance_factor["z"]]) * tau
        o = _obs(fit.pairs)
        w = np.tile(1.0 / np.sqrt(s2[[0, 0, 1]]), fit.pairs.size)
        _assert_normals(fit.normals, rows.Aw[o] * w[:, None], rows.lw[o] * w)
        # estimability is judged on the a priori normals
        Nr = rows.Aw[o].T @ rows.Aw[o]
        np.testing.assert_allclose(fit.normals.rank_matrix, Nr, atol=1e-10 * np.abs(Nr).max())


# --- a hand-built design with a known null space ------------------------------------------------

def test_hand_built_rows_with_a_null_space_choose_around_it():
    """Rows built here: random columns scaled like the real ones, pa3's column equal to pa1's
    (null direction pa1 - pa3) and no pb columns; l = A x + unit noise.  The fitter's normals
    are A^T A, its choice leaves pa1 and pa3 apart and the pb out, and the estimate on its set
    is numpy's least squares on A T."""
    rng = np.random.default_rng(11)
    spec = BlockSpec(strips=1, photos=10, params=TRUE)
    table, _ = simulate_block(spec)
    block = _read(table)
    cfg = config_for(spec, *SD)
    d0, rows0, pairs = _direct(block, cfg)
    p = rows0.D.shape[0]
    scale = Parameterisation.of(base_names(3), 3).tangent_scale(F)
    A = rng.normal(size=(3 * p, K)) / scale
    names = base_names(3)
    A[:, names.index("pa3")] = A[:, names.index("pa1")]
    A[:, 8:] = 0.0  # pb1..pb3 not observed
    x = np.array([TRUE.get(n, 0.0) for n in names])
    l = A @ x + rng.normal(size=3 * p)
    rows = Rows(A, l, l.reshape(p, 3) * rows0.sd, rows0.sd, rows0.strip, rows0.strip_b,
                rows0.same, rows0.bounds)
    d = Direct(rows, pairs, block, d0.setup)
    fit = d.strip_normals(0, rows.strip_slice(0))
    keep = _obs(fit.pairs)
    _assert_normals(fit.normals, A[keep], l[keep])
    prm = fit.param
    assert prm is not None
    chosen = set(prm.names)
    assert not {"pa1", "pa3"} <= chosen  # the null direction is not asked for
    assert not any(n.startswith("pb") for n in chosen)
    assert {"pa13", "pa2", *RO5} <= chosen  # everything the design determines is
    # the estimate on the chosen set: numpy's least squares of the same rows
    xs = np.linalg.lstsq(A[keep] @ prm.T, l[keep], rcond=None)[0]
    est = d.setup.solve(fit.normals, prm)
    np.testing.assert_allclose(est.values, xs, rtol=1e-8, atol=1e-12 * np.abs(xs).max())
    # and it is the truth within 5 sd (unit-variance noise: sd = sqrt(diag((A T)^T A T)^-1))
    AT = A[keep] @ prm.T
    sd_x = np.sqrt(np.diag(np.linalg.inv(AT.T @ AT)))
    truth = np.array([named_truth(n, TRUE) for n in prm.names])
    assert np.all(np.abs(xs - truth) < 5 * sd_x)


# --- recovery of injected parameters --------------------------------------------------------

def test_noise_free_block_recovers_the_injected_parameters():
    """3 strips, all pairs, exact forward model: the estimable set of method.md section 5
    (5 RO + pa1, pa2, pa3 + pb13 block-wide; 5 RO + pa2 + pa13 per strip) and the injected
    values, by numpy's solution of the fitter's normals and by lstsq of the rows."""
    spec = BlockSpec(strips=3, photos=8, params=TRUE, seed=1)
    table, _ = simulate_block(spec)
    cfg = config_for(spec, *SD, pairs="all")
    d, rows, _ = _direct(_read(table), cfg)
    fits = d.strip_fits()
    assert fits is not None
    for fit in fits:
        assert fit.param is not None and set(fit.param.names) == {*RO5, "pa2", "pa13"}
        _check_recovery(fit, rows)
    blk = d.block_normals(np.ones(3, dtype=bool), np.arange(rows.D.shape[0]))
    assert blk.param is not None
    assert set(blk.param.names) == {*RO5, "pa1", "pa2", "pa3", "pb13"}
    _check_recovery(blk, rows)
    assert not d.blunders  # noise-free: nothing to reject


def _check_recovery(fit, rows) -> None:
    prm = fit.param
    T = prm.T
    x = np.linalg.solve(T.T @ fit.normals.N @ T, T.T @ fit.normals.n)
    o = _obs(fit.pairs)
    xs = np.linalg.lstsq(rows.Aw[o] @ T, rows.lw[o], rcond=None)[0]
    np.testing.assert_allclose(x, xs, rtol=1e-7, atol=1e-12)
    for name, value in zip(prm.names, x):
        true = named_truth(name, TRUE)
        # the design is linearised at the deformed coordinates (parameters of 1e-4 rad): the
        # estimates miss the truth by up to 0.35 % (pa1) and 0.02 um (pb13, true 0) here; 1 %
        # of the value (1e-6 rad / 0.05 um where the truth is 0) is far below what a wrong
        # column, sign or weight gives (tens of %)
        tol = 0.01 * abs(true) if true else (1e-6 if name in RO5 else 0.05)
        assert abs(value - true) <= tol, (name, value, true)


# --- data snooping --------------------------------------------------------------------------

PARAMS = [*RO5, "pa13", "pa2"]  # given, so that the independent solution uses the same columns


def _w_test(AT: np.ndarray, l: np.ndarray):
    """Least squares of the rows by numpy: residuals, redundancy numbers r = 1 - h_ii, sigma0
    and Baarda's w = v / (sigma0 sqrt(r)) (Pope's variant)."""
    x = np.linalg.lstsq(AT, l, rcond=None)[0]
    v = l - AT @ x
    r = 1.0 - np.einsum("ij,jk,ik->i", AT, np.linalg.inv(AT.T @ AT), AT)
    s0 = math.sqrt(float(v @ v) / (l.size - AT.shape[1]))
    return v, r, s0, v / (s0 * np.sqrt(r))


def _two_model_tie_row(table, strip: str, rng) -> int:
    """A tie row whose point is seen in exactly two models: its blunder enters one tie pair."""
    tie = table[(table["kind"] == "tie") & (table["strip"] == strip)]
    counts = tie.groupby("point")["model"].nunique()
    point = rng.choice(sorted(counts.index[counts == 2]))
    return int(tie.index[tie["point"] == point][-1])  # its later model


def test_snooping_rejects_a_blunder_in_one_tie_pair_and_names_it():
    spec = BlockSpec(strips=1, photos=12, params=TRUE, model_noise=SD, seed=8)
    table, _ = simulate_block(spec)
    rng = np.random.default_rng(3)
    hit = _two_model_tie_row(table, "S1", rng)
    table.loc[hit, "z"] += 1.0  # 14 sd of a DZ discrepancy (sqrt(2) * 0.05 m)
    point, model = str(table.loc[hit, "point"]), str(table.loc[hit, "model"])
    seen = table[table["point"] == point]["model"].tolist()  # its two models, earlier first
    assert len(seen) == 2 and seen[1] == model
    block = _read(table)
    d, rows, pairs = _direct(block, config_for(spec, *SD, params=PARAMS))
    part = rows.strip_slice(0)
    fit = d.strip_normals(0, part)
    # the pair of that point: one pair, between its two models
    ids = block.point_ids[block.row_point[pairs.row_a]]
    bad = np.flatnonzero(ids == point)
    assert bad.size == 1
    bad = int(bad[0])
    assert len(d.blunders) == 1
    b = d.blunders[0]
    assert b.point == point and b.models == (seen[0], seen[1]) and b.found_in == "S1"
    assert bad not in fit.pairs and fit.pairs.size == part.stop - part.start - 1
    # the block-wide solution keeps it out, and does not test the strip's pairs again
    blk = d.block_normals(np.ones(1, dtype=bool), np.arange(part.start, part.stop))
    assert bad not in blk.pairs and len(d.blunders) == 1
    _assert_normals(blk.normals, rows.Aw[_obs(blk.pairs)], rows.lw[_obs(blk.pairs)])
    # Baarda's w (Pope's variant) computed here with numpy on all rows of the strip
    o = _obs(np.arange(part.start, part.stop))
    AT = rows.Aw[o] @ Parameterisation.of(PARAMS, 3).T
    l = rows.lw[o]
    v, r, s0, w = _w_test(AT, l)
    worst = int(np.argmax(np.abs(w)))
    assert worst // 3 + part.start == bad  # the largest |w| is the blunder's pair
    assert abs(w[worst]) > Z_PAIR_0_001  # and beyond the critical value of the table
    # the same numbers as reported (1e-8: two least-squares solutions of one system)
    assert b.normalised_residual == pytest.approx(abs(w[worst]), rel=1e-8)
    g = slice(3 * (bad - part.start), 3 * (bad - part.start) + 3)
    np.testing.assert_allclose(b.residual, v[g] * rows.sd, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(b.redundancy, r[g], rtol=1e-8)
    # the DZ residual carries most of the injected 1 m (the rest is taken by the fit: 1 - r)
    assert b.residual[2] == pytest.approx(-1.0 * r[g][2], abs=0.2)
    # every other pair passes the test once the blunder is out
    keep = np.ones(l.size, dtype=bool)
    keep[g] = False
    _, r2, s2, w2 = _w_test(AT[keep], l[keep])
    assert np.abs(w2).max() <= Z_PAIR_0_001
    # the reliability of the block-wide solution (the same pairs): Baarda's MDB =
    # delta0 sigma0 sd / sqrt(r), delta0 = critical |w| + z(0.80), from these numbers
    rel = d.findings().reliability
    assert rel is not None and rel.pairs == blk.pairs.size
    assert rel.sigma0 == pytest.approx(s2, rel=1e-8)
    assert rel.delta0 == pytest.approx(Z_PAIR_0_001 + Z_POWER_0_80, abs=2e-4)  # 5-digit tables
    assert rel.redundancy["mean"] == pytest.approx(r2.mean(), rel=1e-8)
    assert rel.redundancy["min"] == pytest.approx(r2.min(), rel=1e-8)
    mdb = rel.delta0 * s2 * rows.sd / np.sqrt(r2.reshape(-1, 3))
    for i, ax in enumerate("xyz"):
        assert rel.mdb_m[ax]["max"] == pytest.approx(mdb[:, i].max(), rel=1e-8)
        assert rel.mdb_m[ax]["median"] == pytest.approx(np.median(mdb[:, i]), rel=1e-8)
    assert d.findings().blunders == (b,)
    assert d.variance_estimated is False and d.readjust(block) is None


def test_two_blunders_in_one_strip_are_both_named():
    spec = BlockSpec(strips=1, photos=12, params=TRUE, model_noise=SD, seed=8)
    table, _ = simulate_block(spec)
    rng = np.random.default_rng(4)
    hits = []
    while len(hits) < 2:
        h = _two_model_tie_row(table, "S1", rng)
        if all(table.loc[h, "point"] != table.loc[o, "point"] for o in hits):
            hits.append(h)
    table.loc[hits[0], "z"] += 1.5  # 21 sd of DZ
    table.loc[hits[1], "y"] += 0.8  # 19 sd of DY
    d, rows, _ = _direct(_read(table), config_for(spec, *SD, params=PARAMS))
    fit = d.strip_normals(0, rows.strip_slice(0))
    named = [b.point for b in d.blunders]
    # both, nothing else at alpha0 = 0.001; the first the pair of the largest |w| on all rows
    # (numpy), the second the largest once the first is out
    assert sorted(named) == sorted(str(table.loc[h, "point"]) for h in hits)
    o = _obs(np.arange(rows.strip_slice(0).stop))
    AT = rows.Aw[o] @ Parameterisation.of(PARAMS, 3).T
    *_, w = _w_test(AT, rows.lw[o])
    first = int(np.argmax(np.abs(w))) // 3
    assert d.rejected_order[0] == first
    assert d.blunders[0].normalised_residual == pytest.approx(np.abs(w).max(), rel=1e-8)
    assert min(b.normalised_residual for b in d.blunders) > Z_PAIR_0_001
    assert fit.pairs.size == rows.strip_slice(0).stop - 2
    assert sorted(d.rejected_order) == sorted(set(d.rejected_order))
    assert d.rejected.sum() == 2


def test_clean_block_rejects_no_more_than_the_level():
    spec = BlockSpec(strips=3, photos=12, params=TRUE, model_noise=SD, seed=9)
    table, _ = simulate_block(spec)
    d, rows, _ = _direct(_read(table), config_for(spec, *SD))
    d.strip_fits()
    d.block_normals(np.ones(3, dtype=bool), np.arange(rows.D.shape[0]))
    n_pairs = rows.D.shape[0]
    # each pair is tested once at alpha0 = 0.001: ~0.1 false alarms expected here; the
    # binomial chance of 3 or more among ~110 pairs is ~2e-4 (2 would already be odd)
    assert n_pairs > 100
    assert len(d.blunders) <= 2
    assert d.tested.all()  # every pair was tested (once: same-strip in strips, the rest block-wide)


def test_each_pair_is_tested_once_at_a_loose_level():
    """At snooping_alpha 0.05 a clean block has a few false alarms in every solution; the
    block-wide solution tests only the cross-strip pairs (the strips tested theirs)."""
    spec = BlockSpec(strips=3, photos=12, params=TRUE, model_noise=SD, seed=9)
    table, _ = simulate_block(spec)
    d, rows, _ = _direct(_read(table), config_for(spec, *SD, snooping_alpha=0.05))
    d.strip_fits()
    in_strips = len(d.blunders)
    d.block_normals(np.ones(3, dtype=bool), np.arange(rows.D.shape[0]))
    found = np.array(d.rejected_order)
    assert [b.found_in for b in d.blunders].count("block") == len(d.blunders) - in_strips
    assert not rows.same[found[in_strips:]].any()  # block-wide: cross-strip pairs only
    assert rows.same[found[:in_strips]].all()
    # Bin(114, 0.05): mean 5.7, 99.9 % quantile 14 (Pope's sigma0 from the kept, truncated
    # residuals adds a little); at least one, or the level is not applied
    assert 1 <= len(d.blunders) <= 14


def test_snooping_finds_a_blunder_in_a_cross_strip_pair_in_the_block():
    spec = BlockSpec(strips=2, photos=10, params=TRUE, model_noise=SD, seed=12)
    table, _ = simulate_block(spec)
    block0 = _read(table)
    d0, rows0, pairs0 = _direct(block0, config_for(spec, *SD, pairs="all"))
    cross = np.flatnonzero(~rows0.same)
    assert cross.size > 0
    j = int(cross[len(cross) // 2])
    row = int(pairs0.row_b[j])  # the block's rows are the table's rows, in order
    point = str(block0.point_ids[block0.row_point[row]])
    assert str(table.loc[row, "point"]) == point
    table.loc[row, "x"] += 1.2  # 28 sd of a DX discrepancy
    d, rows, _ = _direct(_read(table), config_for(spec, *SD, pairs="all"))
    d.strip_fits()
    d.block_normals(np.ones(2, dtype=bool), np.arange(rows.D.shape[0]))
    models = tuple(str(block0.model_ids[block0.row_model[r]])
                   for r in (pairs0.row_a[j], pairs0.row_b[j]))
    assert models[0][:2] != models[1][:2]  # two strips
    named = [b for b in d.blunders if b.point == point]
    # the cross-strip pair is tested (and found) block-wide only; the point's same-strip pair
    # in the later model's strip carries the blunder too and is found in that strip
    cross_found = [b for b in named if b.found_in == "block"]
    assert len(cross_found) == 1 and cross_found[0].models == models
    b = cross_found[0]
    # D = earlier - later: the later model's +1.2 m in X is a residual of about -1.2 r (the rest
    # is taken by the fit; 0.15 m: the fit's share and 2 sd of the model noise)
    assert b.residual[0] == pytest.approx(-1.2 * b.redundancy[0], abs=0.15)
    assert [n.found_in for n in named if n is not b] == [str(table.loc[row, "strip"])]
    assert len(d.blunders) <= len(named) + 1  # at most one other, at alpha0 = 0.001


# --- variance components ------------------------------------------------------------------------

def _tau(k: float) -> float:
    """Mean square of a standard normal truncated at +-k (closed form)."""
    phi = math.exp(-0.5 * k * k) / math.sqrt(2 * math.pi)
    return 1.0 - 2.0 * k * phi / math.erf(k / math.sqrt(2))


def _helmert(A: np.ndarray, l: np.ndarray, comp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Helmert's variance components of two row groups, iterated here to 1e-12."""
    s2 = np.ones(2)
    for _ in range(200):
        w = 1.0 / np.sqrt(s2[comp])
        Aw, lw = A * w[:, None], l * w
        Q = np.linalg.inv(Aw.T @ Aw)
        v = lw - Aw @ (Q @ (Aw.T @ lw))
        r = 1.0 - np.einsum("ij,jk,ik->i", Aw, Q, Aw)
        vv = np.bincount(comp, v * v, 2)
        red = np.bincount(comp, r, 2)
        new = s2 * vv / red
        done = np.abs(new / s2 - 1).max() < 1e-12
        s2 = new
        if done:
            break
    return s2, red


def test_variance_components_match_the_model_noise_within_their_sd():
    spec = BlockSpec(strips=3, photos=14, params=TRUE, model_noise=SD, seed=5)
    table, _ = simulate_block(spec)
    # sd not given: estimated; the parameters given, so that Helmert's estimate here uses the
    # same columns (a block whose snooping rejects a pair does not return its choice)
    prm = Parameterisation.of([*RO5, "pa1", "pa2", "pa3", "pb13"], 3)
    d, rows, _ = _direct(_read(table), config_for(spec, params=list(prm.names)))
    d.strip_fits()
    blk = d.block_normals(np.ones(3, dtype=bool), np.arange(rows.D.shape[0]))
    rec = d.components["block"]
    # Helmert's estimate here, on the kept pairs and the chosen parameters
    o = _obs(blk.pairs)
    s2, red = _helmert(rows.Aw[o] @ prm.T, rows.lw[o], np.tile([0, 0, 1], blk.pairs.size))
    tau = _tau(K_PAIR)
    # the fitter iterates to 1e-8 (stacked) or 1e-5 (pair by pair): 1e-4 relative is safe
    np.testing.assert_allclose([rec.variance_factor["xy"], rec.variance_factor["z"]],
                               s2 / tau, rtol=1e-4)
    np.testing.assert_allclose([rec.redundancy["xy"], rec.redundancy["z"]], red, rtol=1e-4)
    # a priori sd 1 m (the default start): the factor is the sd in m of a discrepancy / sqrt 2
    a = rows.sd / math.sqrt(2.0)
    assert rec.sd_xy_m == pytest.approx(math.sqrt(s2[0] / tau) * a[0], rel=1e-4)
    assert rec.sd_z_m == pytest.approx(math.sqrt(s2[1] / tau) * a[2], rel=1e-4)
    # the injected model noise within 3 of their sd (sd_of_sd = s / sqrt(2 r), r ~ 400 and
    # 200: 3.5 % and 5 %); a wrong truth (twice the noise) is far outside
    assert rec.sd_xy_m_sd == pytest.approx(rec.sd_xy_m / math.sqrt(2 * red[0]), rel=1e-3)
    assert abs(rec.sd_xy_m - SD[0]) < 3 * rec.sd_xy_m_sd
    assert abs(rec.sd_z_m - SD[1]) < 3 * rec.sd_z_m_sd
    assert abs(rec.sd_xy_m - 2 * SD[0]) > 10 * rec.sd_xy_m_sd
    assert abs(rec.sd_z_m - SD[0]) > 5 * rec.sd_z_m_sd  # xy and z not swapped


# --- congruency normals ----------------------------------------------------------------------

@pytest.mark.parametrize("stacked", [True, False], ids=["stacked", "one-by-one"])
def test_congruency_normals_weight_every_strip_with_the_pooled_components(stacked):
    spec = BlockSpec(strips=3, photos=10, params=TRUE, model_noise=SD, seed=7)
    table, _ = simulate_block(spec)
    d, rows, _ = _direct(_read(table), config_for(spec))
    fits = _strip_fits(d, stacked)
    tau = _tau(K_PAIR)
    recs = [d.components[str(sid)] for sid in d.blk.strip_ids]
    s2 = np.array([[r.variance_factor["xy"], r.variance_factor["z"]] for r in recs]) * tau
    red = np.array([[r.redundancy["xy"], r.redundancy["z"]] for r in recs])
    pooled = (s2 * red).sum(axis=0) / red.sum(axis=0)  # sum s_sc^2 r_sc / sum r_sc
    # a pooled factor is between the strips' own
    assert np.all(pooled >= s2.min(axis=0)) and np.all(pooled <= s2.max(axis=0))
    strip_neq = {s: fit.normals for s, fit in enumerate(fits)}
    out = d.congruency_normals(strip_neq)
    for s, fit in enumerate(fits):
        o = _obs(fit.pairs)
        w = np.tile(1.0 / np.sqrt(pooled[[0, 0, 1]]), fit.pairs.size)
        _assert_normals(out[s], rows.Aw[o] * w[:, None], rows.lw[o] * w)
        Nr = rows.Aw[o].T @ rows.Aw[o]
        np.testing.assert_allclose(out[s].rank_matrix, Nr, atol=1e-10 * np.abs(Nr).max())
    cong = d.components["congruency"]
    assert cong.kind == "pooled"
    assert cong.xy == pytest.approx(math.sqrt(pooled[0]), rel=1e-10)
    assert cong.z == pytest.approx(math.sqrt(pooled[1]), rel=1e-10)
    # as sd of one model coordinate (a discrepancy's / sqrt 2): the injected noise within 3 of
    # its sd s / sqrt(2 r) (r the pooled redundancy, ~130 and ~65: 6 % and 9 %)
    a = rows.sd / math.sqrt(2.0)
    assert cong.sd_xy_m == pytest.approx(math.sqrt(pooled[0]) * a[0], rel=1e-10)
    assert cong.sd_z_m == pytest.approx(math.sqrt(pooled[1]) * a[2], rel=1e-10)
    rsum = red.sum(axis=0)
    assert abs(cong.sd_xy_m - SD[0]) < 3 * SD[0] / math.sqrt(2 * rsum[0])
    assert abs(cong.sd_z_m - SD[1]) < 3 * SD[1] / math.sqrt(2 * rsum[1])
    # a strip weighted with its own factors is not what the tests compare (unless equal)
    own = np.tile(1.0 / np.sqrt(s2[0][[0, 0, 1]]), fits[0].pairs.size)
    o = _obs(fits[0].pairs)
    with pytest.raises(AssertionError):
        _assert_normals(out[0], rows.Aw[o] * own[:, None], rows.lw[o] * own)


def test_congruency_normals_with_given_sd_are_the_a_priori_ones():
    spec = BlockSpec(strips=2, photos=8, params=TRUE, model_noise=SD, seed=2)
    table, _ = simulate_block(spec)
    d, rows, _ = _direct(_read(table), config_for(spec, *SD))
    fits = d.strip_fits()
    assert fits is not None
    strip_neq = {s: fit.normals for s, fit in enumerate(fits)}
    out = d.congruency_normals(strip_neq)
    for s, fit in enumerate(fits):
        o = _obs(fit.pairs)
        _assert_normals(out[s], rows.Aw[o], rows.lw[o])
    assert "congruency" not in d.components and not d.components
