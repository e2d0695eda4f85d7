"""Control tested like any observation (docs/method.md section 6.5): a blunder
in one control point is found, named by id in the summary and report.json and left out of the
datum; control in another datum is an error naming the control file."""

from __future__ import annotations

import csv
import io
import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

import postcal
from postcal.adjustment import control_tests
from postcal.adjustment.adjust import control_map, observations
from postcal.adjustment.iteration import iterate
from postcal.adjustment.normals import whitened_design
from postcal.cli import main
from postcal.fit.selection import Setup, choose
from postcal.io.block import read_block
from postcal.io.configfile import read_config
from postcal.io.control import read_control

ROOT = Path(__file__).resolve().parents[2]

warnings.simplefilter("ignore", postcal.PostcalWarning)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """samples/photo/sim.yaml: 4 strips of 16 photos, perimeter control, check points."""
    out = tmp_path_factory.mktemp("ctl")
    spec = yaml.safe_load((ROOT / "samples" / "photo" / "sim.yaml").read_text())
    (out / "sim.yaml").write_text(yaml.safe_dump(spec))
    r = run("simulate", "--config", out / "sim.yaml", "--out", out / "sim")
    assert r.exit_code == 0, r.output
    return out / "sim"


def _control_rows(sim: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO((sim / "control.csv").read_text())))


def _kinds(sim: Path) -> dict[str, str]:
    text = (sim / "block.csv").read_text()
    return {r["point"]: r["kind"] for r in csv.DictReader(io.StringIO(text))}


