"""The parameter choice and the named tables (postcal.fit.selection) against independent
computations: numpy least squares on the same rows, closed forms of hand-built designs with a
known null space, and a seeded simulated strip with injected parameters (docs/method.md
sections 5 and 8)."""

from __future__ import annotations

import re
import warnings
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

import postcal
from postcal.core.geometry import build_geometry
from postcal.core.parameters import Parameterisation
from postcal.errors import InputError
from postcal.fit.fitter import tie_rows
from postcal.fit.selection import (
    Setup,
    choose,
    parameter_table,
    parameter_tables,
    significant,
    with_leakage,
)
from postcal.results.records import Status
from postcal.simulation import BlockSpec
from postcal.stats.normals import Normals, normals, residual_ss, stacked_solve_normals

from ..conftest import TRUE, block_of, config_for, named_truth

F = 152.0  # mm
RO = ["phi1", "kappa1", "phi2", "omega2", "kappa2"]
BASE = RO + ["pa1", "pa2", "pa3", "pb1", "pb2", "pb3"]
K = len(BASE)
AT = {n: i for i, n in enumerate(BASE)}
# tangent units (rad; p/f): a p term of 1 um is 1e-3 mm / 152 mm in an image tangent
D_BASE = np.array([1.0 if n in RO else 1000.0 * F for n in BASE])
MGON_PER_RAD = 400_000.0 / (2.0 * np.pi)  # 400 gon = 2 pi rad, 1 gon = 1000 mgon
# the size of one unit of the synthetic designs in tangent units: 1e-4 rad, 15 um of p
SIZE = 1e-4


def _cfg(params="auto", rows=3, **estimation):
    return postcal.config_from_mapping({"camera": {"focal_length": F}, "p_field": {"rows": rows},
                                        "estimation": {"params": params, **estimation}})


def _setup(params="auto", **estimation) -> Setup:
    return Setup(_cfg(params, **estimation), F)


def _column(name: str) -> np.ndarray:
    """The base column of a named parameter, written out by hand from model.md section 3:
    pa_r = pd_r + ps_r, pb_r = pd_r - ps_r, so a unit pd is pa = pb = 1, a unit ps pa = 1,
    pb = -1; digits tie rows."""
    col = np.zeros(K)
    if name in RO:
        col[AT[name]] = 1.0
        return col
    kind, digits = name[:2], name[2:]
    for r in digits:
        a, b = AT["pa" + r], AT["pb" + r]
        col[a], col[b] = {"pa": (1, 0), "pb": (0, 1), "pd": (1, 1), "ps": (1, -1)}[kind]
    return col


def _T(names) -> np.ndarray:
    return np.column_stack([_column(n) for n in names])


def _design(rng, m: int = 60, zero=(), same=()) -> np.ndarray:
    """A random whitened design in base units whose columns are standard normal in tangent
    units (a well conditioned problem: its smallest relative singular value is about 0.4, far
    above the rank tolerance 0.03); ``zero``: columns not observed, ``same``: pairs of columns
    that act alike (the second a copy of the first)."""
    A = rng.normal(size=(m, K)) / D_BASE
    for n in zero:
        A[:, AT[n]] = 0.0
    for a, b in same:
        A[:, AT[b]] = A[:, AT[a]]
    return A


def _lsq(A: np.ndarray, l: np.ndarray, names):
    """numpy least squares of l on the columns of ``names``: values, cofactor, sigma0, dof."""
    T = _T(names)
    d = np.array([1.0 if n in RO else 1000.0 * F for n in names])
    X = (A @ T) * d  # columns in tangent units: well scaled for lstsq
    xs, *_ = np.linalg.lstsq(X, l, rcond=None)
    dof = l.size - X.shape[1]
    r = l - X @ xs
    Q = np.linalg.inv(X.T @ X) * np.outer(d, d)
    return xs * d, Q, float(np.sqrt(r @ r / dof)) if dof > 0 else None, dof


def _neq(A, l) -> Normals:
    return Normals(A.T @ A, A.T @ l, float(l @ l), l.size)


def _rows_of(table):
    return {p.name: p for p in table}


# --- the seeded simulated strip (exact forward model, model noise, true TRUE) ---------------

SPEC = BlockSpec(strips=1, photos=8, params=TRUE, model_noise=(0.03, 0.05), seed=4)


