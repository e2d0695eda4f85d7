"""postcal.linalg.subblocks: the sub-block factor (interiors by CHOLMOD, the interface of
separators last) against dense references: solves, B^T N^-1 B, the pivots of L D L^T in its
elimination order, the diagonal blocks of N^-1, singular systems, and the choice by "auto".

The matrices have the pattern of a reduced model system (test_sparse.strip_block); the plan is
cut into small sub-blocks so that there are several separators."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from postcal.linalg import ordering, sparse, subblocks

from .test_sparse import CHOLMOD, ldl_pivots, strip_block

pytestmark = CHOLMOD


@pytest.fixture(autouse=True)
def _fresh_cache():
    ordering._orderings.clear()


def _factor(N, unknowns=7 * 40, groups=None):
    n = N.shape[0]
    groups = np.arange(n) // 7 if groups is None else groups
    o = ordering.subblock_plan(N, groups, unknowns=unknowns)
    return o, sparse.factorize(N, ordering=o)


@pytest.mark.parametrize("shape", [(10, 20), (24, 8)])
def test_solve_quadratic_pivots_against_dense(shape):
    """Many short strips and few long ones: the solves agree with a dense solve to 1e-10
    relative, B^T N^-1 B too, and the pivots are those of the dense L D L^T in the factor's
    order (interiors, then separators)."""
    N = strip_block(*shape, overlap=True)
    o, f = _factor(N)
    plan = o.template
    assert isinstance(f, subblocks.SubblockFactor) and f.info.method == "subblocks"
    assert len(plan.interiors) >= 3 and plan.seps.size == len(plan.interiors)
    assert np.array_equal(np.sort(o.perm), np.arange(N.shape[0]))
    Nd = N.toarray()
    B = np.random.default_rng(1).normal(size=(N.shape[0], 4))
    X0 = np.linalg.solve(Nd, B)
    X = f.solve(B)
    assert np.abs(X - X0).max() <= 1e-10 * np.abs(X0).max()
    x = f.solve(B[:, 1])
    assert x.shape == (N.shape[0],)
    assert np.abs(x - X0[:, 1]).max() <= 1e-10 * np.abs(X0[:, 1]).max()
    Q = f.quadratic(B)
    np.testing.assert_allclose(Q, B.T @ X0, rtol=1e-10, atol=1e-10 * np.abs(Q).max())
    np.testing.assert_allclose(f.pivots(), ldl_pivots(Nd, o.perm), rtol=1e-9)
    assert f.weak().size == 0


def test_inverse_blocks_against_the_dense_inverse():
    """Every model's block of N^-1 (interior models from Takahashi started at the interface's
    inverse, interface models from the interface) and blocks straddling two models (by
    solves) equal the dense inverse's to 1e-10 in sd units."""
    N = strip_block(10, 20, overlap=True)
    _, f = _factor(N)
    Ninv = np.linalg.inv(N.toarray())
    for starts in (np.arange(0, N.shape[0], 7), np.arange(3, N.shape[0] - 7, 70)):
        Z = f.inverse_blocks(starts, 7)
        ref = np.stack([Ninv[s:s + 7, s:s + 7] for s in starts])
        d = np.sqrt(np.einsum("kii->ki", ref))
        assert np.abs((Z - ref) / d[:, :, None] / d[:, None, :]).max() < 1e-10
    assert f.inverse_blocks(np.zeros(0, dtype=int), 7).shape == (0, 7, 7)
    with pytest.raises(ValueError):
        f.inverse_blocks(np.array([N.shape[0] - 3]), 7)


def test_one_subblock_is_a_plain_factor():
    """A plan of one sub-block (no interface) is CHOLMOD's factor of the whole."""
    N = strip_block(4, 10, overlap=True)
    o, f = _factor(N, unknowns=10**6)
    assert len(o.template.interiors) == 1 and o.template.interface.size == 0
    B = np.random.default_rng(2).normal(size=N.shape[0])
    np.testing.assert_allclose(N @ f.solve(B), B, rtol=0, atol=1e-9 * np.abs(B).max())


def _singular(N, u):
    """N with unknown u a copy of unknown u + 1 (same model): exactly singular."""
    N = N.tolil()
    N[u, :] = N[u + 1, :]
    N[:, u] = N[:, u + 1]
    return N.tocsc()


