"""A priori accuracy: reference values computed by other routes (explicit sums, lstsq, Monte
Carlo, the closed form, the scatter of repeated noisy solutions)."""

from __future__ import annotations

import io
import itertools
import json
import warnings

import numpy as np
import pytest
from click.testing import CliRunner

import postcal
from postcal.actions.predict import predict_block
from postcal.cli import main
from postcal.simulation import BlockSpec, simulate_block
from postcal.stats import accuracy

from ..conftest import TRUE, config_for

GRID = np.array(list(itertools.product([-90.0, 0.0, 90.0], [-60.0, 0.0, 60.0])))


def test_polynomial_degree_one_by_explicit_sums():
    x, y = GRID.T
    p = accuracy.predict_polynomial(x, y, 1, [(2, 0), (1, 1)])
    xi, eta = x / 90.0, y / 90.0  # c = the largest |coordinate|
    np.testing.assert_allclose(np.diag(p.Q), [1 / x.size, 1 / (xi ** 2).sum(), 1 / (eta ** 2).sum()])
    assert p.Dv == pytest.approx(p.Q.sum())
    # x2 is absorbed by the constant only: G = sum(xi^2)/n; xy by nothing (symmetric layout)
    np.testing.assert_allclose(p.G[:, 0], [(xi ** 2).mean(), 0, 0], atol=1e-12)
    np.testing.assert_allclose(p.G[:, 1], 0, atol=1e-12)
    assert p.terms == ["1", "x", "y"] and p.unmodelled == ["x2", "xy"]


def test_residual_share_equals_lstsq_residuals():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-100, 100, (2, 25))
    p = accuracy.predict_polynomial(x, y, 2, [(3, 0), (2, 1), (0, 4)])
    c = p.c
    A = accuracy.polynomial_design(x / c, y / c, accuracy.polynomial_terms(2))
    for j, (k, l) in enumerate([(3, 0), (2, 1), (0, 4)]):
        target = (x / c) ** k * (y / c) ** l
        coef, *_ = np.linalg.lstsq(A, target, rcond=None)
        np.testing.assert_allclose(p.residual_share[:, j], target - A @ coef, atol=1e-10)
        np.testing.assert_allclose(p.G[:, j], coef, atol=1e-10)


def test_covariance_and_bias_by_monte_carlo():
    rng = np.random.default_rng(2)
    x, y = rng.uniform(-1, 1, (2, 30))
    A = accuracy.polynomial_design(x, y, accuracy.polynomial_terms(2))
    Ap = accuracy.polynomial_design(x, y, [(3, 0)])
    pred = accuracy.apriori(A, None, 0.5, Ap)
    truth = rng.normal(size=A.shape[1])
    est = np.array([np.linalg.lstsq(A, A @ truth + 0.7 * Ap[:, 0] + rng.normal(0, 0.5, 30),
                                    rcond=None)[0] for _ in range(4000)])
    np.testing.assert_allclose(est.std(axis=0), pred.sd, rtol=0.05)
    np.testing.assert_allclose(est.mean(axis=0) - truth, 0.7 * pred.G[:, 0], atol=0.03)


def test_resection_closed_form_against_the_inverse():
    pts = np.array(list(itertools.product([-90.0, 0.0, 90.0], repeat=2)) + [(-45, -45), (45, -45), (-45, 45), (45, 45)])
    x, y = pts.T
    assert accuracy.is_symmetric_layout(x, y)
    Q = accuracy.cofactor(accuracy.resection_design(x, y, 152.0, 1520.0))
    np.testing.assert_allclose(accuracy.resection_closed_form(x, y, 152.0, 1520.0), Q,
                               rtol=1e-9, atol=1e-12 * np.abs(Q).max())
    assert not accuracy.is_symmetric_layout(x + np.r_[1.0, np.zeros(x.size - 1)], y)