@pytest.fixture(scope="module")
def strip():
    """Whitened rows of the same-strip pairs of one simulated strip, and their normals."""
    block, truth, _ = block_of(SPEC)
    cfg = config_for(SPEC, sd_xy=0.03, sd_z=0.05)
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the end models' single points: not an issue here
        rows, _, _ = tie_rows(block, geom, cfg)
    assert rows.image is None  # whitened by the sd per axis: Aw, lw are the rows of the fit
    return rows.Aw, rows.lw, normals(rows.Aw, rows.lw), cfg, truth


# --- choose -----------------------------------------------------------------------------------

def test_choose_list_and_paper_give_the_named_columns():
    neq = _neq(_design(np.random.default_rng(0)), np.zeros(60))
    names = ["phi1", "kappa1", "phi2", "omega2", "kappa2", "pa13", "pa2", "pd2", "ps13"]
    got = choose(neq, _setup(names))
    assert got.names == tuple(names)
    np.testing.assert_array_equal(got.T, _T(names))  # exact: columns of 0, 1, -1
    paper = choose(neq, _setup("paper"))
    assert paper.names == tuple(RO + ["pd13", "ps13", "pd2", "ps2"])
    np.testing.assert_array_equal(paper.T, _T(paper.names))


@pytest.mark.parametrize("zero, same, expected", [
    # kappa2 and every pb unobserved: the null space is e_kappa2, e_pb1, e_pb2, e_pb3
    (("kappa2", "pb1", "pb2", "pb3"), (), ["phi1", "kappa1", "phi2", "omega2", "pa2", "pa1", "pa3"]),
    # pa3 acts as pa1: null space e_pa1 - e_pa3, so rows 1 and 3 are tied (pa13)
    ((), (("pa1", "pa3"),), RO + ["pa2", "pa13", "pb2", "pb1", "pb3"]),
    # nothing missing: all eleven, in the order of the groups (middle row before the pair)
    ((), (), RO + ["pa2", "pa1", "pa3", "pb2", "pb1", "pb3"]),
])
def test_choose_auto_drops_exactly_the_null_space(zero, same, expected):
    A = _design(np.random.default_rng(1), zero=zero, same=same)
    # the hand-built null space, checked independently by an SVD of the scaled design
    s, V = np.linalg.svd(A * D_BASE)[1:]
    null = V[s < 1e-10 * s[0]].T  # exact zeros/copies: rounding level
    assert null.shape[1] == len(zero) + len(same)
    touched = {BASE[i] for i in np.flatnonzero(np.abs(null).sum(axis=1) > 1e-12)}
    assert touched == set(zero) | {n for pair in same for n in pair}
    got = choose(_neq(A, np.zeros(60)), _setup("auto"))
    assert list(got.names) == expected
    # what is kept is of full column rank, and adding any dropped base column loses rank
    X = A @ _T(expected)
    assert np.linalg.matrix_rank(X * (X ** 2).sum(0) ** -0.5) == len(expected)
    for n in sorted(set(BASE) - set(expected)):  # (pa1 beside pa13 = 2 pa1 as well)
        Y = np.column_stack([X, A[:, AT[n]]])
        norms = np.sqrt((Y ** 2).sum(0))
        assert np.linalg.matrix_rank(Y / np.where(norms > 0, norms, 1.0)) == len(expected)


@pytest.mark.parametrize("weak", [0.01, 0.3])
def test_choose_auto_uses_the_rank_tolerance(weak):
    """kappa2 observed ``weak`` times as strongly as the others: dropped where the smallest
    singular value of the scaled design with it, relative to the largest of the full base
    design (numpy SVD), is below rank_tolerance 0.03, kept above."""
    A = _design(np.random.default_rng(12))
    A[:, AT["kappa2"]] *= weak
    full = np.linalg.svd(A * D_BASE, compute_uv=False)
    rel = full[-1] / full[0]  # all eleven: kappa2 is the weakest direction
    assert abs(rel - 0.03) > 0.005  # clearly on one side (0.007 and 0.21 here)
    got = choose(_neq(A, np.zeros(60)), _setup("auto"))
    assert ("kappa2" in got.names) == (rel > 0.03)
    assert len(got.names) == K - (rel <= 0.03)


