"""The reported statistics, each against an independent computation: critical values, delta0,
the global test, t tests, derived parameters, variance components, F tests and their
multiple-test control, and the snooping downdates."""

from __future__ import annotations

import io
import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
from scipy import stats

import postcal
import postcal.io.block  # postcal.io.block.block_from_table below (postcal loads it lazily)
from postcal.core.parameters import Parameterisation, base_names
from postcal.fit.statistics import global_test
from postcal.simulation import BlockSpec, simulate_block
from postcal.stats.components import estimate_components
from postcal.stats.congruency import f_test, strip_tests
from postcal.stats.distributions import (
    baarda_delta0,
    chi2_two_sided,
    snooping_critical_value,
    t_critical,
)
from postcal.stats.multitest import benjamini_hochberg, holm, sidak_level
from postcal.stats.normals import Normals, StackedNormals
from postcal.stats.snooping import DELTA0, minimal_detectable_blunder, snoop, snooping_truncation

from .. import reference as ref
from ..conftest import TRUE, config_for

F = 152.0


def _phi(x: float) -> float:
    """Standard normal cdf from math.erfc (independent of scipy)."""
    return 0.5 * math.erfc(-x / math.sqrt(2))


# --- critical values and delta0 ------------------------------------------------------------------

@pytest.mark.parametrize("alpha0", [0.001, 0.01, 0.05])
def test_snooping_critical_value_gives_the_pair_its_level(alpha0):
    k = snooping_critical_value(alpha0, 3)
    row = 2 * (1 - _phi(k))  # P(|N(0,1)| > k) of one row
    assert 1 - (1 - row) ** 3 == pytest.approx(alpha0, rel=1e-6)  # Sidak: the pair's level
    assert k == pytest.approx(stats.norm.isf(sidak_level(alpha0, 3) / 2), rel=1e-12)


def test_snooping_critical_value_for_the_default_level():
    assert sidak_level(0.001, 3) == pytest.approx(ref.SIDAK_ROW_LEVEL_0_001_3, rel=1e-5)
    assert snooping_critical_value(0.001, 3) == pytest.approx(ref.Z_PAIR_0_001, abs=5e-4)
    assert snooping_critical_value(0.001, 1) == pytest.approx(ref.Z_TWO_SIDED_0_001, abs=5e-4)


@pytest.mark.parametrize("alpha0, beta0", [(0.001, 0.20), (0.05, 0.20), (0.001, 0.10)])
def test_delta0_has_the_stated_power(alpha0, beta0):
    d = baarda_delta0(alpha0, beta0)
    z = stats.norm.isf(alpha0 / 2)
    power = _phi(d - z) + _phi(-d - z)  # P(|N(d, 1)| > z), both tails
    # the lower tail is below 1e-9 for these levels: the power is 1 - beta0
    assert power == pytest.approx(1 - beta0, abs=1e-6)


def test_delta0_of_baarda_b_method():
    assert baarda_delta0(0.001, 0.20) == pytest.approx(ref.BAARDA_DELTA0_0_001_0_20, abs=0.005)
    assert DELTA0 == baarda_delta0(0.001, 0.20)
    assert baarda_delta0(0.05, 0.20) == pytest.approx(ref.Z_TWO_SIDED_0_05 + ref.Z_POWER_0_80, abs=1e-4)