def _full_control_point(sim: Path) -> str:
    """A control point with all three coordinates controlled, inside the strip ends."""
    kinds = _kinds(sim)
    full = [r["point"] for r in _control_rows(sim) if r["sx"] and kinds[r["point"]] == "control"]
    return full[len(full) // 2]


def _shifted(sim: Path, path: Path, point: str | None, axis: str, delta: float) -> Path:
    """control.csv with ``delta`` m added to ``axis`` of ``point`` (None: of every control
    point, the check points untouched)."""
    rows, kinds = _control_rows(sim), _kinds(sim)
    for r in rows:
        if r["point"] == point or (point is None and kinds[r["point"]] == "control"):
            r[axis] = repr(float(r[axis]) + delta)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def _solve(sim: Path, control: Path, tmp: Path, name: str) -> tuple[dict, str]:
    rep = tmp / f"{name}.json"
    r = run("solve", sim / "block.csv", "--config", sim / "postcal.yaml", "--control", control,
            "--report", rep)
    assert r.exit_code == 0, r.output
    return json.loads(rep.read_text()), r.output


@pytest.fixture(scope="module")
def clean(sim, tmp_path_factory):
    return _solve(sim, sim / "control.csv", tmp_path_factory.mktemp("clean"), "clean")


def test_clean_control_rejects_nothing(clean):
    report, out = clean
    t = report["control_tests"]
    assert t["adjustment"] == "self-calibrating" and t["tested"] >= 10
    assert t["rejected"] == []
    assert "[[Control]]" in out and "none rejected" in out


@pytest.mark.parametrize("axis, delta", [("z", 20.0), ("x", 2.0)])
def test_a_control_blunder_is_named_and_left_out_of_the_datum(sim, clean, tmp_path, axis, delta):
    point = _full_control_point(sim)
    bad = _shifted(sim, tmp_path / "control.csv", point, axis, delta)
    report, out = _solve(sim, bad, tmp_path, "bad")
    rejected = report["control_tests"]["rejected"]
    assert [p["point"] for p in rejected] == [point]
    assert rejected[0]["normalised_residual"] > 3.6
    # its error as a blunder: the adjustment without it, against the wrong reference
    err = rejected[0]["error_after"]["xyz".index(axis)]
    assert err == pytest.approx(-delta, abs=0.1 * delta)
    assert point not in report["adjustment"]["after"]["control_residuals"]
    # the summary names it; the check points come out as with the correct control
    assert point in out.split("[[Control]]")[1] and "1 rejected" in out
    assert any(point in w for w in report["warnings"])
    good = clean[0]["check_points"]["rmse_after"]
    got = report["check_points"]["rmse_after"]
    for k in "xyz":
        assert got[k] <= 1.5 * good[k] + 0.005, (k, got, good)


def test_postcal_adjust_tests_its_control(sim, tmp_path):
    point = _full_control_point(sim)
    bad = _shifted(sim, tmp_path / "control.csv", point, "z", 20.0)
    rep = tmp_path / "adjust.json"
    r = run("adjust", sim / "block.csv", "--config", sim / "postcal.yaml", "--control", bad,
            "--report", rep, "-o", tmp_path / "adjusted.csv")
    assert r.exit_code == 0, r.output
    report = json.loads(rep.read_text())
    t = report["control_tests"]
    assert t["adjustment"] == "plain" and [p["point"] for p in t["rejected"]] == [point]
    assert t["rejected"][0]["error_after"][2] == pytest.approx(-20.0, abs=1.0)
    assert point in r.output and "[[Control]]" in r.output
    r = run("adjust", sim / "block.csv", "--config", sim / "postcal.yaml", "--control",
            sim / "control.csv", "--report", rep, "--force")
    assert r.exit_code == 0 and json.loads(rep.read_text())["control_tests"]["rejected"] == []


@pytest.mark.parametrize("command", ["solve", "adjust"])
def test_control_in_another_datum_is_exit_2_naming_the_control_file(sim, tmp_path, command):
    far = _shifted(sim, tmp_path / "far_control.csv", None, "x", 1000.0)
    r = run(command, sim / "block.csv", "--config", sim / "postcal.yaml", "--control", far,
            "-o", tmp_path / "out.csv")
    assert r.exit_code == 2, r.output
    assert "far_control.csv" in r.output and "datum" in r.output and "+1000" in r.output
    assert not (tmp_path / "out.csv").exists()


def test_a_common_offset_of_the_control_is_a_warning(sim, tmp_path):
    """45 m in height (another height datum): far above the spread, below 1 % of the extent."""
    geoid = _shifted(sim, tmp_path / "geoid.csv", None, "z", 45.0)
    report, _ = _solve(sim, geoid, tmp_path, "geoid")
    said = [w for w in report["warnings"] if "geoid.csv" in w and "common offset" in w]
    assert said and "z +44.9" in said[0]


def test_redundancy_numbers_are_the_diagonal_of_the_dense_inverse(sim):
    """r = 1 - w (Q_XX)_ii of the Schur back-substitution against the inverse of the whole
    normal matrix (models, deformation, points), plain and self-calibrating."""
    block = read_block(sim / "block.csv")
    cfg = read_config(sim / "postcal.yaml")
    ctrl, _, _ = control_map(block, read_control(sim / "control.csv", block), cfg.adjustment)
    obs = observations(block.xyz, block.row_model, block.row_point,
                       np.arange(block.kind.size), ctrl, (0.05, 0.08))
    assert obs.datum == "control"
    from postcal.core.geometry import build_geometry
    from postcal.fit.fitter import tie_rows

    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    _, J, _ = tie_rows(block, geom, cfg)
    Jall = np.zeros((block.kind.size,) + J.shape[1:])
    Jall[block.kind != 3] = J
    G = Jall[obs.rows]
    done = iterate(obs, None, 20, 1e-6, G)
    state, red, converged = done.state, done.red, done.converged
    assert converged
    param = choose(red.normals, Setup(cfg, geom.focal_length))
    est = Setup(cfg, geom.focal_length).solve(red.normals, param)
    assert est.estimable.all()
    for estimate in (None, est):
        fit = control_tests.Fitted(obs, state, red, estimate)
        _, r, pts = control_tests.control_statistics(fit)
        # the dense normal matrix: models, u (the chosen parameters), points
        A, _, n_u = whitened_design(obs, state, G, np.zeros(obs.model.size, dtype=int), 1)
        A = A.toarray()
        nm = 7 * obs.n_models
        Au = A[:, nm:nm + n_u] @ param.T
        A = np.hstack([A[:, :nm], Au if estimate is not None else Au[:, :0], A[:, nm + n_u:]])
        N = A.T @ A
        na = N.shape[0] - 3 * obs.point_ids.size
        N[na:, na:] += np.diag(obs.ctrl_w.ravel())
        Q = np.linalg.inv(N)
        cols = na + (3 * pts[:, None] + np.arange(3)).ravel()
        dense = 1.0 - obs.ctrl_w[pts].ravel() * np.diag(Q)[cols]
        mine = np.nan_to_num(r.ravel(), nan=1.0)
        dense = np.where(obs.ctrl_w[pts].ravel() > 0, dense, 1.0)
        np.testing.assert_allclose(mine, dense, rtol=1e-6, atol=1e-9)
        assert (mine > 0).all() and (mine <= 1).all()


def _local(sim: Path, tmp: Path, transform) -> tuple[Path, Path]:
    """The block and its control in local coordinates (minus 500,000 / 5,200,000 m), the
    control's planimetric coordinates passed through ``transform(x, y) -> (x, y)`` (and its
    sx, sy swapped with them where the transform swaps)."""
    rows = list(csv.DictReader(io.StringIO((sim / "block.csv").read_text())))
    for r in rows:
        r["x"], r["y"] = repr(float(r["x"]) - 500000.0), repr(float(r["y"]) - 5200000.0)
    block = tmp / "local_block.csv"
    with block.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    ctrl = _control_rows(sim)
    for r in ctrl:
        x, y = transform(float(r["x"]) - 500000.0, float(r["y"]) - 5200000.0)
        r["x"], r["y"] = repr(x), repr(y)
    control = tmp / "local_control.csv"
    with control.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ctrl[0]))
        w.writeheader()
        w.writerows(ctrl)
    return block, control