def test_choose_auto_on_one_strip_is_the_documented_set(strip):
    """docs/method.md section 5: one strip selects 5 RO + pa2 + pa13 (pa1, pa3 not separable,
    no pb); the independent check: the scaled design of the full base set has exactly the
    rank 7 of the table there (one strip, 11 tried, rank 7)."""
    Aw, _, neq, cfg, _ = strip
    sv = np.linalg.svd(Aw * D_BASE, compute_uv=False)
    assert int((sv > 0.03 * sv[0]).sum()) == 7
    assert choose(neq, Setup(cfg, F)).names == tuple(RO + ["pa2", "pa13"])


@pytest.mark.parametrize("params, rows", [
    (("phi1", "pa4"), 3),  # no row 4 of 3
    (("phi1", "phi1"), 3),  # twice
    (("pa1", "pd1", "ps1"), 3),  # dependent by definition: pa1 = pd1 + ps1
    ("paper", 5),  # the paper's nine are defined for 3 rows only
])
def test_choose_refuses_a_wrong_parameter_set(params, rows):
    cfg = _cfg(rows=rows)  # the list goes round the config's own check: choose must refuse it
    cfg = replace(cfg, estimation=replace(cfg.estimation, params=params))
    neq = Normals(np.eye(5 + 2 * rows), np.zeros(5 + 2 * rows), 0.0, 30)
    with pytest.raises(InputError):
        choose(neq, Setup(cfg, F))


# --- significant --------------------------------------------------------------------------

# true values in tangent units (the sd of one is about 0.15 here): clear, nil and borderline
TRUE_TANGENT = {"phi1": 1.0, "kappa1": 0.8, "phi2": 0.0, "omega2": 0.3, "kappa2": 0.0,
                "pa1": 0.6, "pa2": 0.0, "pa3": 0.3, "pb1": 0.35, "pb2": 0.0, "pb3": 0.0}


def _hand_backward(A, l, names, alpha):
    """Backward elimination written out: numpy least squares, t = |x| / (s0 sqrt(Q_ii)),
    drop the smallest |t| while it is below the two-sided t quantile (scipy)."""
    names = list(names)
    dropped = []
    while names:
        x, Q, s0, dof = _lsq(A, l, names)
        t = np.abs(x) / (s0 * np.sqrt(np.diag(Q)))
        worst = int(np.argmin(t))
        if t[worst] >= stats.t.ppf(1 - alpha / 2, dof):
            break
        dropped.append(names.pop(worst))
    return names, dropped


@pytest.mark.parametrize("seed", [3, 5])
def test_auto_significant_is_backward_elimination_by_hand(seed):
    rng = np.random.default_rng(seed)
    A = _design(rng)
    u = np.array([TRUE_TANGENT[n] for n in BASE]) * SIZE * D_BASE
    l = A @ u + SIZE * rng.normal(size=60)
    neq = _neq(A, l)
    auto = RO + ["pa2", "pa1", "pa3", "pb2", "pb1", "pb3"]
    results = {}
    for alpha in (0.05, 0.25):
        kept, dropped = _hand_backward(A, l, auto, alpha)
        assert len(dropped) >= 2 and len(kept) >= 4  # the elimination has work to do
        assert list(choose(neq, _setup("auto-significant", alpha=alpha)).names) == kept
        results[alpha] = kept
    # a larger alpha keeps more: the level is used, not a fixed quantile
    assert set(results[0.05]) < set(results[0.25])


def test_significant_re_solves_after_each_removal():
    """One-shot removal of every |t| below the limit differs from backward elimination on
    this design (a parameter insignificant at first becomes significant once its correlated
    neighbour is gone): significant() must give the backward result."""
    rng = np.random.default_rng(11)
    A = _design(rng)
    # pa3 nearly a copy of pa1 (correlation ~0.99): both insignificant together, pa1 clear alone
    A[:, AT["pa3"]] = A[:, AT["pa1"]] + 0.15 * rng.normal(size=60) / D_BASE[AT["pa3"]]
    u = np.array([1.0, 0.8, 0, 0, 0, 0.5, 0, 0, 0, 0, 0]) * SIZE * D_BASE
    l = A @ u + SIZE * rng.normal(size=60)
    names = RO + ["pa1", "pa3"]
    x, Q, s0, dof = _lsq(A, l, names)
    t = np.abs(x) / (s0 * np.sqrt(np.diag(Q)))
    crit = stats.t.ppf(0.975, dof)
    one_shot = [n for n, ti in zip(names, t) if ti >= crit]
    kept, _ = _hand_backward(A, l, names, 0.05)
    assert "pa1" in kept and "pa1" not in one_shot  # the design does what it is meant to
    got = significant(_neq(A, l), Parameterisation.of(names, 3),
                      _setup("auto-significant"))
    assert list(got.names) == kept