def test_resection_design_against_exact_collinearity():
    """Central differences of the exact projection of a vertical photo at height H."""
    from postcal.core.rotations import rodrigues
    from postcal.simulation import project

    f, H = 152.0, 1520.0
    pts = np.array([[-90.0, 60.0], [70.0, -80.0], [30.0, 40.0]])
    ground = np.column_stack([pts * H / f * -1, np.zeros(3)])  # x = -f X/(-H) ... x = f X/H
    ground[:, :2] *= -1

    def images(p):
        C = np.array([p[0], p[1], H + p[2]])
        R = rodrigues(np.array([p[4], -p[3], -p[5]]))[0]  # (omega, -phi, -kappa)
        xy = project(np.tile(C, (3, 1)), np.repeat(R[None], 3, 0), ground, f)
        return np.concatenate([xy[:, 0], xy[:, 1]])

    A = accuracy.resection_design(pts[:, 0], pts[:, 1], f, H)
    assert np.allclose(images(np.zeros(6)), np.concatenate([pts[:, 0], pts[:, 1]]))
    for j in range(6):
        h = 1e-3 if j < 3 else 1e-7
        e = np.zeros(6)
        e[j] = h
        fd = (images(e) - images(-e)) / (2 * h)
        np.testing.assert_allclose(fd, A[:, j], rtol=1e-5, atol=1e-9)


def _noisy_block(seed, spec):
    """The simulator leaves projection centres exact; the adjustment treats them as model
    coordinates of the same sd, so they get that noise here too (one draw per model row)."""
    table, truth = simulate_block(spec.__class__(**{**spec.__dict__, "seed": seed}))
    pc = (table["kind"] == "pc").to_numpy()
    rng = np.random.default_rng(1000 + seed)
    sxy, sz = spec.model_noise
    table.loc[pc, ["x", "y", "z"]] += rng.normal(size=(pc.sum(), 3)) * np.array([sxy, sxy, sz])
    return postcal.read_block(io.StringIO(table.to_csv(index=False)))


@pytest.mark.parametrize("method", ["direct", "rigorous"])
def test_block_prediction_matches_the_scatter_of_solutions(method):
    """Predicted sd within 20 % of the sd of the estimates over 40 noisy simulations."""
    sd = (0.03, 0.05)
    spec = BlockSpec(strips=1, photos=10, params=TRUE, model_noise=sd, seed=0)
    cfg = config_for(spec, sd_xy=sd[0], sd_z=sd[1], snooping=False)
    pred = predict_block(_noisy_block(0, spec), cfg, None, rigorous=method == "rigorous")
    pm = pred.direct if method == "direct" else pred.rigorous
    values = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for seed in range(1, 41):
            r = postcal.solve(_noisy_block(seed, spec), cfg, method=method)
            values.append([r.block.parameter(n).value for n in pm.sd if pm.sd[n] is not None])
    observed = np.std(values, axis=0, ddof=1)
    predicted = np.array([v for v in pm.sd.values() if v is not None])
    np.testing.assert_allclose(observed, predicted, rtol=0.2)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_cli_polynomial_json(tmp_path):
    pts = tmp_path / "points.csv"
    pts.write_text("id,x,y\n" + "".join(f"{i},{a},{b}\n" for i, (a, b) in enumerate(
        itertools.product([-1.0, -0.5, 0.0, 0.5, 1.0], repeat=2))))
    out = tmp_path / "p.json"
    r = run("predict", "polynomial", "--degree", 3, "--image-points", pts, "--unmodelled",
            "xy3,x2y2,x3y,x4,y4", "--json", out)
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["terms"] == ["1", "x", "y", "x2", "xy", "y2", "x3", "x2y", "xy2", "y3"]
    assert data["unmodelled"] == ["xy3", "x2y2", "x3y", "x4", "y4"]
    assert np.array(data["G"]).shape == (10, 5) and np.array(data["Q"]).shape == (10, 10)
    assert data["Dv"] == pytest.approx(np.sum(data["Q"]))
    r = run("predict", "polynomial", "--degree", 2, "--image-points", pts, "--unmodelled-degree", 3)
    assert r.exit_code == 0 and "x2y" in r.output


@pytest.mark.parametrize("args, message", [
    (["--degree", 2, "--unmodelled", "x2z"], "not a polynomial term"),
    (["--degree", 6], "cannot determine"),
])
def test_cli_polynomial_errors(tmp_path, args, message):
    pts = tmp_path / "points.csv"
    pts.write_text("x,y\n1,2\n3,4\n5,6\n-1,0\n")
    r = run("predict", "polynomial", "--image-points", pts, *args)
    assert r.exit_code in (1, 2) and message in r.output


