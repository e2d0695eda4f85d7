"""The linear model against the exact nonlinear forward model, Fig. 4 and the closed forms (12)."""

from __future__ import annotations

import numpy as np
import pytest

from postcal.core.design import ground_jacobian, model_jacobian, pair_design, tie_pairs
from postcal.core.geometry import build_geometry
from postcal.core.parameters import base_names, p_basis, row_positions
from postcal.core.rotations import rotate
from postcal.simulation import BlockSpec, deform_model

from ..conftest import block_of, config_for

F, B, H = 152.0, 920.0, 1520.0


@pytest.mark.parametrize("y_convention", ["left", "mean"])
@pytest.mark.parametrize("rows", [3, 5])
def test_jacobian_matches_finite_differences(y_convention, rows):
    rng = np.random.default_rng(7)
    n = 200
    q = np.column_stack([rng.uniform(-400, 1300, n), rng.uniform(-1100, 1100, n),
                         -H + rng.normal(0, 100, n)])
    y_nodes, x_node = row_positions(rows, 90.0), 92.0
    X, Y, Z = q.T
    J = model_jacobian(X / Z, Y / Z, (X - B) / Z, Y / Z, Z, np.full(n, B), F, x_node, y_nodes,
                       y_convention)
    for k, name in enumerate(base_names(rows)):
        step = 1e-6 if k < 5 else 1e-2
        plus = deform_model(q, B, F, {name: step}, x_node, y_nodes, y_convention)
        minus = deform_model(q, B, F, {name: -step}, x_node, y_nodes, y_convention)
        fd = (plus - minus) / (2 * step)
        scale = np.abs(fd).max()
        assert scale > 0
        np.testing.assert_allclose(J[:, :, k], fd, rtol=0, atol=1e-6 * scale, err_msg=name)


def test_rotation_convention_is_paper_eq3():
    """Small rotations change the tangents as in the paper's eq. (3)."""
    m, n = 0.3, -0.2
    for vec, dm, dn in [((0, -1e-7, 0), -(1 + m * m), -m * n),  # phi
                        ((1e-7, 0, 0), -m * n, -(1 + n * n)),  # omega
                        ((0, 0, -1e-7), n, -m)]:  # kappa
        r = rotate(np.array([[m, n, 1.0]]) * -F, np.array(vec))[0]
        assert r[0] / r[2] - m == pytest.approx(dm * 1e-7, rel=1e-5)
        assert r[1] / r[2] - n == pytest.approx(dn * 1e-7, rel=1e-5)


def test_p_basis_interpolates_node_values():
    y_nodes = row_positions(3, 90.0)
    x = np.array([-92.0, 0.0, 92.0, -92.0, 92.0])
    y = np.array([90.0, 90.0, 90.0, 0.0, -90.0])
    # pd1 = 3, ps1 = 1 (pa1 = 4, pb1 = 2); pd2 = -1, ps2 = 2 (pa2 = 1, pb2 = -3); row 3 zero
    coef = np.array([4.0, 1.0, 0.0, 2.0, -3.0, 0.0])
    p = p_basis(x, y, 92.0, y_nodes) @ coef
    np.testing.assert_allclose(p, [1.0, 0.0, 3.0, 2.0, 0.0], atol=1e-12)


def _flat_triplet_design():
    """Design rows of the tie triplet at the nadir of photo 5 of a flat strip (no errors)."""
    spec = BlockSpec(strips=1, photos=10)
    block, _, _ = block_of(spec)
    cfg = config_for(spec)
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    pairs = tie_pairs(block)
    J = ground_jacobian(geom, block, "left")
    A, D = pair_design(J, np.arange(J.shape[0]), pairs, block.xyz)
    pts = block.point_ids[block.row_point[pairs.row_a]]
    rows = {name: A[list(pts).index(f"T004_{off:+03d}")] for name, off in
            (("1", 1), ("2", 0), ("3", -1))}
    return rows, cfg


def test_fig4_orientation_columns_flat_block():
    """Fig. 4 of the paper, with h = -H, m = b/H, n = Y/H, t = h^2/b (model.md section 2)."""
    rows, _ = _flat_triplet_design()
    h, m, n, t = -H, B / H, 900.0 / H, H * H / B
    fig4 = {  # (discrepancy, row): phi1, kappa1, phi2, omega2, kappa2
        ("X", "1"): (-h * m * m - t * m * (1 + m * m), -t * m * n, t * m, 0, t * m * n),
        ("X", "2"): (-h * m * m - t * m * (1 + m * m), 0, t * m, 0, 0),
        ("X", "3"): (-h * m * m - t * m * (1 + m * m), t * m * n, t * m, 0, -t * m * n),
        ("Y", "2"): (0, h * m, 0, 0, 0),
        ("Z", "1"): (t * m * m, 0, t * m * m, -t * n * m, 0),
        ("Z", "2"): (t * m * m, 0, t * m * m, 0, 0),
        ("Z", "3"): (t * m * m, 0, t * m * m, t * m * n, 0),
    }
    comp = {"X": 0, "Y": 1, "Z": 2}
    for (c, r), expected in fig4.items():
        np.testing.assert_allclose(rows[r][comp[c], :5], expected, rtol=1e-9, atol=1e-6,
                                   err_msg=f"D{c}{r}")
    # DX1, phi1 = -H for a flat block (model.md)
    assert rows["1"][0, 0] == pytest.approx(-H)
    # DY1, DY3: kappa1 = hm, phi2 = -/+ t n m^2, omega2 = t m n^2, kappa2 = 0
    for r, sign in (("1", -1), ("3", 1)):
        np.testing.assert_allclose(rows[r][1, 1:5], (h * m, sign * t * n * m * m, t * m * n * n, 0),
                                   rtol=1e-9, atol=1e-6)