# --- parameter_table ---------------------------------------------------------------------

def test_parameter_table_against_least_squares_on_the_rows(strip):
    Aw, lw, neq, cfg, truth = strip
    setup = Setup(cfg, F)
    param = choose(neq, setup)
    est = setup.solve(neq, param)
    dof = neq.n_obs - est.rank
    sigma0 = float(np.sqrt(residual_ss(neq, est) / dof))
    table = _rows_of(parameter_table(est, sigma0, cfg, dof))
    x, Q, s0, dof_ls = _lsq(Aw, lw, param.names)
    assert dof == dof_ls == lw.size - 7
    # 1e-6: two double-precision solutions of a problem of condition ~1e2 (tangent units)
    # agree to ~1e-12; a wrong divisor of sigma0 (dof - 1) alone would be off by 1 %
    assert sigma0 == pytest.approx(s0, rel=1e-6)
    crit = stats.t.ppf(1 - cfg.estimation.alpha / 2, dof)
    flags = []
    for i, name in enumerate(param.names):
        p = table[name]
        sd = s0 * np.sqrt(Q[i, i])
        assert p.value == pytest.approx(x[i], rel=1e-6)
        assert p.sigma == pytest.approx(sd, rel=1e-6)
        assert p.t_value == pytest.approx(x[i] / sd, rel=1e-6)
        assert p.significant == (abs(x[i] / sd) > crit)
        assert p.unit == ("rad" if name in RO else "um")
        # the injected truth within 4 sd (seeded: a fixed draw, not a flaky bound)
        assert abs(p.value - named_truth(name, truth["parameters"])) < 4 * sd
        flags.append(p.significant)
    assert True in flags and False in flags  # pa2 (-5 um, sd 3.6) is not significant here
    assert table["pa13"].status is Status.TIED
    assert table["pa13"].note == "rows 1, 3 tied (pa1 = pa3 assumed)"
    assert all(table[n].status is Status.ESTIMATED and table[n].note == "" for n in RO + ["pa2"])
    # the base parameters left out by auto: not estimable, with the reason
    for n in ("pa1", "pa3"):
        assert table[n].status is Status.NOT_ESTIMABLE
        assert table[n].note == "not separable: estimated only as pa13"
    for n in ("pb1", "pb2", "pb3"):
        assert table[n].status is Status.NOT_ESTIMABLE
        assert table[n].note == "not determined by these data: held at 0"
    assert all(table[n].value is None and table[n].sigma is None for n in ("pa1", "pb2"))
    assert list(table) == list(param.names) + ["pa1", "pa3", "pb1", "pb2", "pb3"]


def test_parameter_table_without_sigma0_or_redundancy(strip):
    _, _, neq, cfg, _ = strip
    setup = Setup(cfg, F)
    est = setup.solve(neq, choose(neq, setup))
    table = parameter_table(est, None, cfg, 40)
    assert all(p.sigma is None and p.significant is None for p in table)
    values = [p.value for p in table if p.status.is_unknown]
    np.testing.assert_array_equal(values, est.values)
    # dof 0: sd still given, no t test
    table = parameter_table(est, 1.0, cfg, 0)
    assert all(p.significant is None for p in table)
    assert table[0].sigma == pytest.approx(np.sqrt(est.cofactor[0, 0]), rel=1e-12)


