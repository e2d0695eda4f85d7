"""postcal.linalg.sparse: solves against scipy's spsolve and dense solves, pivots, the rank check,
the reuse of the ordering, the switch between banded, CHOLMOD and SuperLU, and the diagonal
blocks of the inverse against the dense inverse.

The CHOLMOD tests need the optional cvxopt package (``pip install -e '.[cholmod]'``, which
`make test` and CI install); they are skipped only where it cannot be imported."""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import given, settings
from hypothesis import strategies as st

from postcal.linalg import ordering, sparse, supernodes

REQUIRED = os.environ.get("POSTCAL_REQUIRE_CHOLMOD", "") not in ("", "0")  # set by .ci/run
CHOLMOD = pytest.mark.skipif(not ordering.cholmod_available() and not REQUIRED,
                             reason="cvxopt (CHOLMOD) not installed: pip install -e '.[cholmod]'")
METHODS = ["banded", "superlu", pytest.param("cholmod", marks=CHOLMOD)]


def strip_block(strips: int, per: int, seed: int = 0, overlap: bool = False) -> sp.csc_matrix:
    """SPD matrix with the pattern of a reduced model system: 7 x 7 blocks per model, coupled
    with the next model of its strip and with the same model of the next strip (``overlap``:
    also with the second next model of its strip and with the neighbours of the same model in
    the next strip, as with 60 % forward and 30 % side overlap)."""
    rng = np.random.default_rng(seed)
    M = strips * per
    pairs = [(k, k + 1) for k in range(M) if (k + 1) % per]
    pairs += [(k, k + per) for k in range(M - per)]
    if overlap:
        pairs += [(k, k + 2) for k in range(M) if k % per < per - 2]
        pairs += [(k, k + per + d) for k in range(M - per - 1) for d in (-1, 1)
                  if 0 <= k % per + d < per]
    A = sp.lil_matrix((7 * M, 7 * M))
    for a, b in pairs:  # each tie adds a positive semi-definite 14 x 14 term
        J = rng.normal(size=(6, 14))
        idx = np.r_[7 * a:7 * a + 7, 7 * b:7 * b + 7]
        A[np.ix_(idx, idx)] = A[np.ix_(idx, idx)].toarray() + J.T @ J
    A = A.tocsc() + sp.diags(rng.uniform(0.5, 2.0, 7 * M))
    # unknowns of very different scale, as shifts (m) and rotations (rad)
    s = sp.diags(np.tile([1.0, 1.0, 1.0, 1e3, 1e3, 1e3, 1e2], M))
    return (s @ A @ s).tocsc()


def ldl_pivots(N: np.ndarray, order: np.ndarray) -> np.ndarray:
    """D of N = L D L^T eliminating in ``order`` (dense), in the original numbering."""
    L = np.linalg.cholesky(N[np.ix_(order, order)])
    piv = np.empty(order.size)
    piv[order] = np.diag(L) ** 2
    return piv


@pytest.fixture(autouse=True)
def _fresh_cache():
    ordering._orderings.clear()


@CHOLMOD
def test_cholmod_is_installed():
    """Skipped where cvxopt is absent, failing where CI requires it ($POSTCAL_REQUIRE_CHOLMOD)."""
    assert ordering.cholmod_available(), "cvxopt does not import: pip install -e '.[cholmod]'"