@pytest.mark.parametrize("command", ["solve", "adjust"])
@pytest.mark.parametrize("name, transform, said", [
    ("swapped", lambda x, y: (y, x), "the control is the block mirrored.*x and y seem swapped"),
    ("rotated", lambda x, y: (-y, x), r"rotation \+1e\+05 mgon"),
    ("feet", lambda x, y: (x / 0.3048, y / 0.3048), r"scale 3\.28"),
])
def test_control_that_no_similarity_maps_onto_the_block_is_exit_2(sim, tmp_path, command, name,
                                                                  transform, said):
    """In local coordinates (the block centred near the origin) x and y swapped in the
    control, or turned by 100 gon, or in feet: the median offsets stay small, the similarity
    does not fit (R02: exit 1 "did not converge" naming the block file; docs/formats.md
    promises exit 2 naming the control file)."""
    block, control = _local(sim, tmp_path, transform)
    r = run(command, block, "--config", sim / "postcal.yaml", "--control", control,
            "-o", tmp_path / "out.csv")
    assert r.exit_code == 2, r.output
    assert re.search(rf"local_control\.csv: {said}" if name == "swapped" else
                     rf"local_control\.csv: the control does not fit .*{said}", r.output), r.output
    assert not (tmp_path / "out.csv").exists()
    if name == "swapped":  # the same in local coordinates, not transformed: solved, no word
        block, control = _local(sim, tmp_path, lambda x, y: (x, y))
        r = run(command, block, "--config", sim / "postcal.yaml", "--control", control)
        assert r.exit_code == 0 and "similarity" not in r.output, r.output


def test_fit_similarity_recovers_scale_and_rotation_and_leaves_bad_points_out():
    """Against a known similarity (scale 1.002, rotation 0.003 rad, a shift): recovered to
    1e-9 with exact points; with 2 of 20 points 50 m off they are left out (kept 18) and the
    residual is the noise's; the mirrored fit of mirrored points has the residual of the
    proper fit of the originals."""
    from postcal.adjustment.control_datum import fit_similarity

    rng = np.random.default_rng(3)
    own = rng.uniform(-5000, 5000, size=(20, 2))
    s, t = 1.002, 0.003
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    ref = (own - own.mean(axis=0)) @ R.T * s + [100.0, -40.0]
    fit = fit_similarity(own, ref)
    assert fit.scale == pytest.approx(s, rel=1e-9) and fit.rotation == pytest.approx(t, rel=1e-9)
    assert fit.residual < 1e-6 and fit.kept == 20 and not fit.mirrored
    noisy = ref + rng.normal(0, 0.05, size=ref.shape)
    noisy[[3, 11]] += [50.0, -30.0]
    fit = fit_similarity(own, noisy)
    assert fit.kept == 18 and fit.residual < 0.15
    assert fit.scale == pytest.approx(s, abs=2e-5) and fit.rotation == pytest.approx(t, abs=2e-5)
    swapped = noisy[:, ::-1]
    assert fit_similarity(own, swapped).residual > 1000.0
    assert fit_similarity(own, swapped, mirrored=True).residual < 0.15