def test_parameter_table_derived_pd_ps_and_fixed_rows():
    rng = np.random.default_rng(7)
    A = _design(rng)
    names = RO + ["pa13", "pa2", "pb2"]
    u = _T(names) @ (np.array([1, -1, 0.5, 0.5, -0.5, 1.0, -0.7, 0.4]) * SIZE *
                     np.array([1.0] * 5 + [1000.0 * F] * 3))
    l = A @ u + SIZE * rng.normal(size=60)
    neq = _neq(A, l)
    cfg = _cfg(names)
    est = Setup(cfg, F).solve(neq, choose(neq, Setup(cfg, F)))
    x, Q, s0, dof = _lsq(A, l, names)
    table = _rows_of(parameter_table(est, s0, cfg, dof))
    a, b = names.index("pa2"), names.index("pb2")
    for kind, sign in (("pd2", 1.0), ("ps2", -1.0)):
        g = np.zeros(len(names))
        g[a], g[b] = 0.5, 0.5 * sign
        # pd = (pa + pb)/2, ps = (pa - pb)/2 and their sd by propagation of the lstsq covariance
        assert table[kind].value == pytest.approx(0.5 * (x[a] + sign * x[b]), rel=1e-6)
        assert table[kind].sigma == pytest.approx(s0 * np.sqrt(g @ Q @ g), rel=1e-6)
        assert table[kind].status is Status.DERIVED and table[kind].unit == "um"
    # an explicit list: the base parameters it leaves out are fixed, with what carries them
    assert table["pa1"].status is table["pb3"].status is Status.FIXED
    assert table["pa1"].note == "enters through pa13"
    assert table["pb1"].note == "not in the parameter list: held at 0"
    assert "pa2" not in {n for n, p in table.items() if p.status is Status.FIXED}


def test_parameter_table_names_what_the_data_do_not_determine():
    """The paper's nine on a design without pb: pd and ps enter only as their sum, so the null
    space is pd13 - ps13 and pd2 - ps2; the RO errors stay determined and equal least squares
    on the estimable part."""
    rng = np.random.default_rng(8)
    A = _design(rng, zero=("pb1", "pb2", "pb3"))
    l = rng.normal(size=60)
    neq = _neq(A, l)
    cfg = _cfg("paper")
    param = choose(neq, Setup(cfg, F))
    est = Setup(cfg, F).solve(neq, param)
    dof = neq.n_obs - est.rank
    assert est.rank == 7
    table = _rows_of(parameter_table(est, 1.0, cfg, dof))
    for n in ("pd13", "ps13", "pd2", "ps2"):
        assert table[n].status is Status.NOT_ESTIMABLE and table[n].value is None
        assert table[n].note == "the data do not determine: pd13 - ps13; pd2 - ps2"
    x, _, _, _ = _lsq(A, l, RO + ["pa13", "pa2"])  # the same model written estimably
    for i, n in enumerate(RO):
        assert table[n].value == pytest.approx(x[i], rel=1e-6, abs=1e-12)
    assert not any(p.status is Status.DERIVED for p in table.values())


# --- with_leakage -------------------------------------------------------------------------

_PART = re.compile(r"([+-][0-9.e+-]+) (\S+) per (\S+) of (\w+)")
_TYP = {"rad": 1e-4, "um": 5.0}  # the module's typical sizes, docs: "a fifth of its own size"


def _notes(table):
    out = {}
    for p in table:
        _, _, text = p.note.partition("absorbs the base parameters held at 0: ")
        out[p.name] = {m[3]: (float(m[0]), m[1], m[2]) for m in _PART.findall(text)}
    return out


def test_with_leakage_closed_form_of_a_tied_pair():
    """pa3 acts as pa1: a unit of the left-out pa1 (or pa3) is reproduced exactly by
    pa13 = 1/2 and moves nothing else."""
    A = _design(np.random.default_rng(2), same=(("pa1", "pa3"),))
    neq = _neq(A, np.zeros(60))
    cfg = _cfg("auto")
    est = Setup(cfg, F).solve(neq, choose(neq, Setup(cfg, F)))
    table = with_leakage(parameter_table(est, 1.0, cfg, 50), est, neq.N, cfg)
    rows = _rows_of(table)
    # pa13 stands for its rows (it moves by 1/2 per unit of each): a tie, not a combination
    assert rows["pa13"].note == "rows 1, 3 tied (pa1 = pa3 assumed)"
    assert rows["pa13"].status is Status.TIED and rows["pa13"].estimand == ""
    assert all(rows[n].note == "" for n in RO + ["pa2", "pb1", "pb2", "pb3"])