def test_edge_rooted_order_narrows_the_band(monkeypatch):
    """On a block longer across the strips than along them, Cuthill-McKee rooted at the far
    edge gives a narrower band than RCM; analyse() keeps the narrower, and the solve is that
    of the matrix."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    N = strip_block(30, 6, overlap=True)
    edge = ordering._edge_rooted_cm(N)
    assert edge is not None
    np.testing.assert_array_equal(np.sort(edge), np.arange(N.shape[0]))
    rcm = np.asarray(reverse_cuthill_mckee(N, symmetric_mode=True))
    assert ordering.bandwidth(N, edge) < ordering.bandwidth(N, rcm)
    monkeypatch.setattr(ordering, "EDGE_CM_BAND", 0)
    o = ordering.analyse(N, "banded")
    assert o.bandwidth == min(ordering.bandwidth(N, edge), ordering.bandwidth(N, rcm))
    b = np.random.default_rng(3).normal(size=N.shape[0])
    np.testing.assert_allclose(sparse.factorize(N, o).solve(b), np.linalg.solve(N.toarray(), b),
                               rtol=1e-8)
    # two independent strips: not connected, RCM is kept
    assert ordering._edge_rooted_cm(sp.block_diag([strip_block(1, 4), strip_block(1, 4)]).tocsc()) is None


def test_grouped_order_keeps_groups_together_and_the_band():
    """Ordered on the graph of the models (groups of 7 unknowns): each model's unknowns stay
    together and in order, the band is no wider than ordering the unknowns one by one, and the
    factorisation solves the same system."""
    N = strip_block(12, 6, overlap=True)
    groups = np.arange(N.shape[0]) // 7
    o = ordering.analyse(N, "banded", groups=groups)
    assert (np.diff(groups[o.perm])[np.diff(groups[o.perm]) != 0] != 0).all()
    blocks = o.perm.reshape(-1, 7)
    np.testing.assert_array_equal(blocks - blocks[:, :1], np.tile(np.arange(7), (blocks.shape[0], 1)))
    assert o.bandwidth <= ordering.analyse(N, "banded").bandwidth
    b = np.random.default_rng(4).normal(size=N.shape[0])
    np.testing.assert_allclose(sparse.factorize(N, groups=groups).solve(b),
                               np.linalg.solve(N.toarray(), b), rtol=1e-8)
    with pytest.raises(ValueError):
        ordering.analyse(N, groups=groups[:-1])


@pytest.mark.parametrize("method", METHODS)
def test_quadratic_matches_dense(method):
    """B^T N^-1 B by the triangular factor (banded) or by solves equals the dense product."""
    N = strip_block(4, 6)
    B = np.random.default_rng(2).normal(size=(N.shape[0], 6))
    f = sparse.factorize(N, method=method)
    Q = f.quadratic(B)
    want = B.T @ np.linalg.solve(N.toarray(), B)
    np.testing.assert_allclose(Q, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    np.testing.assert_array_equal(Q, Q.T)
    assert f.quadratic(np.zeros((N.shape[0], 0))).shape == (0, 0)
    with pytest.raises(ValueError):
        f.quadratic(B[:-1])


@pytest.mark.parametrize("method", METHODS)
def test_solves_match_spsolve_and_dense(method):
    N = strip_block(4, 6)
    rng = np.random.default_rng(1)
    b, B = rng.normal(size=N.shape[0]), rng.normal(size=(N.shape[0], 5))
    f = sparse.factorize(N, method=method)
    assert f.method == method
    x = f.solve(b)
    assert x.shape == b.shape
    np.testing.assert_allclose(x, spla.spsolve(N, b), rtol=1e-8, atol=1e-12 * np.abs(x).max())
    X = f.solve(B)
    assert X.shape == B.shape
    np.testing.assert_allclose(X, np.linalg.solve(N.toarray(), B), rtol=1e-8,
                               atol=1e-12 * np.abs(X).max())
    assert f.solve(np.zeros((N.shape[0], 0))).shape == (N.shape[0], 0)


@pytest.mark.parametrize("method", METHODS)
def test_pivots_are_those_of_the_elimination_order(method):
    N = strip_block(3, 5)
    f = sparse.factorize(N, method=method)
    g = sparse.factorize(N, method=method)  # second time: the cached ordering
    for fac in (f, g):
        np.testing.assert_allclose(fac.pivots(), ldl_pivots(N.toarray(), fac.ordering.perm),
                                   rtol=1e-8)
        assert fac.weak().size == 0


@pytest.mark.parametrize("method", METHODS)
def test_ordering_is_reused_for_the_same_pattern(method):
    N = strip_block(5, 4)
    o = ordering.analyse(N, method)
    f = sparse.factorize(N, method=method)
    N2 = N.copy()
    N2.data = N2.data * 1.5  # new values, same pattern: the Gauss-Newton iterations
    g = sparse.factorize(N2, method=method)
    assert g.ordering is f.ordering  # from the cache, not analysed again
    np.testing.assert_array_equal(o.perm if o.perm is not None else f.ordering.perm,
                                  f.ordering.perm)
    h = sparse.factorize(N2, f.ordering)  # explicitly given
    b = np.ones(N.shape[0])
    np.testing.assert_allclose(h.solve(b), np.linalg.solve(N2.toarray(), b), rtol=1e-8)
    other = strip_block(2, 3)
    with pytest.raises(ValueError, match="pattern"):
        sparse.factorize(other, f.ordering)


def test_banded_order_narrows_a_scrambled_band():
    N = strip_block(3, 30)
    p = np.random.default_rng(2).permutation(N.shape[0])
    scrambled = N[p][:, p].tocsc()
    o = ordering.analyse(scrambled, "banded")
    assert o.bandwidth < 0.3 * N.shape[0]
    b = np.arange(N.shape[0], dtype=float)
    np.testing.assert_allclose(sparse.factorize(scrambled, o).solve(b),
                               spla.spsolve(scrambled, b), rtol=1e-8)


def test_auto_takes_cholmod_or_superlu_when_the_band_is_too_wide(monkeypatch, caplog):
    """A narrow band stays banded; a wide one (storage or work) takes CHOLMOD where cvxopt is
    installed, else SuperLU with one warning line naming the extra to install."""
    N = strip_block(6, 6)
    assert ordering.analyse(N).method == "banded"
    for key in ("BAND_BYTES", "BAND_WORK"):
        with monkeypatch.context() as m:
            m.setattr(ordering, key, 8)
            assert ordering.analyse(N).method == ("cholmod" if ordering.cholmod_available() else "superlu")
    monkeypatch.setattr(ordering, "BAND_WORK", 8)
    monkeypatch.setattr(ordering, "_CHOLMOD", False)  # as without cvxopt
    monkeypatch.setattr(ordering, "_said", set())
    with caplog.at_level("WARNING", logger="postcal"):
        assert ordering.analyse(N).method == "superlu"
        assert ordering.analyse(N).method == "superlu"
    said = [r.getMessage() for r in caplog.records if "SuperLU" in r.getMessage()]
    assert len(said) == 1 and "cvxopt" in said[0] and ".[cholmod]" in said[0]
    f = sparse.factorize(N)
    assert f.method == "superlu" and f.info.library.startswith("SuperLU")
    with pytest.raises(ImportError, match="cvxopt"):
        ordering.analyse(N, "cholmod")
    monkeypatch.setenv(ordering.ENV, "banded")
    assert ordering.analyse(N).method == "banded"


@pytest.mark.parametrize("method", METHODS)
def test_info_names_library_ordering_and_method(method):
    f = sparse.factorize(strip_block(3, 4), method=method)
    info = f.info.to_dict()
    assert info["method"] == method and info["unknowns"] == 84
    assert {"banded": "LAPACK", "superlu": "SuperLU", "cholmod": "CHOLMOD"}[method] in info["library"]
    assert info["ordering"]
    if method != "cholmod":
        assert info["factor_entries"] >= 84


def singular(kind: str) -> tuple[sp.csc_matrix, np.ndarray]:
    """A strip system with one model (unknowns 7..13) made rank-deficient: ``cut``: its ties
    removed but for one rank-5 term (not enough to fix its 7 unknowns), or ``dependent``: one of
    its unknowns entering exactly as another."""
    N = strip_block(2, 4).toarray()
    if kind == "cut":
        N[7:14, :] = 0.0
        N[:, 7:14] = 0.0
        J = np.random.default_rng(3).normal(size=(5, 7))
        N[7:14, 7:14] = J.T @ J
        return sp.csc_matrix(N), np.arange(7, 14)
    R = np.linalg.cholesky(N).T  # N = R^T R
    R[:, 10] = R[:, 9]  # unknown 10 enters the observations exactly as 9 does
    return sp.csc_matrix(R.T @ R), np.array([9, 10])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("kind", ["cut", "dependent"])
def test_rank_check_names_the_undetermined_unknowns(method, kind):
    N, bad = singular(kind)
    try:
        f = sparse.factorize(N, method=method)
    except ordering.SingularError as exc:  # a pivot not positive at all
        # LAPACK always says which leading minor failed; the others name it when they can
        assert exc.unknowns.size > 0 or method != "banded"
        assert np.isin(exc.unknowns, bad).all()
        return
    # the deficient unknowns are named (after a near-zero pivot, elimination without pivoting
    # may spoil a later pivot too: it is named as well, as SuperLU did before)
    assert np.isin(bad, f.weak(1e-10)).any()
    assert f.weak(1e-10).size <= bad.size


def test_adjustment_reports_an_unconnected_model_through_the_rank_check():
    """adjustment._check_rank on a Factor: the local model number of the weak unknowns."""
    from postcal.adjustment.normals import _check_rank
    from postcal.errors import ComputationError

    N, _ = singular("cut")
    f = sparse.factorize(N, method="superlu")
    free = np.arange(7, 7 + N.shape[0])  # as with a free datum: model 0 held fixed
    with pytest.raises(ComputationError, match="model number"):
        _check_rank(f, N.diagonal(), free, tol=1e-10)
    _check_rank(sparse.factorize(strip_block(2, 4)), strip_block(2, 4).diagonal(), free[:56])


@CHOLMOD
def test_cholmod_names_the_unknown_where_it_is_not_positive_definite():
    """An indefinite system: CHOLMOD stops at the first pivot that is not positive and names that
    unknown (original numbering); adjustment turns it into the local model number."""
    from postcal.adjustment.normals import _eliminate_models  # noqa: F401 (the caller of the message)

    N = strip_block(2, 4).toarray()
    N[20, 20] = -abs(N[20, 20])  # unknown 20 (model 2) cannot be positive definite
    with pytest.raises(ordering.SingularError) as err:
        sparse.factorize(sp.csc_matrix(N), method="cholmod")
    assert err.value.unknowns.size == 1
    assert 0 <= err.value.unknowns[0] < N.shape[0]


def test_adjustment_names_the_model_of_a_breakdown(monkeypatch):
    """adjustment._eliminate_models: a factorisation that stops at an unknown names its local
    model number, whatever the method."""
    from postcal.adjustment import normals as adjustment
    from postcal.errors import ComputationError

    def broken(N, **_):
        raise ordering.SingularError("not positive definite", np.array([16]))

    monkeypatch.setattr(adjustment, "factorize", broken)

    class Obs:
        n_models, n_model_unknowns, datum, held_models = 4, 7, "free", None
        control_holds: tuple[object, ...] = ()

    N = strip_block(1, 4)[7:, 7:]
    with pytest.raises(ComputationError, match="not tied.*local model number 3"):
        adjustment._eliminate_models(Obs(), N, np.zeros((21, 0)), np.zeros((0, 0)), np.zeros(21),
                                     np.zeros(0), 0.0, 100, None, None, None, [])


def block_system(strips: int, per: int, nm: int, seed: int) -> sp.csc_matrix:
    """A random SPD system with the block structure of the reduced model system: ``nm``
    unknowns per model, each model coupled with its neighbours along and across the strips
    (a dense nm x nm block per pair), unknowns of very different scales."""
    rng = np.random.default_rng(seed)
    M = strips * per
    pairs = [(k, k + 1) for k in range(M) if (k + 1) % per] + [(k, k + per) for k in range(M - per)]
    rows, cols, vals = [], [], []
    for a, b in pairs + [(k, None) for k in range(M)]:  # the ties, and each model's own points
        idx = np.r_[nm * a:nm * a + nm] if b is None else np.r_[nm * a:nm * a + nm, nm * b:nm * b + nm]
        J = rng.normal(size=(nm - 1, idx.size))
        rows.append(np.repeat(idx, idx.size))
        cols.append(np.tile(idx, idx.size))
        vals.append((J.T @ J).ravel())
    n = nm * M
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    A = A + sp.diags(rng.uniform(0.1, 1.0, n))
    s = sp.diags(np.tile(10.0 ** rng.integers(-2, 3, nm), M))
    return sp.csc_matrix(s @ A @ s)


def dense_blocks(N: sp.spmatrix, starts: np.ndarray, size: int) -> np.ndarray:
    Z = np.linalg.inv(N.toarray())
    return np.stack([Z[s:s + size, s:s + size] for s in starts])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("nm", [7, 12])
def test_inverse_blocks_match_the_dense_inverse(method, nm):
    """Every model's diagonal block of N^-1 (and blocks across two models) against the dense
    inverse, on a block-shaped system with unknowns of scales 1e-2 ... 1e2."""
    N = block_system(3, 5, nm, seed=nm)
    f = sparse.factorize(N, method=method, groups=np.arange(N.shape[0]) // nm)
    starts = np.arange(0, N.shape[0], nm)
    got = f.inverse_blocks(starts, nm)
    want = dense_blocks(N, starts, nm)
    assert got.shape == (starts.size, nm, nm)
    d = np.sqrt(np.einsum("kii->ki", want))  # compared in units of the sd: correlations
    np.testing.assert_allclose(got / d[:, :, None] / d[:, None, :], want / d[:, :, None] / d[:, None, :],
                               atol=1e-9)
    odd = np.array([3, nm + 2, 4 * nm - 1])  # blocks that straddle two models
    np.testing.assert_allclose(f.inverse_blocks(odd, nm + 3), dense_blocks(N, odd, nm + 3),
                               rtol=1e-8, atol=1e-10 * np.abs(want).max())
    np.testing.assert_allclose(f.inverse_blocks(np.array([5]), 1)[0, 0, 0], np.linalg.inv(N.toarray())[5, 5],
                               rtol=1e-9)
    assert f.inverse_blocks(np.zeros(0, dtype=int), nm).shape == (0, nm, nm)
    with pytest.raises(ValueError, match="do not fit"):
        f.inverse_blocks(np.array([N.shape[0] - 2]), nm)
    # the factor still solves after its selected inverse
    b = np.linspace(1.0, 2.0, N.shape[0])
    np.testing.assert_allclose(f.solve(b), np.linalg.solve(N.toarray(), b), rtol=1e-8)


@given(strips=st.integers(1, 4), per=st.integers(1, 5), nm=st.sampled_from([1, 3, 7]),
       seed=st.integers(0, 2**16), method=st.sampled_from(["banded", "cholmod"]))
@settings(max_examples=25, deadline=None)
def test_takahashi_matches_the_dense_inverse_on_random_blocks(strips, per, nm, seed, method):
    if method == "cholmod" and not ordering.cholmod_available() and not REQUIRED:
        return
    ordering._orderings.clear()
    N = block_system(strips, per, nm, seed)
    f = sparse.factorize(N, method=method)
    starts = np.arange(0, N.shape[0], nm)
    sn = f._supernodes()
    inv = np.empty(f.n, dtype=np.int64)
    inv[sn.perm] = np.arange(f.n)
    got, ok = supernodes.takahashi(sn, inv[starts[:, None] + np.arange(nm)])
    assert ok.all()  # a model's unknowns are coupled: its block lies in the pattern of L
    want = dense_blocks(N, starts, nm)
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9 * np.abs(want).max())


def test_inverse_blocks_on_a_real_reduced_system():
    """The reduced model system of a small simulated block (12 unknowns per model, the first
    model's similarity held): Takahashi on CHOLMOD's and the banded factor against solves."""
    N, nm = real_reduced_system()
    first = N.shape[0] % nm
    starts = first + nm * np.arange((N.shape[0] - first) // nm)
    want = dense_blocks(N, starts, nm)
    for method in ["banded", "superlu"] + (["cholmod"] if ordering.cholmod_available() or REQUIRED else []):
        got = sparse.factorize(N, method=method).inverse_blocks(starts, nm)
        d = np.sqrt(np.einsum("kii->ki", want))
        np.testing.assert_allclose(got / d[:, :, None] / d[:, None, :],
                                   want / d[:, :, None] / d[:, None, :], atol=1e-7, err_msg=method)


def real_reduced_system() -> tuple[sp.csc_matrix, int]:
    """N_mm of the first block-wide reduction of a rigorous solve of a 3 x 4 photo-simulated
    block (as bench/bench_factor.py takes it: the adjustment's factorize intercepted), and its
    unknowns per model."""
    import warnings
    from dataclasses import replace

    import postcal
    import postcal.adjustment.normals as adj
    from postcal import simulation
    from postcal.io.block import block_from_table

    class Got(Exception):
        pass

    spec = simulation.SimSpec(seed=1)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=5))
    sim = simulation.simulate(spec)
    block = block_from_table(sim.block, "sim")
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    got: list[sp.csc_matrix] = []

    def capture(N, *args, **kwargs):
        if N.shape[0] >= 7 * (block.n_models - 1):  # block-wide (not one model's or strip's)
            got.append(sp.csc_matrix(N))
            raise Got
        return sparse.factorize(N, *args, **kwargs)

    saved = adj.factorize
    adj.factorize = capture
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            postcal.solve(block, cfg, method="rigorous", control=sim.control_points())
    except Got:
        pass
    finally:
        adj.factorize = saved
    assert got, "no block-wide reduction"
    N = got[0]
    nm = 12 if N.shape[0] >= 12 * (block.n_models - 1) else 7
    return N, nm