def test_cli_resection_and_block(tmp_path):
    pts = tmp_path / "points.csv"
    pts.write_text("x,y\n" + "".join(f"{a},{b}\n" for a, b in GRID))
    r = run("predict", "resection", "--image-points", pts, "--focal-length", 152, "--height", 1520)
    assert r.exit_code == 0 and "agrees" in r.output
    spec = BlockSpec(strips=2, photos=6, params=TRUE)
    table, _ = simulate_block(spec)
    block = tmp_path / "block.csv"
    table.to_csv(block, index=False)
    cfg = tmp_path / "postcal.yaml"
    cfg.write_text("camera: {focal_length: 152}\nmodel: {sd_xy: 0.02, sd_z: 0.03}\n")
    out = tmp_path / "pred.json"
    r = run("predict", "block", block, "--config", cfg, "--json", out)
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert rep["direct"]["sd"]["phi1"] > 0 and "radial distortion (1 um at r = 100 mm)" in rep["direct"]["leakage"]
    assert rep["rigorous"]["not_estimable"]  # free datum: some parameters go


def test_cli_resection_labels_units_and_no_float_noise(tmp_path):
    """Was an unlabelled 6 x 6 covariance in m and rad with 1e-18 for the zeros."""
    pts = tmp_path / "points.csv"
    pts.write_text("x,y\n" + "".join(f"{a},{b}\n" for a, b in GRID))
    r = run("predict", "resection", "--image-points", pts, "--focal-length", 152, "--height", 1520)
    assert r.exit_code == 0, r.output
    sd = r.stdout.split("a priori sd:")[1].split("correlations")[0]
    assert sd.count("mm") == 3 and sd.count("mgon") == 3  # lengths in mm, angles in the display unit
    table = r.stdout.split("correlations")[1].splitlines()[1:8]
    assert table[0].split() == ["Xs", "Ys", "Zs", "phi", "omega", "kappa"]  # labelled columns
    assert [row.split()[0] for row in table[1:]] == table[0].split()  # and rows
    cells = [c for row in table[1:] for c in row.split()[1:]]
    assert all(len(c.split(".")[-1]) == 3 and "e" not in c for c in cells), cells  # no 1e-18
    assert all(abs(float(c)) <= 1 for c in cells)  # correlations, not a covariance


def test_cli_block_leakage_units_and_every_parameter_of_the_schemes():
    """predict block --sim: the leakage numbers name their units; the scheme tables show every
    parameter (pa1, pa3 and the pb terms were hidden)."""
    from pathlib import Path

    sim = Path(__file__).resolve().parents[2] / "samples" / "photo" / "sim.yaml"
    r = run("predict", "block", "--sim", sim)
    assert r.exit_code == 0, r.output
    for line in r.stdout.splitlines():
        if line.strip().startswith("leakage:"):
            assert "mgon" in line and "um" in line, line
    assert r.stdout.count("leakage:") == 2
    schemes = r.stdout.split("[[Schemes]]")[1]
    header = " ".join(line for line in schemes.splitlines() if line.strip().startswith("rows"))
    for name in ("phi1", "kappa2", "pa1", "pa3", "pa13", "pb1", "pb2", "pb13"):
        assert f" {name} " in f" {header} ", name


SAMPLES = __import__("pathlib").Path(__file__).resolve().parents[2] / "samples" / "photo"
TEN = "1,x,y,xy,x2,y2,xy2,x2y,x3,y3"


def _table(text, title):
    """The rows of a printed matrix: {row name: [cells]}, from its title to the blank line."""
    block = text.split(title, 1)[1].split("\n\n", 1)[0].splitlines()
    start = next(i for i, line in enumerate(block) if line.split() and line.split()[0] == "1")
    return block[start].split(), {r.split()[0]: r.split()[1:] for r in block[start + 1:] if r.strip()}


def test_cli_resection_leakage_tables_and_json(tmp_path):
    """The Done-when run: both tables printed in the paper's layout and in the JSON, named by
    axis, element and term, with the paper's zeros."""
    from ..reference import DM_G_XI_X, DM_G_XI_Y, DM_RESECTION_TERMS

    out = tmp_path / "out.json"
    r = run("predict", "resection", "--image-points", SAMPLES / "scheme2.csv", "--focal-length", 152,
            "--height", 1520, "--unmodelled", TEN, "--json", out)
    assert r.exit_code == 0, r.output
    assert max(len(line) for line in r.stdout.splitlines()) <= 100
    data = json.loads(out.read_text())
    lk = data["leakage"]
    assert lk["terms"] == list(DM_RESECTION_TERMS) and lk["elements"] == list(accuracy.EO_NAMES)
    for axis, printed in (("x", DM_G_XI_X), ("y", DM_G_XI_Y)):
        cols, rows = _table(r.stdout, f"[[G_xi_{axis}]]")
        assert cols == list(DM_RESECTION_TERMS) and list(rows)[:6] == list(accuracy.EO_NAMES)
        for i, e in enumerate(accuracy.EO_NAMES):
            for j, t in enumerate(DM_RESECTION_TERMS):
                zero = printed[i][j] == 0
                assert (rows[e][j] == "0") == zero and (lk[axis][e][t] == 0) == zero, (axis, e, t)
                assert float(rows[e][j]) == pytest.approx(lk[axis][e][t], abs=5e-4)
        assert [float(v) for v in rows["sum"]] == pytest.approx(list(lk["sums"][axis].values()), abs=5e-4)
    assert lk["x"]["Xs"]["1"] == pytest.approx(1) and lk["x"]["Zs"]["x"] == pytest.approx(0.5)
    assert np.array(data["Q_xi"]).shape == (6, 6) and "[[Q_xi]] (14)" in r.stdout