def test_with_leakage_is_n_ee_inverse_n_eo():
    rng = np.random.default_rng(4)
    A = _design(rng)
    A[:, AT["pb1"]] += 3.0 * A[:, AT["kappa1"]] / D_BASE[AT["pb1"]]  # strong couplings
    A[:, AT["pa1"]] += 1.0 * A[:, AT["pa2"]]
    A[:, AT["kappa2"]] += 0.5 * A[:, AT["pa2"]] * D_BASE[AT["pa2"]] + 0.8 * A[:, AT["omega2"]]
    names = ["phi1", "kappa1", "phi2", "omega2", "pa2", "pa13"]
    missing = ["kappa2", "pa1", "pa3", "pb1", "pb2", "pb3"]  # an angle among them
    neq = _neq(A, np.zeros(60))
    cfg = _cfg(names)  # explicit: the left-out ones are fixed at 0
    est = Setup(cfg, F).solve(neq, choose(neq, Setup(cfg, F)))
    table = with_leakage(parameter_table(est, 1.0, cfg, 50), est, neq.N, cfg)
    Te, To = _T(names), _T(missing)
    G = np.linalg.solve(Te.T @ neq.N @ Te, Te.T @ neq.N @ To)  # N_ee^-1 N_eo
    # the same, as the move of the least-squares estimate under a unit of each left-out one
    for j, b in enumerate(missing):
        moved, _, _, _ = _lsq(A, A[:, AT[b]], names)
        np.testing.assert_allclose(moved, G[:, j], rtol=1e-6, atol=1e-9 * np.abs(G).max())
    notes = _notes(table)
    shown = set()
    for i, name in enumerate(names):
        ui = "rad" if name in RO else "um"
        for j, b in enumerate(missing):
            ub = "rad" if b in RO else "um"
            rel = abs(G[i, j]) * _TYP[ub] / _TYP[ui]
            assert abs(rel - 0.2) > 0.01  # no case at the threshold (the design is seeded)
            if rel <= 0.2 or (name, b) in (("pa13", "pa1"), ("pa13", "pa3")):  # or its own rows
                assert b not in notes[name], (name, b)
                continue
            shown.add((ui, ub))
            # in the display unit (mgon) for angles; .2g shows 2 digits: within 5 %
            g = G[i, j] * (MGON_PER_RAD if ui == "rad" else 1.0) / (MGON_PER_RAD if ub == "rad" else 1.0)
            value, unit, per = notes[name][b]
            assert value == pytest.approx(g, rel=0.05)
            assert (unit, per) == ("mgon" if ui == "rad" else "um", "mgon" if ub == "rad" else "um")
    # the notes are there to be checked, of every pair of units
    assert shown == {("rad", "rad"), ("rad", "um"), ("um", "rad"), ("um", "um")}
    # the base normal matrix of another size is refused, not broadcast
    with pytest.raises(ValueError):
        with_leakage(parameter_table(est, 1.0, cfg, 50), est, neq.N[:-1, :-1], cfg)


def test_with_leakage_leaves_a_full_set_alone():
    A = _design(np.random.default_rng(6))
    neq = _neq(A, np.zeros(60))
    cfg = _cfg("auto")
    est = Setup(cfg, F).solve(neq, choose(neq, Setup(cfg, F)))
    table = parameter_table(est, 1.0, cfg, 49)
    assert len(est.param.names) == K
    assert with_leakage(table, est, neq.N, cfg) == table


# --- parameter_tables --------------------------------------------------------------------

