"""postcal.sparse: solves against scipy's spsolve and dense solves, pivots, the rank check,
the reuse of the ordering, and the switch between banded and SuperLU."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from postcal import sparse

METHODS = ["banded", "superlu"]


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
    sparse._orderings.clear()


def test_edge_rooted_order_narrows_the_band(monkeypatch):
    """On a block longer across the strips than along them, Cuthill-McKee rooted at the far
    edge gives a narrower band than RCM; analyse() keeps the narrower, and the solve is that
    of the matrix."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    N = strip_block(30, 6, overlap=True)
    edge = sparse._edge_rooted_cm(N)
    assert edge is not None
    np.testing.assert_array_equal(np.sort(edge), np.arange(N.shape[0]))
    rcm = np.asarray(reverse_cuthill_mckee(N, symmetric_mode=True))
    assert sparse._bandwidth(N, edge) < sparse._bandwidth(N, rcm)
    monkeypatch.setattr(sparse, "EDGE_CM_BAND", 0)
    o = sparse.analyse(N, "banded")
    assert o.bandwidth == min(sparse._bandwidth(N, edge), sparse._bandwidth(N, rcm))
    b = np.random.default_rng(3).normal(size=N.shape[0])
    np.testing.assert_allclose(sparse.factorize(N, o).solve(b), np.linalg.solve(N.toarray(), b),
                               rtol=1e-8)
    # two independent strips: not connected, RCM is kept
    assert sparse._edge_rooted_cm(sp.block_diag([strip_block(1, 4), strip_block(1, 4)]).tocsc()) is None


def test_grouped_order_keeps_groups_together_and_the_band():
    """Ordered on the graph of the models (groups of 7 unknowns): each model's unknowns stay
    together and in order, the band is no wider than ordering the unknowns one by one, and the
    factorisation solves the same system."""
    N = strip_block(12, 6, overlap=True)
    groups = np.arange(N.shape[0]) // 7
    o = sparse.analyse(N, "banded", groups=groups)
    assert (np.diff(groups[o.perm])[np.diff(groups[o.perm]) != 0] != 0).all()
    blocks = o.perm.reshape(-1, 7)
    np.testing.assert_array_equal(blocks - blocks[:, :1], np.tile(np.arange(7), (blocks.shape[0], 1)))
    assert o.bandwidth <= sparse.analyse(N, "banded").bandwidth
    b = np.random.default_rng(4).normal(size=N.shape[0])
    np.testing.assert_allclose(sparse.factorize(N, groups=groups).solve(b),
                               np.linalg.solve(N.toarray(), b), rtol=1e-8)
    with pytest.raises(ValueError):
        sparse.analyse(N, groups=groups[:-1])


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
    o = sparse.analyse(N, method)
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
    o = sparse.analyse(scrambled, "banded")
    assert o.bandwidth < 0.3 * N.shape[0]
    b = np.arange(N.shape[0], dtype=float)
    np.testing.assert_allclose(sparse.factorize(scrambled, o).solve(b),
                               spla.spsolve(scrambled, b), rtol=1e-8)


def test_auto_takes_superlu_when_the_band_is_too_wide(monkeypatch):
    N = strip_block(6, 6)
    assert sparse.analyse(N).method == "banded"
    monkeypatch.setattr(sparse, "BAND_BYTES", 8)
    assert sparse.analyse(N).method == "superlu"
    monkeypatch.setenv(sparse.ENV, "banded")
    assert sparse.analyse(N).method == "banded"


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
    except sparse.SingularError as exc:  # a pivot not positive at all
        assert exc.unknowns.size == 0 or np.isin(exc.unknowns, bad).all()
        return
    # the deficient unknowns are named (after a near-zero pivot, elimination without pivoting
    # may spoil a later pivot too: it is named as well, as SuperLU did before)
    assert np.isin(bad, f.weak(1e-10)).any()
    assert f.weak(1e-10).size <= bad.size


def test_adjustment_reports_an_unconnected_model_through_the_rank_check():
    """adjustment._check_rank on a Factor: the local model number of the weak unknowns."""
    from postcal.adjustment import _check_rank
    from postcal.errors import ComputationError

    N, _ = singular("cut")
    f = sparse.factorize(N, method="superlu")
    free = np.arange(7, 7 + N.shape[0])  # as with a free datum: model 0 held fixed
    with pytest.raises(ComputationError, match="model number"):
        _check_rank(f, N.diagonal(), free, tol=1e-10)
    _check_rank(sparse.factorize(strip_block(2, 4)), strip_block(2, 4).diagonal(), free[:56])


def test_cholmod_if_installed():
    pytest.importorskip("cholespy")
    N = strip_block(3, 5)
    b = np.ones(N.shape[0])
    f = sparse.factorize(N, method="cholmod")
    np.testing.assert_allclose(f.solve(b), np.linalg.solve(N.toarray(), b), rtol=1e-8)
    assert f.pivots() is None and f.weak().size == 0


@pytest.mark.parametrize("method", METHODS)
def test_result_does_not_depend_on_what_was_factorised_before(method):
    """Bitwise the same solution fresh and after other matrices of the same size (a batch worker
    solves block after block: its reports must not depend on the order)."""
    N = strip_block(4, 5, seed=1)
    other = strip_block(5, 4, seed=2)  # same size, other pattern
    b = np.linspace(-1.0, 1.0, N.shape[0])
    fresh = sparse.factorize(N, method=method).solve(b)
    again = sparse.factorize(N, method=method).solve(b)  # cached ordering
    sparse._orderings.clear()
    sparse.factorize(other, method=method)
    M = N.tolil()
    M[0, 7] = M[7, 0] = 0.0  # a near pattern seen before
    M = sp.csc_matrix(M)
    M.eliminate_zeros()
    sparse.factorize(M, method=method)
    after = sparse.factorize(N, method=method).solve(b)
    np.testing.assert_array_equal(fresh, again)
    np.testing.assert_array_equal(fresh, after)