def test_mdb_formula_and_zero_redundancy():
    r = np.array([[1.0, 0.25, 0.0]])
    sd = np.array([[0.1, 0.2, 0.3]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division warning for r = 0
        mdb = minimal_detectable_blunder(r, sd, 1.5, 4.0)
    assert mdb[0, 0] == pytest.approx(4.0 * 1.5 * 0.1)
    assert mdb[0, 1] == pytest.approx(4.0 * 1.5 * 0.2 / 0.5)
    assert np.isinf(mdb[0, 2])


# --- global test, t tests -------------------------------------------------------------------------

@pytest.mark.parametrize("q, passed", [(0.005, False), (0.02, False), (0.5, True), (0.98, False),
                                       (0.995, False), (0.03, True), (0.97, True)])
def test_global_test_is_two_sided(q, passed):
    dof = 40
    omega = stats.chi2.ppf(q, dof)  # q = P(chi2 <= omega)
    g = global_test(omega, dof, 0.05)
    assert g.p_value == pytest.approx(2 * min(q, 1 - q), rel=1e-6)
    assert g.passed is passed
    assert g.sigma0_ratio == pytest.approx(math.sqrt(omega / dof))
    assert chi2_two_sided(omega, dof) == pytest.approx(g.p_value)


def test_snooping_truncation_is_the_mean_square_of_the_kept_normal_variates():
    from scipy.integrate import quad

    for alpha0 in (0.001, 0.05):
        k = snooping_critical_value(alpha0)
        mass = quad(stats.norm.pdf, -k, k)[0]
        second = quad(lambda x: x * x * stats.norm.pdf(x), -k, k)[0]
        assert snooping_truncation(alpha0) == pytest.approx(second / mass, rel=1e-9)
    assert snooping_truncation(0.001) == pytest.approx(ref.TRUNCATION_0_001, abs=1e-5)


def test_global_test_divides_omega_by_the_truncation():
    dof, tau = 100_000, 0.99
    omega = tau * stats.chi2.ppf(0.3, dof)
    g = global_test(omega, dof, 0.05, truncation=tau)
    assert g.p_value == pytest.approx(0.6, rel=1e-6) and g.passed is True
    assert global_test(omega, dof, 0.05).passed is False  # 1 % low on 10^5 dof


def test_global_test_not_applicable_when_the_variance_is_estimated():
    g = global_test(1000.0, 10, 0.05, estimated=True)  # would fail badly if it were tested
    assert g.applicable is False and g.passed is None and g.p_value is None
    assert "estimated" in g.reason


SPEC = BlockSpec(strips=3, photos=14, params=TRUE, model_noise=(0.02, 0.04), seed=23)


def _solve(spec=SPEC, **kw):
    table, truth = simulate_block(spec)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    res = postcal.solve(block, config_for(spec, **kw), method="direct")
    return res, res.warnings  # the texts of its diagnostics


@pytest.mark.parametrize("factor, side", [(0.5, "large"), (2.0, "small")])
def test_global_test_fails_for_a_wrong_sd_on_either_side(factor, side):
    """sd given half the truth: sigma0 too large; twice: too small.  Both fail, with the p of the
    chi-square of Omega."""
    res, caught = _solve(sd_xy=0.02 * factor, sd_z=0.04 * factor)
    g = res.block.global_test
    assert g.applicable is True and g.passed is False
    assert g.truncation == snooping_truncation(0.001)  # direct method, snooping on
    x = g.statistic / g.truncation
    p = 2 * min(stats.chi2.cdf(x, g.dof), stats.chi2.sf(x, g.dof))
    assert g.p_value == pytest.approx(min(p, 1.0), rel=1e-6, abs=1e-300)
    assert (g.sigma0_ratio > 1) == (side == "large")
    assert any("global test" in w for w in caught)


def test_global_test_passes_with_the_true_sd_and_is_not_applicable_without():
    res, _ = _solve(sd_xy=0.02, sd_z=0.04)
    assert res.block.global_test.passed is True
    est, caught = _solve()
    g = est.block.global_test
    assert g.applicable is False and g.passed is None
    assert not any("global test" in w for w in caught)
    assert "global test: not applicable" in postcal.summary(est)


def test_t_critical_against_scipy_stats():
    for alpha, dof in [(0.05, 10), (0.01, 3), (0.05, 1000)]:
        assert t_critical(alpha, dof) == pytest.approx(stats.t.isf(alpha / 2, dof), rel=1e-10)
    assert t_critical(0.05, 10) == pytest.approx(ref.T_TWO_SIDED_0_05_10, abs=1e-4)


def test_parameter_t_tests_and_derived_pd_ps():
    """significant = |u| / sd > t(1 - alpha/2, dof); pd = (pa + pb)/2, ps = (pa - pb)/2 with
    sd from the covariance: var = (var_pa + var_pb +- 2 cov) / 4."""
    res, _ = _solve(sd_xy=0.02, sd_z=0.04, pairs="all",
                    params=["phi1", "kappa1", "phi2", "omega2", "kappa2", "pa13", "pb13", "pa2"])
    sol = res.block
    est = sol.estimate
    names = est.param.names
    t = stats.t.isf(0.05 / 2, sol.dof)
    for p in sol.parameters:
        if p.status.is_unknown:
            i = names.index(p.name)
            assert p.sigma == pytest.approx(sol.sigma0 * math.sqrt(est.cofactor[i, i]))
            assert p.significant is bool(abs(p.value) / p.sigma > t)
    assert {"pa13", "pb13"} <= set(names)
    i, j = names.index("pa13"), names.index("pb13")
    C = sol.sigma0 ** 2 * est.cofactor
    pa, pb = est.values[i], est.values[j]
    pd, ps = sol.parameter("pd13"), sol.parameter("ps13")
    assert pd.value == pytest.approx((pa + pb) / 2) and ps.value == pytest.approx((pa - pb) / 2)
    assert pd.sigma == pytest.approx(math.sqrt(C[i, i] + C[j, j] + 2 * C[i, j]) / 2)
    assert ps.sigma == pytest.approx(math.sqrt(C[i, i] + C[j, j] - 2 * C[i, j]) / 2)
    assert abs(C[i, j]) > 0.01 * math.sqrt(C[i, i] * C[j, j])  # the covariance term matters


# --- variance components ---------------------------------------------------------------------------

def _dense_problem(seed=3, n=(90, 60), sd=(1.0, 2.5)):
    """A small dense problem in all 11 base parameters: two groups with their own noise; the
    columns are given in tangent units (scaled by 1/d) so that all are estimable."""
    rng = np.random.default_rng(seed)
    param = Parameterisation.of(base_names(3), 3)
    d = param.tangent_scale(F)
    K = d.size
    A = rng.normal(size=(sum(n), K)) / d[None, :]
    group = np.repeat([0, 1], n)
    x = rng.normal(size=K) * d * 3
    l = A @ x + rng.normal(size=sum(n)) * np.asarray(sd)[group]
    return A, l, group, param


def _helmert(A, l, group, iterations=200):
    """Helmert's estimator, iterated: S theta = q with W = P - P A (A^T P A)^-1 A^T P,
    S_ij = tr(W V_i W V_j), q_i = l^T W V_i W l (V_i: the group's indicator)."""
    theta = np.ones(2)
    V = [np.diag((group == g).astype(float)) for g in range(2)]
    for _ in range(iterations):
        P = np.diag(1.0 / theta[group])
        W = P - P @ A @ np.linalg.solve(A.T @ P @ A, A.T @ P)
        S = np.array([[np.trace(W @ V[i] @ W @ V[j]) for j in range(2)] for i in range(2)])
        q = np.array([l @ W @ V[i] @ W @ l for i in range(2)])
        new = np.linalg.solve(S, q)
        if np.allclose(new, theta, rtol=1e-12):
            break
        theta = new
    # partial redundancies r_i = tr(R E_i), R = I - A (A^T P A)^-1 A^T P
    R = np.eye(l.size) - A @ np.linalg.solve(A.T @ P @ A, A.T @ P)
    return theta, np.array([np.trace(R @ V[i]) for i in range(2)])


def test_variance_components_equal_helmert_on_a_dense_problem():
    A, l, group, param = _dense_problem()
    vc = estimate_components(A, l, param, F, 1e-6, group, 2, iterations=500, rtol=1e-12)
    theta, red = _helmert(A, l, group)
    assert vc.variance == pytest.approx(theta, rel=1e-7)
    assert vc.redundancy == pytest.approx(red, rel=1e-7)
    assert red.sum() == pytest.approx(l.size - A.shape[1])
    # precision: sd(s^2) = s^2 sqrt(2 / r), sd(s) = s / sqrt(2 r)
    assert vc.variance_sd == pytest.approx(theta * np.sqrt(2 / red))
    assert vc.factor_sd == pytest.approx(np.sqrt(theta) / np.sqrt(2 * red))
    assert vc.factor == pytest.approx(np.sqrt(theta))


def test_variance_component_precision_matches_their_scatter():
    """Over repeated noise the estimated variance factors scatter by s^2 sqrt(2/r)."""
    est = []
    for seed in range(60):
        A, l, group, param = _dense_problem(seed=seed, n=(150, 100))
        est.append(estimate_components(A, l, param, F, 1e-6, group, 2).variance)
    est = np.array(est)
    A, l, group, param = _dense_problem(seed=0, n=(150, 100))
    vc = estimate_components(A, l, param, F, 1e-6, group, 2)
    predicted = np.array([1.0, 2.5 ** 2]) * np.sqrt(2 / vc.redundancy)
    assert est.std(axis=0) == pytest.approx(predicted, rel=0.3)
    assert est.mean(axis=0) == pytest.approx([1.0, 6.25], rel=0.05)


# --- F tests and their multiple-test control ----------------------------------------------------

def test_f_test_against_scipy_stats():
    t = f_test(130.0, 100.0, 5, 60, 0.05)
    F_ = (30.0 / 5) / (100.0 / 60)
    assert t.F == pytest.approx(F_)
    assert t.p_value == pytest.approx(stats.f.sf(F_, 5, 60), rel=1e-10)
    assert t.passed is bool(stats.f.sf(F_, 5, 60) >= 0.05)
    assert f_test(100.0, 100.0, 5, 60, 0.05).p_value == pytest.approx(1.0)


def _strips(seed=0, S=4, k=3, n=30, odd=None):
    rng = np.random.default_rng(seed)
    A = [rng.normal(size=(n, k)) for _ in range(S)]
    u = np.array([1.0, -2.0, 0.5])
    l = [a @ (u + (np.array([0.8, 0, 0]) if s == odd else 0)) + rng.normal(size=n)
         for s, a in enumerate(A)]
    return A, l


def _omega(A, l):
    x = np.linalg.lstsq(A, l, rcond=None)[0]
    return float(((l - A @ x) ** 2).sum())


def test_strip_tests_equal_a_dense_computation():
    A, l = _strips(odd=2)
    S, k = len(A), 3
    neq = [Normals(a.T @ a, a.T @ y, float(y @ y), y.size) for a, y in zip(A, l)]
    param = Parameterisation.of(["phi1", "kappa1", "phi2"], 3)
    # the normals in base parameters with the three named columns first
    T = param.T
    base = [Normals(T @ g.N @ T.T, T @ g.n, g.lPl, g.n_obs) for g in neq]
    fits = StackedNormals.of(base, param)
    omega_s = np.array([_omega(a, y) for a, y in zip(A, l)])
    overall, tests = strip_tests(fits, fits.residual_ss(), k, 0.05, "holm")
    assert fits.residual_ss() == pytest.approx(omega_s)
    omega_c = _omega(np.vstack(A), np.concatenate(l))
    n = sum(y.size for y in l)
    F_all = ((omega_c - omega_s.sum()) / ((S - 1) * k)) / (omega_s.sum() / (n - S * k))
    assert overall.F == pytest.approx(F_all)
    assert overall.p_value == pytest.approx(stats.f.sf(F_all, (S - 1) * k, n - S * k))
    p = []
    for s in range(S):
        rest = [i for i in range(S) if i != s]
        om_r = _omega(np.vstack([A[i] for i in rest]), np.concatenate([l[i] for i in rest]))
        df2 = n - 2 * k
        F_s = ((omega_c - omega_s[s] - om_r) / k) / ((omega_s[s] + om_r) / df2)
        assert tests[s].F == pytest.approx(F_s) and tests[s].df2 == df2
        p.append(stats.f.sf(F_s, k, df2))
        assert tests[s].p_value == pytest.approx(p[-1], rel=1e-8)
    # Holm by hand: m p_(1), (m - 1) p_(2), ... made monotone
    order = np.argsort(p)
    adj = np.maximum.accumulate(np.minimum(1, (S - np.arange(S)) * np.array(p)[order]))
    for rank, s in enumerate(order):
        assert tests[s].p_adjusted == pytest.approx(adj[rank])
        assert tests[s].passed is bool(adj[rank] >= 0.05)
    assert tests[2].passed is False and all(tests[s].passed for s in (0, 1, 3))


def test_with_two_strips_each_against_the_rest_is_the_overall_test():
    """Two strips: strip 1 against the rest (strip 2) is the overall test: the same F and p,
    one test, so its p is not adjusted (Holm over two would double it and call congruent what
    the overall test rejects)."""
    A, l = _strips(odd=1)
    A, l = A[:2], l[:2]
    param = Parameterisation.of(["phi1", "kappa1", "phi2"], 3)
    T = param.T
    base = [Normals(T @ (a.T @ a) @ T.T, T @ (a.T @ y), float(y @ y), y.size) for a, y in zip(A, l)]
    fits = StackedNormals.of(base, param)
    overall, tests = strip_tests(fits, fits.residual_ss(), 3, 0.05, "holm")
    assert overall.p_value < 0.05  # the odd strip makes the two incongruent
    for t in tests:
        assert t.F == pytest.approx(overall.F) and t.df2 == overall.df2
        assert t.p_value == pytest.approx(overall.p_value) == pytest.approx(t.p_adjusted)
        assert t.passed is overall.passed is False


def test_holm_and_benjamini_hochberg_by_hand():
    p = np.array([0.01, 0.04, 0.03, 0.005])
    assert holm(p) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert benjamini_hochberg(p) == pytest.approx([0.02, 0.04, 0.04, 0.02])
    assert holm(np.array([0.5, 0.9])) == pytest.approx([1.0, 1.0])


def test_congruency_reports_its_procedure_and_holds_its_level_with_many_strips():
    """150 clean strips: about 5 % of them have a raw p below 0.05, but under Holm none is
    rejected; the report says which procedure at which level."""
    spec = BlockSpec(strips=150, photos=5, model_noise=(0.01, 0.025), seed=7)
    table, _ = simulate_block(spec)
    block = postcal.io.block.block_from_table(table)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = postcal.solve(block, config_for(spec), method="direct")
    cong = res.congruency
    raw = [t.p_value for t in cong.per_strip.values() if t.p_value is not None]
    assert len(raw) == 150
    assert sum(p < 0.05 for p in raw) >= 3  # the per-test decision would reject these
    assert cong.rejected == ()
    mt = res.to_dict()["congruency"]["multiple_testing"]
    assert mt["procedure"] == "holm" and mt["alpha"] == 0.05 and "family-wise" in mt["controls"]
    assert "Holm" in postcal.summary(res)
    fdr = postcal.solve(block, config_for(spec, strip_tests="fdr"), method="direct").congruency
    assert fdr.control["procedure"] == "fdr" and len(fdr.rejected) <= 2


# --- snooping -------------------------------------------------------------------------------------

def _naive_snoop(A, l, param, k, group=3):
    """Reference: a fresh least-squares solution after every rejection (numpy only)."""
    keep = np.ones(l.size // group, dtype=bool)
    out = []
    while True:
        rows = np.repeat(keep, group)
        Ak, lk = A[rows], l[rows]
        Q = np.linalg.inv(Ak.T @ Ak)
        x = Q @ Ak.T @ lk
        v = l - A @ x
        r = 1 - np.einsum("ij,jk,ik->i", A, Q, A)
        s0 = math.sqrt((v[rows] ** 2).sum() / (rows.sum() - A.shape[1]))
        w = np.where(rows & (r > 0.05), v / (s0 * np.sqrt(np.where(r > 0, r, 1))), 0)
        worst = int(np.argmax(np.abs(w)))
        if abs(w[worst]) <= k:
            return out, s0
        out.append((worst // group, abs(w[worst])))
        keep[worst // group] = False


def test_snooping_downdates_equal_a_fresh_solution_after_every_rejection():
    A, l, _, param = _dense_problem(seed=5, n=(150, 150), sd=(1.0, 1.0))
    bad = [4, 17, 60, 61, 90]
    l = l.copy()
    for i, g in enumerate(bad):
        l[3 * g + i % 3] += (6 + 2 * i) * (-1) ** i
    k = snooping_critical_value(0.001)
    ref, s0 = _naive_snoop(A, l, param, k)
    res = snoop(A, l, param, F, 1e-6, 0.001)
    assert [g for g, _, _, _ in res.rejected] == [g for g, _ in ref]
    assert [w for _, w, _, _ in res.rejected] == pytest.approx([w for _, w in ref], rel=1e-8)
    assert set(bad) <= {g for g, _ in ref}
    assert res.sigma0 == pytest.approx(s0, rel=1e-8)


def test_snooping_with_components_weights_the_rows_by_them():
    """Planimetric sd 1, height 3, equal a priori weights: without components the height rows
    are flagged wholesale; with them only the planted blunder."""
    rng = np.random.default_rng(2)
    param = Parameterisation.of(base_names(3), 3)
    d = param.tangent_scale(F)
    A = rng.normal(size=(900, d.size)) / d[None, :]
    comp = np.tile([0, 0, 1], 300)
    l = A @ (rng.normal(size=d.size) * d) + rng.normal(size=900) * np.array([1.0, 3.0])[comp]
    l[3 * 50 + 2] += 40
    plain = snoop(A, l, param, F, 1e-6, 0.001)
    vc = snoop(A, l, param, F, 1e-6, 0.001, components=comp, n_components=2)
    assert len(plain.rejected) > 3
    assert [g for g, *_ in vc.rejected] == [50]
    assert vc.components.factor == pytest.approx([1.0, 3.0], rel=0.1)
    assert vc.sigma0 == pytest.approx(1.0, rel=0.1)


def test_snooping_without_redundancy_raises_no_warning():
    """Rows that alone determine parameters have r = 0: skipped, no division warning."""
    rng = np.random.default_rng(1)
    param = Parameterisation.of(base_names(3), 3)
    d = param.tangent_scale(F)
    A = rng.normal(size=(60, d.size)) / d[None, :]
    A[:3, 3:] = 0.0
    A[3:, :3] = 0.0  # parameters 0-2 only in the first pair's 3 rows: residuals 0, r = 0
    l = rng.normal(size=60)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = snoop(A, l, param, F, 1e-6, 0.001)
        vc = snoop(A, l, param, F, 1e-6, 0.001, components=np.tile([0, 0, 1], 20), n_components=2)
    assert res.redundancy[:3].max() < 0.05 and vc.keep[0]


def test_the_statistics_do_not_load_scipy_stats():
    code = ("import sys, postcal, postcal.fit.solve, postcal.stats.snooping, postcal.stats.congruency; "
            "print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_step_down_rejects_the_odd_strip_and_only_it():
    """40 strips, one of them with other orientation errors: it is rejected (first round), the
    clean ones survive the rounds after it (it no longer pulls the rest's solution)."""
    base = BlockSpec(strips=40, photos=8, params=TRUE, model_noise=(0.01, 0.025), seed=9)
    odd = BlockSpec(**{**base.__dict__, "params": {**TRUE, "phi1": -3e-4, "omega2": -2.5e-4}})
    a, _ = simulate_block(base)
    b, _ = simulate_block(odd)
    table = a.copy()
    table.loc[table["strip"] == "S7"] = b.loc[b["strip"] == "S7"]
    block = postcal.io.block.block_from_table(table)
    for procedure in ("holm", "fdr"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = postcal.solve(block, config_for(base, strip_tests=procedure), method="direct")
        cong = res.congruency
        assert cong.rejected == ("S7",), procedure
        assert cong.per_strip["S7"].p_adjusted < 1e-6 and cong.final.passed
        assert "S7" not in cong.used and len(cong.used) == 39
        assert cong.control["rounds"] == 2