def test_parameter_tables_are_the_per_strip_tables():
    rng = np.random.default_rng(9)
    names = RO + ["pa13", "pa2", "pb2"]
    cfg = _cfg(names)
    param = choose(_neq(_design(rng), np.zeros(60)), Setup(cfg, F))
    u = _T(names) @ (np.array([1, -1, 0.2, 0.5, -0.5, 1.0, -0.7, 0.1]) * SIZE *
                     np.array([1.0] * 5 + [1000.0 * F] * 3))
    designs = [_design(rng), _design(rng, m=14), _design(rng, zero=("pb2",)), _design(rng)]
    ls = [A @ u + SIZE * rng.normal(size=A.shape[0]) for A in designs]
    # group 1 (dof 6): move phi2 and pa2 along their own columns (the residuals do not change)
    # to t = 2.51 and 2.41, between the t quantiles of 5, 6 and 7 dof (2.571, 2.447, 2.365):
    # significant at 6 dof, phi2 not at 5, pa2 at 7
    x, Q, s0, _ = _lsq(designs[1], ls[1], names)
    for name, t in (("phi2", 2.51), ("pa2", 2.41)):
        i = names.index(name)
        ls[1] = ls[1] + (t * s0 * np.sqrt(Q[i, i]) - x[i]) * (designs[1] @ _T(names)[:, i])
    N = np.stack([A.T @ A for A in designs])
    n = np.stack([A.T @ l for A, l in zip(designs, ls)])
    sol = stacked_solve_normals(N, n, param, F, cfg.estimation.rank_tolerance)
    dof = np.array([l.size for l in ls]) - sol.rank
    lPl = np.array([l @ l for l in ls])
    omega = lPl - (sol.values * (n @ param.T)).sum(axis=1)
    sigma0 = [float(np.sqrt(o / d)) for o, d in zip(omega, dof)]
    sigma0[3] = None  # no sd for the last: the table gives none
    tables = parameter_tables(sol, sigma0, dof, N, cfg)
    assert tables[2] is None  # pb2 not observed there: made on its own
    for j in (0, 1, 3):
        est = sol.estimate(j)
        one = with_leakage(parameter_table(est, sigma0[j], cfg, int(dof[j])), est, N[j], cfg)
        got = tables[j]
        assert got is not None and len(got) == len(one)
        for a, b in zip(got, one):
            assert (a.name, a.unit, a.status, a.note, a.significant) == \
                   (b.name, b.unit, b.status, b.note, b.significant)
            # the same arithmetic batched: equal to rounding
            assert (a.value is None) == (b.value is None)
            if a.value is not None:
                assert a.value == pytest.approx(b.value, rel=1e-12, abs=0)
            assert (a.sigma is None) == (b.sigma is None)
            if a.sigma is not None:
                assert a.sigma == pytest.approx(b.sigma, rel=1e-12)
        # and both are least squares on the group's rows
        x, Q, s0, _ = _lsq(designs[j], ls[j], names)
        rows = _rows_of(got)
        for i, name in enumerate(names):
            assert rows[name].value == pytest.approx(x[i], rel=1e-6)
            if sigma0[j] is not None:
                assert rows[name].sigma == pytest.approx(s0 * np.sqrt(Q[i, i]), rel=1e-6)
        assert rows["pd2"].value == pytest.approx(0.5 * (x[6] + x[7]), rel=1e-6)
    assert tables[1] is not None
    one = _rows_of(tables[1])
    assert dof[1] == 6 and one["phi2"].significant is True and one["pa2"].significant is False
    assert one["phi2"].t_value == pytest.approx(2.51, rel=1e-6)
    assert any("absorbs" in p.note for t in tables if t for p in t)


def test_auto_significant_reports_the_undetermined_as_not_estimable(strip):
    """What the data do not determine is not_estimable also under auto-significant; what its
    t tests removed is fixed, with a note that says so (the same parameter under auto is
    estimated and not significant)."""
    _, _, neq, cfg, _ = strip
    cfg = replace(cfg, estimation=replace(cfg.estimation, params="auto-significant"))
    setup = Setup(cfg, F)
    est = setup.solve(neq, choose(neq, setup))
    assert "pb1" not in est.param.names
    table = _rows_of(parameter_table(est, 1.0, cfg, 40))
    # as under auto (test_parameter_table_against_least_squares_on_the_rows): rank 7 of 11,
    # no pb direction determined
    for n in ("pb1", "pb2", "pb3"):
        assert table[n].status is Status.NOT_ESTIMABLE, (n, table[n])
    assert all("parameter list" not in p.note for p in table.values())
    assert est.param.dropped == ("pa2",)
    assert table["pa2"].status is Status.FIXED and table["pa2"].value is None
    assert table["pa2"].note.startswith("not significant: removed by the t tests")
    auto = Setup(replace(cfg, estimation=replace(cfg.estimation, params="auto")), F)
    plain = auto.solve(neq, choose(neq, auto))
    dof = neq.n_obs - plain.rank
    s0 = float(np.sqrt(residual_ss(neq, plain) / dof))
    i = plain.param.index("pa2")
    t = abs(plain.values[i]) / (s0 * np.sqrt(plain.cofactor[i, i]))
    assert t < stats.t.ppf(1 - cfg.estimation.alpha / 2, dof), t  # two-sided


# --- weak, combined -------------------------------------------------------------------------------