def test_p_columns_dx_carry_no_parallax_at_nadir():
    """DX has no p terms at the nadir of the shared photo (model.md: the paper's (10) errs);
    DZ carries t/f (per um: t/(1000 f)) of pa, DY carries n t/f of it."""
    rows, cfg = _flat_triplet_design()
    names = base_names(3)
    t = H * H / B
    for r in ("1", "2", "3"):
        np.testing.assert_allclose(rows[r][0, 5:], 0.0, atol=1e-9)
    n_tan = {"1": 900.0 / -H, "2": 0.0, "3": -900.0 / -H}
    for r in "123":
        i = names.index(f"pa{r}")
        assert rows[r][2, i] == pytest.approx(t / (F * 1000), rel=1e-9)  # paper (10): DZ
        assert rows[r][1, i] == pytest.approx(n_tan[r] * t / (F * 1000), rel=1e-9, abs=1e-12)
    # pb never shows at the standard positions of a flat strip
    np.testing.assert_allclose([rows[r][:, 8:] for r in "123"], 0.0, atol=1e-9)


def _triplet_discrepancies(params):
    spec = BlockSpec(strips=1, photos=10, params=params)
    block, _, _ = block_of(spec)
    pairs = tie_pairs(block)
    D = block.xyz[pairs.row_a] - block.xyz[pairs.row_b]
    pts = list(block.point_ids[block.row_point[pairs.row_a]])
    return {r: D[pts.index(f"T004_{off:+03d}")] for r, off in (("1", 1), ("2", 0), ("3", -1))}


def test_closed_forms_12():
    h, m, n, t = -H, B / H, 900.0 / H, H * H / B
    params = {"phi1": 3e-4, "kappa1": -2e-4, "phi2": 1.5e-4, "omega2": 2.5e-4, "kappa2": -1.8e-4,
              "pa1": 8.0, "pa3": 8.0, "pa2": -5.0}
    D = _triplet_discrepancies(params)
    omega2 = (D["3"][2] - D["1"][2]) / (2 * t * m * n)
    dk = (D["1"][0] - D["3"][0]) / (2 * t * m * n)
    kappa1 = D["2"][1] / (h * m)
    assert omega2 == pytest.approx(params["omega2"], rel=0.01)
    assert dk == pytest.approx(params["kappa2"] - params["kappa1"], rel=0.01)
    assert kappa1 == pytest.approx(params["kappa1"], rel=0.01)


def test_closed_form_12_dy_strict():
    """(12''') as printed, phi1 + phi2 = (DY3 - DY1)/(2 t n m^2 + 2 h m n), cannot hold with
    h = -H: its denominator t n m^2 + h m n = n b - n b vanishes.  Strictly, phi1 does not enter
    DY3 - DY1 (its DY terms cancel between the two models) and
    phi2 = (DY3 - DY1) / (2 t n m^2) for p = 0 (DY carries n t/f times the DZ p terms)."""
    h, m, n, t = -H, B / H, 900.0 / H, H * H / B
    assert 2 * t * n * m * m + 2 * h * m * n == pytest.approx(0.0, abs=1e-9)
    only_phi1 = _triplet_discrepancies({"phi1": 3e-4})
    dy = only_phi1["3"][1] - only_phi1["1"][1]
    assert abs(dy) < 1e-3 * (2 * t * n * m * m * 3e-4)  # second order only
    ro = {"phi1": 3e-4, "kappa1": -2e-4, "phi2": 1.5e-4, "omega2": 2.5e-4, "kappa2": -1.8e-4}
    D0 = _triplet_discrepancies(ro)
    phi2 = (D0["3"][1] - D0["1"][1]) / (2 * t * n * m * m)
    assert phi2 == pytest.approx(ro["phi2"], rel=0.01)
    with_p = _triplet_discrepancies({**ro, "pa1": 8.0, "pa3": 8.0})
    phi2_p = (with_p["3"][1] - with_p["1"][1]) / (2 * t * n * m * m)
    assert abs(phi2_p - phi2) > 0.05 * abs(phi2)  # the p terms the paper drops do matter


@pytest.mark.parametrize("y_convention", ["left", "mean"])
def test_pair_rows_are_the_pair_design_of_every_row(y_convention):
    """The direct method's design chunk by chunk of pairs (no Jacobian of every row) is the
    design made from the Jacobian of every row, number for number (chunks of 7 pairs here),
    for any subset of the pairs."""
    from postcal.core.block import KIND_PC
    from postcal.core.design import pair_rows

    spec = BlockSpec(strips=2, photos=6, model_noise=(0.02, 0.03), seed=3)
    block, _, _ = block_of(spec)
    geom = build_geometry(block, F, config_for(spec).p_field)
    pairs = tie_pairs(block)
    active = np.flatnonzero(block.kind != KIND_PC)
    pos = np.full(block.kind.size, -1)
    pos[active] = np.arange(active.size)
    J = ground_jacobian(geom, block, y_convention, rows=active)
    A, D = pair_design(J, pos, pairs, block.xyz)
    scale = np.array([0.5, 0.5, 0.25])
    np.testing.assert_array_equal(pair_rows(geom, block, y_convention, pairs, scale, chunk=7),
                                  A * scale[None, :, None])
    some = np.array([5, 0, pairs.size - 1, 3])
    np.testing.assert_array_equal(pair_rows(geom, block, y_convention, pairs, scale, some, chunk=3),
                                  (A * scale[None, :, None])[some])