@pytest.mark.parametrize("where", ["interior", "interface"])
def test_singular_unknown_is_reported(where):
    """An unknown that repeats another of its model: factorize() raises SingularError at one
    of the two, or the rank check (weak) reports it, in an interior or in the interface."""
    N = strip_block(10, 20, overlap=True)
    groups = np.arange(N.shape[0]) // 7
    o = ordering.subblock_plan(N, groups, unknowns=7 * 40)
    pool = o.template.interiors[1] if where == "interior" else o.template.interface
    u = int(pool[len(pool) // 2]) // 7 * 7  # the first unknown of a model there
    N = _singular(N, u)
    try:
        f = sparse.factorize(N, ordering=ordering.subblock_plan(N, groups, unknowns=7 * 40))
    except sparse.SingularError as exc:
        assert {u, u + 1} & set(exc.unknowns.tolist())
    else:
        assert {u, u + 1} & set(f.weak(1e-10).tolist())


def test_not_positive_definite_raises():
    N = strip_block(10, 20, overlap=True).tolil()
    groups = np.arange(N.shape[0]) // 7
    o = ordering.subblock_plan(N.tocsc(), groups, unknowns=7 * 40)
    u = int(o.template.interface[3])
    N[u, u] = -1.0
    with pytest.raises(sparse.SingularError) as exc:
        sparse.factorize(N.tocsc(), ordering=ordering.subblock_plan(N.tocsc(), groups,
                                                                     unknowns=7 * 40))
    assert exc.value.unknowns.size == 1


def test_auto_chooses_subblocks_above_the_size(monkeypatch):
    """"auto" takes sub-blocks for a wide system above SUBBLOCKS_ABOVE unknowns (with the
    groups of the unknowns), CHOLMOD below."""
    N = strip_block(10, 20, overlap=True)
    groups = np.arange(N.shape[0]) // 7
    monkeypatch.setattr(ordering, "BAND_WORK", 0)  # wide: not banded
    assert sparse.factorize(N, groups=groups).info.method == "cholmod"
    monkeypatch.setattr(ordering, "SUBBLOCKS_ABOVE", N.shape[0] - 1)
    ordering._orderings.clear()
    f = sparse.factorize(N, groups=groups)
    assert f.info.method == "subblocks" and "sub-blocks" in f.info.ordering


def test_factors_not_held_are_made_again(monkeypatch):
    """Above the memory budget the interiors' factors are not held: solves, B^T N^-1 B and the
    blocks of N^-1 are the same as with every factor held."""
    N = strip_block(10, 20, overlap=True)
    o, f = _factor(N)
    monkeypatch.setattr(subblocks, "KEEP_BYTES", f.pieces[0].panels.nbytes + 1)
    g = subblocks.factorize_subblocks(N, o, N.diagonal(), keep=subblocks.KEEP_BYTES)
    assert g.held == 1 and len(g.pieces) > 2 and g.nbytes < f.nbytes
    B = np.random.default_rng(3).normal(size=(N.shape[0], 2))
    np.testing.assert_allclose(g.solve(B), f.solve(B), rtol=0, atol=1e-12 * np.abs(f.solve(B)).max())
    np.testing.assert_allclose(g.quadratic(B), f.quadratic(B), rtol=1e-12)
    starts = np.arange(0, N.shape[0], 7)
    np.testing.assert_allclose(g.inverse_blocks(starts, 7), f.inverse_blocks(starts, 7), rtol=1e-10,
                               atol=1e-14)


def test_inverse_sets_of_coupled_models():
    """Blocks of N^-1 on the unknowns of two coupled models (as the control test asks for the
    models that see a point): in an interior, across an interior and its separator, across two
    separators, and two models far apart (by solves), against the dense inverse."""
    N = strip_block(10, 20, overlap=True)
    o, f = _factor(N)
    plan = o.template
    M = N.shape[0] // 7
    C = (N[::7][:, ::7] != 0).tocoo()
    pairs = np.array([(a, b) for a, b in zip(C.row, C.col) if a < b])
    in_sep = np.zeros(M, dtype=bool)
    in_sep[plan.interface // 7] = True
    kinds = [pairs[~in_sep[pairs[:, 0]] & ~in_sep[pairs[:, 1]]][:8],
             pairs[in_sep[pairs[:, 0]] != in_sep[pairs[:, 1]]][:8],
             pairs[in_sep[pairs[:, 0]] & in_sep[pairs[:, 1]]][:8],
             np.array([[0, M - 1]])]
    assert all(len(k) for k in kinds)
    Ninv = np.linalg.inv(N.toarray())
    by_solves = []
    solves = f._inverse_by_solves
    f._inverse_by_solves = lambda U: by_solves.append(len(U)) or solves(U)
    for chosen in kinds:
        U = (7 * chosen[:, :, None] + np.arange(7)).reshape(len(chosen), 14)
        Z = f.inverse_sets(U)
        ref = Ninv[U[:, :, None], U[:, None, :]]
        d = np.sqrt(np.einsum("kii->ki", ref))
        assert np.abs((Z - ref) / d[:, :, None] / d[:, None, :]).max() < 1e-10
    assert by_solves == [1]  # only the far pair: the others from the recurrences


def test_no_columns():
    N = strip_block(10, 20, overlap=True)
    _, f = _factor(N)
    assert f.solve(np.zeros((N.shape[0], 0))).shape == (N.shape[0], 0)
    assert f.quadratic(np.zeros((N.shape[0], 0))).shape == (0, 0)


def test_separate_strips_leave_empty_separators():
    """Strips not tied to one another (the strips adjusted together as one block-diagonal
    system): runs that end between two strips have no separator; the solves and the blocks of
    N^-1 are still those of the dense matrix."""
    blocks = [strip_block(1, 30, seed=s) for s in range(6)]
    N = sp.block_diag(blocks).tocsc()
    o, f = _factor(N, unknowns=7 * 30)
    assert (np.diff(o.template.seps) == 0).any()
    B = np.random.default_rng(4).normal(size=(N.shape[0], 2))
    X0 = np.linalg.solve(N.toarray(), B)
    assert np.abs(f.solve(B) - X0).max() <= 1e-10 * np.abs(X0).max()
    starts = np.arange(0, N.shape[0], 7)
    ref = np.linalg.inv(N.toarray())
    Z = f.inverse_blocks(starts, 7)
    R = np.stack([ref[s:s + 7, s:s + 7] for s in starts])
    d = np.sqrt(np.einsum("kii->ki", R))
    assert np.abs((Z - R) / d[:, :, None] / d[:, None, :]).max() < 1e-10