def test_cli_resection_at_a_point_normalised_or_mm(tmp_path):
    """--at 1,1 and --at 90,90mm are the same point (c = 90 mm); the JSON names the coordinate
    that absorbs; --at without --unmodelled and a malformed point are exit 2."""
    base = ["predict", "resection", "--image-points", SAMPLES / "scheme2.csv", "--focal-length", 152,
            "--height", 1520, "--unmodelled", "1,x,y"]
    docs = []
    for at in ("1,1", "90,90mm", "90mm,90mm"):
        out = tmp_path / f"{len(docs)}.json"
        r = run(*base, "--at", at, "--json", out)
        assert r.exit_code == 0, r.output
        docs.append(json.loads(out.read_text())["at"])
    assert docs[0] == docs[1] == docs[2] and len(docs[0]) == 1
    a = docs[0][0]
    assert (a["xi"], a["eta"], a["x"], a["y"]) == (1, 1, 90, 90)
    assert a["errors_in_x"]["dx"]["kappa"]["y"] == pytest.approx(0.5)  # the shear, half
    assert a["errors_in_y"]["dy"]["kappa"]["x"] == pytest.approx(0.5)
    assert a["errors_in_x"]["dy"]["kappa"]["y"] == pytest.approx(-0.5)  # the rotation moves y too
    r = run(*base[:-2], "--at", "1,1")
    assert r.exit_code == 2 and "--unmodelled" in r.output
    for bad in ("1", "1,2,3", "1mm,2", "x,y"):
        r = run(*base, "--at", bad)
        assert r.exit_code == 2 and "--at" in r.output and "Traceback" not in r.output, bad


def test_cli_polynomial_k_v_and_at(tmp_path):
    """K_V (11) per point in the summary and whole in the JSON; --at gives (26) and the
    dispersion there; at the corner (26) is G_u_xi itself."""
    out = tmp_path / "p.json"
    r = run("predict", "polynomial", "--degree", 3, "--image-points", SAMPLES / "scheme1.csv",
            "--unmodelled-degree", 4, "--at", "1,1", "--at", "45,0mm", "--json", out)
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    K = np.array(data["K_V"])
    assert K.shape == (16, 16) and np.trace(K) == pytest.approx(10)
    assert data["points"]["id"] == [str(i) for i in range(1, 17)]
    kv = r.stdout.split("[[K_V]]")[1].split("\n\n")[0].splitlines()[3:]
    assert len(kv) == 16 and float(kv[0].split()[3]) == pytest.approx(K[0, 0], abs=5e-4)
    corner, mid = data["at"]
    assert (mid["xi"], mid["eta"]) == (0.5, 0.0) and corner["D"] == pytest.approx(data["Dv"])
    G = np.array(data["G"])
    for i, t in enumerate(data["terms"]):
        assert [corner["G"][t][u] for u in data["unmodelled"]] == pytest.approx(G[i])
    assert "[[At xi = 0.5, eta = 0]]" in r.stdout
    assert max(len(line) for line in r.stdout.splitlines()) <= 100


def test_resection_of_points_on_a_line_is_refused(tmp_path):
    """Image points on one line leave Ys and omega undetermined: exit 1 saying so (it printed
    Ys 1.41e+09 mm and a table whose columns ran together, exit 0)."""
    (tmp_path / "line.csv").write_text("id,x,y\n1,-90,0\n2,0,0\n3,90,0\n4,45,0\n")
    r = CliRunner().invoke(main, ["predict", "resection", "--image-points",
                                  str(tmp_path / "line.csv"), "--focal-length", "152",
                                  "--height", "1520"])
    assert r.exit_code == 1, r.output
    assert "rank deficient" in r.output and "on a line" in r.output, r.output
