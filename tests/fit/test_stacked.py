"""The direct method's strips solved together (postcal.fit.stacked): the batched
estimability, variance components, first snooping test, solution and parameter tables give
what the strip-by-strip path gives."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest

import postcal
from postcal.core.geometry import build_geometry
from postcal.core.parameters import Parameterisation, base_names
from postcal.fit.direct import Direct
from postcal.fit.fitter import tie_rows
from postcal.fit.selection import Setup, choose, parameter_table, parameter_tables, with_leakage
from postcal.simulation import BlockSpec, simulate_block
from postcal.stats.components import estimate_components, stacked_components
from postcal.stats.estimability import select_auto, stacked_select_auto
from postcal.stats.normals import Normals, solve_normals, stacked_solve_normals

from ..conftest import TRUE, config_for

SD = (0.03, 0.05)
SPEC = BlockSpec(strips=4, photos=16, params=TRUE, model_noise=SD, relief=20.0, seed=3)
F = 152.0
ROWS = 3
K = len(base_names(ROWS))


def _block(blunders: int = 0, seed: int = 2):
    table, _ = simulate_block(SPEC)
    if blunders:
        rng = np.random.default_rng(seed)
        tie = np.flatnonzero((table["kind"] == "tie").to_numpy())
        hit = rng.choice(tie, size=blunders, replace=False)
        table.loc[table.index[hit], "z"] += 1.0  # 14 sd of a DZ discrepancy
    return postcal.read_block(io.StringIO(table.to_csv(index=False)))


def _direct(block, cfg):
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    setup = Setup(cfg, geom.focal_length)
    rows, _, pairs = tie_rows(block, geom, cfg)
    return Direct(rows, pairs, block, setup), rows


def _random_normals(rng, n_groups: int, deficient: bool = False):
    """Normal equations of random designs in base parameters, scaled like the real ones (p
    terms in um, angles in rad)."""
    scale = Parameterisation.of(base_names(ROWS), ROWS).tangent_scale(F)
    out = []
    for _ in range(n_groups):
        A = rng.normal(size=(60, K)) / scale
        if deficient:
            A[:, -1] = 0.0  # pb3 not observed
            A[:, 6] = A[:, 5]  # pa1 and pa2 not separable
        l = rng.normal(size=60)
        out.append(Normals(A.T @ A, A.T @ l, float(l @ l), 60))
    return out


@pytest.mark.parametrize("deficient", [False, True])
@pytest.mark.parametrize("ranked", [False, True])
def test_stacked_solve_is_solve_normals_per_group(deficient, ranked):
    rng = np.random.default_rng(1)
    groups = _random_normals(rng, 5, deficient)
    if ranked:  # the a priori normals decide estimability, N carries other weights
        groups = [Normals(g.N * 1.7, g.n * 1.7, g.lPl * 1.7, g.n_obs, N_rank=g.N) for g in groups]
    param = Parameterisation.of(base_names(ROWS), ROWS)
    st = stacked_solve_normals(np.stack([g.N for g in groups]), np.stack([g.n for g in groups]),
                               param, F, 1e-6,
                               np.stack([g.rank_matrix for g in groups]) if ranked else None)
    for i, g in enumerate(groups):
        one = solve_normals(g, param, F, 1e-6)
        got = st.estimate(i)
        assert got.rank == one.rank == (K - 2 if deficient else K)
        np.testing.assert_array_equal(got.estimable, one.estimable)
        np.testing.assert_allclose(got.values, one.values, rtol=1e-9, atol=1e-12 * np.abs(
            one.values).max())
        np.testing.assert_allclose(got.cofactor, one.cofactor, rtol=1e-8,
                                   atol=1e-10 * np.abs(one.cofactor).max())
        np.testing.assert_allclose(got.singular_values, one.singular_values, rtol=1e-9,
                                   atol=1e-14)
        # the root of the base cofactor: R R^T = T Q T^T
        R = st.base_root()[i]
        Qb = param.T @ one.cofactor @ param.T.T
        np.testing.assert_allclose(R @ R.T, Qb, atol=1e-9 * np.abs(Qb).max())


def test_stacked_select_auto_is_select_auto_per_group():
    rng = np.random.default_rng(4)
    groups = _random_normals(rng, 3) + _random_normals(rng, 3, deficient=True)
    got = stacked_select_auto(np.stack([g.N for g in groups]), ROWS, F, 1e-6)
    want = [select_auto(g.N, ROWS, F, 1e-6) for g in groups]
    assert [p.names for p in got] == [p.names for p in want]
    assert got[0].names != got[-1].names  # the deficient groups choose another set


def test_stacked_components_are_estimate_components():
    """Helmert/Foerstner from the per-component normal equations equals the row-wise
    iteration (both converged to 1e-8 here)."""
    rng = np.random.default_rng(7)
    param = Parameterisation.of(("phi1", "kappa1", "omega2", "pa2"), ROWS)
    scale = Parameterisation.of(base_names(ROWS), ROWS).tangent_scale(F)
    Nc, nc, lc, cnt, want = [], [], [], [], []
    for g in range(4):
        p = 80
        A = rng.normal(size=(3 * p, K)) / scale
        sd = np.tile([1.0, 1.0, 1.6 + 0.2 * g], p)  # z rows noisier than assumed
        l = A @ rng.normal(size=K) * 0 + rng.normal(size=3 * p) * sd
        comp = np.tile([0, 0, 1], p)
        vc = estimate_components(A, l, param, F, 1e-6, comp, 2, rtol=1e-10, iterations=200)
        want.append(vc)
        Nc.append([A[comp == c].T @ A[comp == c] for c in (0, 1)])
        nc.append([A[comp == c].T @ l[comp == c] for c in (0, 1)])
        lc.append([float(l[comp == c] @ l[comp == c]) for c in (0, 1)])
        cnt.append([2 * p, p])
    sc, flat = stacked_components(np.array(Nc), np.array(nc), np.array(lc),
                                  np.array(cnt, dtype=float), param, F, 1e-6, rtol=1e-10,
                                  iterations=200)
    s2, red = sc.variance, sc.redundancy
    assert not flat.any()
    for g, vc in enumerate(want):
        np.testing.assert_allclose(s2[g], vc.variance, rtol=1e-7)
        np.testing.assert_allclose(red[g], vc.redundancy, rtol=1e-7)
        assert s2[g, 1] > 2.0 * s2[g, 0]  # the noisier z component is found


def _compare_fits(block, cfg):
    """Direct.strip_fits against strip_normals strip by strip (fresh fitters)."""
    stacked, rows = _direct(block, cfg)
    loop, _ = _direct(block, cfg)
    fits = stacked.strip_fits()
    assert fits is not None
    for s in range(block.n_strips):
        one = loop.strip_normals(s, rows.strip_slice(s))
        got = fits[s]
        np.testing.assert_array_equal(got.pairs, one.pairs)
        # a strip with a rejection leaves the choice to its solution (param None); snooped
        # with the others it comes with the choice that solution makes of its kept pairs
        if one.param is None:
            assert got.param is None or got.param.names == choose(one.normals, loop.setup).names
        else:
            assert got.param is not None and got.param.names == one.param.names
        assert got.n_obs == one.n_obs
        scale = np.abs(one.normals.N).max()
        np.testing.assert_allclose(got.normals.N, one.normals.N, rtol=1e-5, atol=1e-6 * scale)
        np.testing.assert_allclose(got.normals.rank_matrix, one.normals.rank_matrix,
                                   rtol=1e-10, atol=1e-12 * scale)
    # the same blunders, components and pooled factors
    assert [b.point for b in stacked.blunders] == [b.point for b in loop.blunders]
    np.testing.assert_array_equal(stacked.rejected, loop.rejected)
    np.testing.assert_array_equal(stacked.tested, loop.tested)
    assert list(stacked.components) == list(loop.components)
    for label, rec in loop.components.items():
        assert stacked.components[label].sd_xy_m == pytest.approx(rec.sd_xy_m, rel=1e-5)
        assert stacked.components[label].sd_z_m == pytest.approx(rec.sd_z_m, rel=1e-5)
    return stacked, loop


@pytest.mark.parametrize("sd", [None, SD])
def test_strip_fits_equal_the_strip_by_strip_fits(sd):
    block = _block()
    cfg = config_for(SPEC, *(sd or (None, None)))
    stacked, _ = _compare_fits(block, cfg)
    assert not stacked.blunders


def test_a_strip_with_a_blunder_takes_the_strip_path_with_the_same_result():
    block = _block(blunders=3)
    stacked, loop = _compare_fits(block, config_for(SPEC))
    assert len(stacked.blunders) >= 3


def test_solve_reports_the_same_as_the_strip_path(monkeypatch):
    """The whole solution, stacked and strip by strip (strip_fits switched off)."""
    block = _block(blunders=2)
    cfg = config_for(SPEC)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = postcal.solve(block, cfg, method="direct")
        monkeypatch.setattr(Direct, "strip_fits", lambda self: None)
        monkeypatch.setattr(Direct, "_stackable", lambda self: False)
        want = postcal.solve(block, cfg, method="direct")
    assert list(got.strips) == list(want.strips)
    for sid, w in [*want.strips.items(), ("block", want.block)]:
        g = got.block if sid == "block" else got.strips[sid]
        assert g.dof == w.dof and g.n_pairs == w.n_pairs
        assert g.sigma0 == pytest.approx(w.sigma0, rel=1e-6)
        np.testing.assert_allclose(g.rms_after, w.rms_after, rtol=1e-9)
        np.testing.assert_allclose(g.rms_before, w.rms_before, rtol=1e-12)
        for p, q in zip(g.parameters, w.parameters):
            assert (p.name, p.status, p.unit, p.significant) == (q.name, q.status, q.unit,
                                                                 q.significant)
            if q.value is not None:
                assert p.value == pytest.approx(q.value, rel=1e-6, abs=1e-12)
                assert p.sigma == pytest.approx(q.sigma, rel=1e-6)
    assert [b.point for b in got.blunders] == [b.point for b in want.blunders]
    assert got.reliability is not None and want.reliability is not None
    gr, wr = got.reliability, want.reliability
    assert (gr.pairs, gr.undetectable) == (wr.pairs, wr.undetectable)
    assert gr.sigma0 == pytest.approx(wr.sigma0, rel=1e-6)
    assert dict(gr.redundancy) == pytest.approx(dict(wr.redundancy), rel=1e-9)
    for axis in "xyz":
        assert dict(gr.mdb_m[axis]) == pytest.approx(dict(wr.mdb_m[axis]), rel=1e-6)
    assert gr.per_pair is not None and wr.per_pair is not None
    assert gr.per_pair["index"] == wr.per_pair["index"]


def test_parameter_tables_are_the_tables_one_by_one():
    block = _block()
    cfg = config_for(SPEC)
    fitter, rows = _direct(block, cfg)
    fits = fitter.strip_fits()
    assert fits is not None
    prm = fits[0].param
    assert prm is not None
    N = np.stack([f.normals.N for f in fits])
    st = stacked_solve_normals(N, np.stack([f.normals.n for f in fits]), prm, F, 1e-6,
                               np.stack([f.normals.rank_matrix for f in fits]))
    dof = np.array([f.n_obs for f in fits]) - st.rank
    sigma0 = [1.1, None, 0.9, 1.0]
    tables = parameter_tables(st, sigma0, dof, N, cfg)
    for j in range(len(fits)):
        est = st.estimate(j)
        want = with_leakage(parameter_table(est, sigma0[j], cfg, int(dof[j])), est, N[j], cfg)
        got = tables[j]
        assert got is not None
        assert [(p.name, p.status, p.note, p.significant) for p in got] == [
            (p.name, p.status, p.note, p.significant) for p in want]
        for p, q in zip(got, want):
            assert (p.value is None) == (q.value is None) and (p.sigma is None) == (q.sigma is None)
            if q.value is not None:
                assert p.value == pytest.approx(q.value, rel=1e-12)
            if q.sigma is not None:
                assert p.sigma == pytest.approx(q.sigma, rel=1e-12)


def _numbers(doc, path="", out=None):
    """The leaves of a report mapping by path."""
    out = {} if out is None else out
    if isinstance(doc, dict):
        for k, v in doc.items():
            _numbers(v, f"{path}/{k}", out)
    elif isinstance(doc, (list, tuple)):
        for i, v in enumerate(doc):
            _numbers(v, f"{path}[{i}]", out)
    else:
        out[path] = doc
    return out


def test_a_design_made_where_it_is_used_gives_the_same_solution(monkeypatch):
    """A design too large to keep (1,000,000 models: Rows.Aw None) is made window by window of
    strips and piece by piece for the block: the result is that of the kept design (here with
    pieces of 64 pairs and windows of 100, so that the strips fall in several windows and a
    window's strips reject pairs).  The rows are the same numbers; the strips snooped together
    are batched by window, which moves their sums at rounding (1e-16), and the F statistics of
    the congruency tests, differences of sums 1e4 times larger, by up to 1e-10."""
    import postcal.fit.direct
    import postcal.fit.fitter
    import postcal.fit.solve
    import postcal.fit.stacked
    import postcal.stats.normals

    block = _block(blunders=4)
    cfg = config_for(SPEC)
    for module in (postcal.stats.normals, postcal.fit.stacked):
        monkeypatch.setattr(module, "PIECE_PAIRS", 64)
    monkeypatch.setattr(postcal.fit.direct, "WINDOW_PAIRS", 100)
    made: list[bool] = []
    real = postcal.fit.fitter.tie_rows

    def tie_rows(*args, **kwargs):
        rows, J, pairs = real(*args, **kwargs)
        made.append(rows.Aw is None)
        return rows, J, pairs

    monkeypatch.setattr(postcal.fit.solve, "tie_rows", tie_rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kept = postcal.solve(block, cfg, method="direct").to_dict()
        monkeypatch.setattr(postcal.fit.fitter, "KEPT_DESIGN_BYTES", 0)
        made_ = postcal.solve(block, cfg, method="direct").to_dict()
    assert made == [False, True]
    assert len(kept["blunders"]) >= 4
    got, want = _numbers(made_), _numbers(kept)
    assert got.keys() == want.keys()
    for path, w in want.items():
        if isinstance(w, float) and not isinstance(w, bool):
            loose = "congruency" in path and path.rsplit("/", 1)[-1] in ("F", "p_value", "p_adjusted")
            assert got[path] == pytest.approx(w, rel=1e-7 if loose else 1e-12, abs=1e-300), path
        else:
            assert got[path] == w, path
    groups = [np.arange(b, e) for b, e in [(0, 120), (120, 170), (170, 171), (171, 380)]]
    parts = postcal.fit.stacked.windows(groups, 100)
    assert len(parts) > 1 and [g for p, _, _ in parts for g in p] == [0, 1, 2, 3]
    assert [(a, b) for _, a, b in parts] == [(groups[p[0]][0], groups[p[-1]][-1] + 1)
                                             for p, _, _ in parts]