def test_a_weak_parameter_is_estimated_with_a_note():
    """pa3 a near copy of pa1 (their difference has a relative singular value of about 0.05):
    both determined (above the rank tolerance 0.03), so both estimated, each with a note that
    gives its strength 1 / sqrt(top (S^-1)_ii), computed here from the scaled normals."""
    rng = np.random.default_rng(5)
    A = _design(rng, m=400, zero=("pb1", "pb2", "pb3"))
    A[:, AT["pa3"]] = A[:, AT["pa1"]] + 0.06 * rng.normal(size=400) / D_BASE[AT["pa1"]]
    neq = _neq(A, np.zeros(400))
    setup = _setup("auto")
    param = choose(neq, setup)
    assert {"pa1", "pa3"} <= set(param.names)
    est = setup.solve(neq, param)
    table = _rows_of(parameter_table(est, 1.0, setup.config, 300))
    d = np.array([1.0 if n in RO else 1000.0 * F for n in BASE])
    top = np.linalg.eigvalsh(neq.N * np.outer(d, d))[-1]
    names = list(param.names)
    dn = np.array([1.0 if n in RO else 1000.0 * F for n in names])
    S = (param.T.T @ neq.N @ param.T) * np.outer(dn, dn)
    want = 1.0 / np.sqrt(top * np.diag(np.linalg.inv(S)))
    np.testing.assert_allclose(est.strength, want, rtol=1e-8)
    weak = {n for n, s in zip(names, want) if s < 3 * 0.03}
    assert weak == {"pa1", "pa3"}, dict(zip(names, want))
    for n in names:
        p = table[n]
        assert p.status is Status.ESTIMATED and p.value is not None and p.sigma is not None
        assert ("weakly determined" in p.note) == (n in weak), (n, p.note)
    assert f"relative singular value {want[names.index('pa1')]:.2g}" in table["pa1"].note


_TERM = re.compile(r"([+-]) (?:([0-9.e+-]+)(?: (\S+))? x )?(\([^)]*\)|\w+)")


def estimand_terms(text: str) -> tuple[str, dict[str, float]]:
    """The name and {base parameter: coefficient} of an estimand ('phi2 + 0.57 mgon/um x (pa1
    + pa3)'), parsed independently of the code that writes it."""
    name, _, rest = text.partition(" ")
    out: dict[str, float] = {}
    for sign, mag, _, what in _TERM.findall(rest):
        g = (-1.0 if sign == "-" else 1.0) * (float(mag) if mag else 1.0)
        inner = what.strip("()").split(" ")
        out[inner[0]] = g
        for op, b in zip(inner[1::2], inner[2::2]):
            out[b] = g if op == "+" else -g
    return name, out


def test_the_estimand_names_what_each_combined_value_moves_with():
    """Every parameter with a note of what it absorbs is combined, and its estimand names the
    same coefficients (display units) as the note; one printed coefficient groups its names."""
    rng = np.random.default_rng(4)
    A = _design(rng)
    A[:, AT["pb1"]] += 3.0 * A[:, AT["kappa1"]] / D_BASE[AT["pb1"]]
    A[:, AT["pa1"]] += 1.0 * A[:, AT["pa2"]]
    A[:, AT["kappa2"]] += 0.5 * A[:, AT["pa2"]] * D_BASE[AT["pa2"]] + 0.8 * A[:, AT["omega2"]]
    names = ["phi1", "kappa1", "phi2", "omega2", "pa2", "pa13"]
    neq = _neq(A, np.zeros(60))
    cfg = _cfg(names)
    est = Setup(cfg, F).solve(neq, choose(neq, Setup(cfg, F)))
    table = with_leakage(parameter_table(est, 1.0, cfg, 50), est, neq.N, cfg)
    notes = _notes(table)
    seen = 0
    for p in table:
        if not notes.get(p.name):
            assert p.status is not Status.COMBINED and p.estimand == ""
            continue
        seen += 1
        assert p.status is Status.COMBINED and p.status.is_unknown and p.status.has_value
        name, terms = estimand_terms(p.estimand)
        assert name == p.name
        shown = {b: v for b, (v, _, _) in notes[p.name].items()}
        assert set(terms) == set(shown), (p.estimand, shown)
        for b, g in terms.items():
            assert g == pytest.approx(shown[b], rel=1e-9), (p.estimand, b)
    assert seen >= 3
