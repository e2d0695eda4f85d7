"""The printed tables of the a priori accuracy paper (tests/reference.py, DM_*) against postcal,
on the point schemes of samples/photo; and the resection leakage against its closed form.

A printed entry is reproduced when postcal is within AGREE of it: half a unit of the printed
second decimal plus 0.0015 for the paper's own rounding (it prints -0.1254 as -0.12 and 0.8363
as 0.83).  A 0.02 change of any reproduced entry is caught (test_a_change_of_0_02_is_caught).
D_v is printed to one decimal and is compared rounded to it.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from postcal.io.control import read_points
from postcal.stats import accuracy

from .. import reference as ref

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "photo"
AGREE = 0.0065
FOURTH = [accuracy.parse_term(t) for t in ref.DM_FOURTH]
RESECTION_TERMS = [accuracy.parse_term(t) for t in ref.DM_RESECTION_TERMS]


def agrees(ours: float, printed: float) -> bool:
    return abs(ours - printed) <= AGREE


def agrees_to_one_decimal(ours: float, printed: float) -> bool:
    return round(ours, 1) == printed


def border(k: int, half: float = 1.0) -> set[tuple[float, float]]:
    """The points on the border of a k x k grid over [-half, half]^2."""
    v = np.linspace(-half, half, k)
    return {(a, b) for a in v for b in v if max(abs(a), abs(b)) > half - 1e-9}


def sample(name: str) -> tuple[np.ndarray, np.ndarray]:
    pts = read_points(SAMPLES / name)
    return pts["x"].to_numpy(), pts["y"].to_numpy()


SCHEMES = {1: "scheme1.csv", 2: "scheme2.csv", 3: "scheme3.csv"}


def test_the_sample_schemes_are_the_identified_ones():
    """scheme 1: the 16 border points of a 5 x 5 grid; 2: the 24 of a 7 x 7 grid; 3: scheme 2
    and the 16 border points of a 5 x 5 grid at 2/3 of the half-width; grid24: the 5 x 5 grid
    without its centre (the layout the printed resection tables fit); all at c = 90 mm."""
    expected = {1: border(5), 2: border(7), 3: border(7) | border(5, 2 / 3),
                "grid24": border(5) | border(3, 0.5)}
    for key, want in expected.items():
        x, y = sample(SCHEMES.get(key, f"{key}.csv"))
        got = {(round(a / 90, 9), round(b / 90, 9)) for a, b in zip(x, y)}
        assert got == {(round(a, 9), round(b, 9)) for a, b in want} and x.size == len(want), key
    assert [len(expected[k]) for k in (1, 2, 3, "grid24")] == [16, 24, 40, 24]


Pair = tuple[tuple[str, str, str], float, float, Callable[[float, float], bool]]


def _matrix_pairs(table: str, rows: tuple[str, ...], cols: tuple[str, ...], ours: np.ndarray,
                  printed: list[list[float]]) -> Iterator[Pair]:
    assert ours.shape == (len(rows), len(cols)) == np.shape(printed)
    for (i, r), (j, c) in itertools.product(enumerate(rows), enumerate(cols)):
        yield (table, r, c), float(ours[i, j]), printed[i][j], agrees


def _resection_leakage(name: str, f: float) -> accuracy.ResectionLeakage:
    x, y = sample(name)
    return accuracy.resection_leakage(x, y, f, 1520.0, RESECTION_TERMS)


def paper_pairs() -> list[Pair]:
    """(where, postcal, printed, comparison) for every printed number of the tables."""
    out: list[Pair] = []
    for k, name in SCHEMES.items():
        x, y = sample(name)
        p = accuracy.predict_polynomial(x, y, 3, FOURTH)
        assert tuple(p.terms) == ref.DM_TERMS
        out += _matrix_pairs(f"Q_xi {k}", ref.DM_TERMS, ref.DM_TERMS, p.Q, ref.DM_Q_XI[k])
        out.append(((f"D_v {k}", "", ""), p.Dv, ref.DM_DV[k], agrees_to_one_decimal))
        if k in ref.DM_G_U_XI:
            out += _matrix_pairs(f"G_u_xi {k}", ref.DM_TERMS, ref.DM_FOURTH, p.G, ref.DM_G_U_XI[k])
            out += _matrix_pairs(f"G_u_xi {k} sum", ("sum",), ref.DM_FOURTH, p.G.sum(axis=0)[None],
                                 [ref.DM_G_U_XI_SUM[k]])
    # the resection tables: every entry on the layout and camera they fit (c = f) ...
    lk = _resection_leakage("grid24.csv", 90.0)
    names, terms = accuracy.EO_NAMES, ref.DM_RESECTION_TERMS
    out += _matrix_pairs("G_xi_x", names, terms, lk.G_x, ref.DM_G_XI_X)
    out += _matrix_pairs("G_xi_y", names, terms, lk.G_y, ref.DM_G_XI_Y)
    out += _matrix_pairs("G_xi_y sum", ("sum",), terms, lk.G_y.sum(axis=0)[None], [ref.DM_G_XI_Y_SUM])
    # ... and on scheme 2 with f = 152 mm (the Done-when run) those that do not depend on the
    # layout or the camera: the zeros, the shift, the halves of scale and shear
    lk2 = _resection_leakage("scheme2.csv", 152.0)
    for axis, G, P in (("x", lk2.G_x, ref.DM_G_XI_X), ("y", lk2.G_y, ref.DM_G_XI_Y)):
        for (i, r), (j, c) in itertools.product(enumerate(names), enumerate(terms)):
            if P[i][j] == 0 or abs(P[i][j]) in (0.5, 1.0):
                out.append(((f"G_xi_{axis} scheme 2 f 152", r, c), float(G[i, j]), P[i][j], agrees))
    return out


def _differs(where: tuple[str, str, str]) -> float | None:
    table = where[0].replace(" scheme 2 f 152", "")
    return ref.DM_DIFFERS.get((table, where[1], where[2]))


def test_every_printed_number_postcal_reproduces():
    pairs = paper_pairs()
    bad = [f"{w}: postcal {o:.4f}, printed {p}" for w, o, p, ok in pairs
           if _differs(w) is None and not ok(o, p)]
    assert not bad, "\n".join(bad)
    # how many of each table are pinned (the rest are in DM_DIFFERS): no entry drops silently
    pinned = Counter(w[0] for w, *_ in pairs if _differs(w) is None)
    assert pinned == {"Q_xi 1": 100, "Q_xi 2": 100, "Q_xi 3": 100, "D_v 1": 1, "D_v 2": 1,
                      "D_v 3": 1, "G_u_xi 2": 45, "G_u_xi 2 sum": 4, "G_u_xi 3": 46,
                      "G_u_xi 3 sum": 3, "G_xi_x": 57, "G_xi_y": 60, "G_xi_y sum": 9,
                      # 47 zeros and the 1, 0.5, -0.5 of each table, less kappa-y of G_xi_x
                      "G_xi_x scheme 2 f 152": 49, "G_xi_y scheme 2 f 152": 50}


def test_the_entries_listed_as_differing_differ_and_have_postcal_s_value():
    listed = [(w, o, p) for w, o, p, _ in paper_pairs() if _differs(w) is not None]
    for w, o, p in listed:
        assert o == pytest.approx(_differs(w), abs=5e-5), w
        assert not agrees(o, p), f"{w} now agrees with the print: move it out of DM_DIFFERS"
    assert {w[0].replace(" scheme 2 f 152", "") + w[1] + w[2] for w, *_ in listed} \
        == {"".join(k) for k in ref.DM_DIFFERS}


def test_a_change_of_0_02_is_caught():
    """Each reproduced printed number, moved by +-0.02, no longer agrees with postcal."""
    for w, o, p, ok in paper_pairs():
        if _differs(w) is None:
            assert not ok(o, p + 0.02) and not ok(o, p - 0.02), w


def test_resection_zeros_are_the_paper_s_zeros_for_any_camera():
    """The pattern of zeros follows from the parity of the terms on a layout symmetric about
    both axes; it holds for every f and H."""
    for name, f, H in (("scheme2.csv", 152.0, 1520.0), ("scheme1.csv", 88.0, 600.0),
                       ("scheme3.csv", 210.0, 3000.0), ("grid24.csv", 90.0, 1520.0)):
        x, y = sample(name)
        lk = accuracy.resection_leakage(x, y, f, H, RESECTION_TERMS)
        assert ((lk.G_x != 0) == (np.array(ref.DM_G_XI_X) != 0)).all(), name
        assert ((lk.G_y != 0) == (np.array(ref.DM_G_XI_Y) != 0)).all(), name
        assert np.abs(lk.G_x[lk.G_x != 0]).min() > 0.01  # not zeros by rounding


def test_resection_leakage_by_the_closed_form_of_14_15():
    """G_xi from the normal equations of (14)-(15) written out: with F = f^2/c^2 and a the
    error term at the points, (Xs, phi) = [[r, -t], [-t, n]] (sum a, sum (F + xi^2) a) / D for
    errors in x, (Ys, omega) = (-t', n) sum(xi eta a) / D' (t', r', D' with xi and eta
    exchanged), Zs = sum(xi a) / sum(xi^2 + eta^2), kappa = sum(eta a) / sum(xi^2 + eta^2)."""
    f = 152.0
    x, y = sample("scheme2.csv")
    c = 90.0
    xi, eta = x / c, y / c
    F, n = f * f / c / c, xi.size
    r = F * F * n + 2 * F * (xi ** 2).sum() + (xi ** 4).sum() + (xi ** 2 * eta ** 2).sum()
    t = F * n + (xi ** 2).sum()
    D = n * r - t * t  # xi and eta play the same part on this layout: r' = r, t' = t, D' = D
    G = np.zeros((6, len(RESECTION_TERMS)))
    for h, (k, l) in enumerate(RESECTION_TERMS):
        a = xi ** k * eta ** l
        b1, b2 = a.sum(), ((F + xi ** 2) * a).sum()
        G[0, h], G[3, h] = (r * b1 - t * b2) / D, (-t * b1 + n * b2) / D
        G[1, h], G[4, h] = -t * (xi * eta * a).sum() / D, n * (xi * eta * a).sum() / D
        s2 = (xi ** 2 + eta ** 2).sum()
        G[2, h], G[5, h] = (xi * a).sum() / s2, (eta * a).sum() / s2
    lk = accuracy.resection_leakage(x, y, f, 1520.0, RESECTION_TERMS)
    np.testing.assert_allclose(lk.G_x, G, atol=1e-12)
    # the shift takes a constant error whole, Zs half of a scale, kappa half of a shear
    assert (G[0, 0], G[2, 1], G[5, 2]) == pytest.approx((1.0, 0.5, 0.5), abs=1e-12)


def test_resection_q_xi_is_the_closed_form_14():
    """Q_xi (14): r/D, -t/D, n/D in the (Xs, phi) block and 1/sum(xi^2 + eta^2) for Zs and
    kappa, for f = 152 mm and for the paper's c = f."""
    for f in (152.0, 90.0):
        x, y = sample("scheme2.csv")
        xi, eta = x / 90.0, y / 90.0
        F, n = f * f / 8100.0, xi.size
        r = F * F * n + 2 * F * (xi ** 2).sum() + (xi ** 4).sum() + (xi ** 2 * eta ** 2).sum()
        t = F * n + (xi ** 2).sum()
        D = n * r - t * t
        s2 = (xi ** 2 + eta ** 2).sum()
        Q = accuracy.cofactor(accuracy.resection_design(x, y, f, 1520.0))
        Qx = accuracy.normalised_resection_cofactor(Q, f, 1520.0, 90.0)
        want = np.zeros((6, 6))
        for p, q in ((0, 3), (1, 4)):
            want[p, p], want[q, q], want[p, q] = r / D, n / D, -t / D
            want[q, p] = want[p, q]
        want[2, 2] = want[5, 5] = 1 / s2
        np.testing.assert_allclose(Qx, want, rtol=1e-10, atol=1e-14)


def test_resection_at_a_point_is_the_least_squares_fit_there():
    """(26) for the resection: the displacement the elements absorb at a point, summed over the
    elements, is the least-squares fit of the error evaluated there (numpy.linalg.lstsq of the
    unscaled design); at x = y = c the shift, Zs and kappa take 1, 1/2, 1/2 of their terms."""
    f, H = 152.0, 1520.0
    x, y = sample("scheme2.csv")
    lk = accuracy.resection_leakage(x, y, f, H, RESECTION_TERMS)
    A = accuracy.resection_design(x, y, f, H)
    for xi, eta in ((1.0, 1.0), (0.3, -0.7), (-1.0, 0.0)):
        row = accuracy.resection_design(np.array([xi * 90]), np.array([eta * 90]), f, H)
        shares = lk.at(xi, eta)
        for axis, off in (("x", 0), ("y", x.size)):
            for h, (k, l) in enumerate(RESECTION_TERMS):
                err = np.zeros(2 * x.size)
                err[off:off + x.size] = (x / 90) ** k * (y / 90) ** l
                du = np.linalg.lstsq(A, err, rcond=None)[0]
                fit = row @ du  # (dx, dy) fitted at the point, in units of d_h
                got = [shares[axis][coord][:, h].sum() for coord in ("dx", "dy")]
                np.testing.assert_allclose(got, fit, atol=1e-12)
    corner = lk.at(1.0, 1.0)
    for axis, shift, scale, shear in (("x", 0, "x", "y"), ("y", 1, "y", "x")):
        d = corner[axis][f"d{axis}"]
        j = {t: i for i, t in enumerate(ref.DM_RESECTION_TERMS)}
        assert d[shift, j["1"]] == pytest.approx(1.0)
        assert (d[2, j[scale]], d[5, j[shear]]) == pytest.approx((0.5, 0.5))


def test_polynomial_k_v_and_the_dispersion_at_a_point():
    """K_V (11) is the hat matrix A pinv(A) (numpy), its trace the number of terms, its value at
    the corner point D_v (12); (26) at a point sums to the lstsq fit of each unmodelled term."""
    x, y = sample("scheme2.csv")
    p = accuracy.predict_polynomial(x, y, 3, FOURTH, at=[(1.0, 1.0, True), (45.0, -30.0, False)])
    A = accuracy.polynomial_design(x / 90, y / 90, accuracy.polynomial_terms(3))
    np.testing.assert_allclose(p.K_V, A @ np.linalg.pinv(A), atol=1e-12)
    assert np.trace(p.K_V) == pytest.approx(10)
    corner = int(np.flatnonzero((x == 90) & (y == 90))[0])
    assert p.K_V[corner, corner] == pytest.approx(p.Dv) == pytest.approx(p.at[0].D)
    at = p.at[1]
    assert (at.xi, at.eta) == (0.5, -1 / 3)
    a = accuracy.polynomial_design(np.array([0.5]), np.array([-1 / 3]), accuracy.polynomial_terms(3))[0]
    for h, (k, l) in enumerate(FOURTH):
        coef = np.linalg.lstsq(A, (x / 90) ** k * (y / 90) ** l, rcond=None)[0]
        assert at.absorbed[h] == pytest.approx(a @ coef, abs=1e-12)
        assert at.residual[h] == pytest.approx(0.5 ** k * (-1 / 3) ** l - a @ coef, abs=1e-12)
    np.testing.assert_allclose(p.at[0].G, p.G, atol=1e-15)  # at the corner (26) is G_u_xi
