"""Bad inputs are messages (exit 2) or stated computational failures (exit 1),
never tracebacks; configuration files are read strictly; outputs never destroy inputs."""

from __future__ import annotations

import shutil
from dataclasses import fields
from pathlib import Path

import pytest
from click.testing import CliRunner

import postcal
from postcal.cli import main
from postcal.errors import InputError

SAMPLES = Path(__file__).resolve().parents[2] / "samples"


@pytest.fixture
def work(tmp_path: Path) -> Path:
    for name in ("block.csv", "postcal.yaml"):
        shutil.copy(SAMPLES / "strip" / name, tmp_path / name)
    return tmp_path


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input)


def assert_message(r, code: int, *words: str) -> None:
    """Exit ``code`` with a message (no traceback) holding every word."""
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == code, r.output
    for w in words:
        assert w in r.output, r.output


# --- YAML ----------------------------------------------------------------------------------------


def test_yaml_aliases_are_refused_quickly(work):
    laughs = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 9)}]\n" for i in range(8))
    (work / "bill.yaml").write_text(laughs)
    r = run("solve", work / "block.csv", "--config", work / "bill.yaml")
    assert_message(r, 2, "bill.yaml", "aliases", "line 1")


def test_yaml_12_numbers(work):
    (work / "c.yaml").write_text("camera:\n  focal_length: 1.52e2\n")
    assert postcal.read_config(work / "c.yaml").camera.focal_length == 152.0
    (work / "c.yaml").write_text("model:\n  sd_xy: 1e-2\n")
    assert postcal.read_config(work / "c.yaml").model.sd_xy == 0.01


def test_yaml_duplicate_key(work):
    (work / "c.yaml").write_text("camera:\n  focal_length: 152\ncamera:\n  focal_length: 153\n")
    r = run("solve", work / "block.csv", "--config", work / "c.yaml")
    assert_message(r, 2, "c.yaml", "duplicate key 'camera'", "line 3")
    assert "<unicode string>" not in r.output


def test_an_image_sd_of_zero_is_allowed(work):
    (work / "c.yaml").write_text("camera:\n  image_sd: 0\n")
    assert postcal.read_config(work / "c.yaml").camera.image_sd == 0


def test_every_unknown_key_is_reported(work):
    (work / "c.yaml").write_text("camera:\n  focal_length: 152\n  foo: 1\n  bar: 2\nbaz: {}\n")
    r = run("solve", work / "block.csv", "--config", work / "c.yaml")
    assert_message(r, 2, "c.yaml", "camera.foo", "camera.bar", "section baz")


@pytest.mark.parametrize("text, words", [
    ("p_field:\n  rows: 3.0\n", ["p_field.rows", "3 or 5"]),
    ("p_field:\n  x_node: 1e-9\n", ["p_field.x_node", "between 1 and 1000 mm"]),
    ("camera:\n  focal_length: 1e-9\n", ["camera.focal_length", "between 1 and 5000 mm"]),
    ("model:\n  sd_xy: 1.0e-300\n", ["model.sd_xy", "between"]),
    ("model:\n  sd_z: 1e300\n", ["model.sd_z", "between"]),
    ("camera:\n  image_sd: 1e-300\n", ["camera.image_sd", "between"]),
    ("adjustment:\n  control_sd_z: 1e300\n", ["adjustment.control_sd_z", "between"]),
    ("adjustment:\n  max_iterations: 1000000000\n", ["adjustment.max_iterations"]),
    ("estimation:\n  alpha: .nan\n", ["estimation.alpha", "finite"]),
])
def test_config_values_type_and_range_checked(work, text, words):
    (work / "c.yaml").write_text(text)
    r = run("solve", work / "block.csv", "--config", work / "c.yaml")
    assert_message(r, 2, "c.yaml", *words)


@pytest.mark.parametrize("text, words", [
    ("errors: {noise: -1}\n", ["errors.noise", "between 0 and 1000 um"]),
    ("flight: {attitude_sd: -1}\n", ["flight.attitude_sd", "between 0 and 50 gon"]),
    ("flight: {focal_length: 0}\n", ["flight.focal_length", "between 1 and 5000 mm"]),
    ("errors: {p: [[1, 2, 3], [1, 2], [1, 2, 3]]}\n", ["errors.p", "list of numbers"]),
    ("flight: {height: -1520}\n", ["flight.height", "between 1 and 100000 m"]),
    ("errors: {blunder_share: 2}\n", ["errors.blunder_share", "between 0 and 1"]),
    ("seed: -1\n", ["seed"]),
    ("flight: {strips: 2, foo: 1}\npoints: {bar: 2}\n", ["flight.foo", "points.bar"]),
])
def test_sim_yaml_validated(tmp_path, text, words):
    (tmp_path / "sim.yaml").write_text(text)
    r = run("simulate", "--config", tmp_path / "sim.yaml", "--out", tmp_path / "out")
    assert_message(r, 2, "sim.yaml", *words)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_yaml_not_utf8(work):
    (work / "c.yaml").write_bytes(b"camera:\n  focal_length: 152 # \xe9\n")
    with pytest.raises(InputError, match="c.yaml: not UTF-8"):
        postcal.read_config(work / "c.yaml")


# --- block and control files ---------------------------------------------------------------------


def edit_row(path: Path, line: int, **values) -> None:
    """Set columns of the row on physical ``line`` (1 = header)."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    for k, v in values.items():
        fields[header.index(k)] = str(v)
    lines[line - 1] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("value", ["1e100", "1e200", "1e300", "1e12", "-1e12"])
@pytest.mark.parametrize("method", ["direct", "rigorous"])
def test_absurd_coordinate_is_an_input_error(work, value, method):
    edit_row(work / "block.csv", 5, x=value)
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml", "--method", method,
            "-o", work / "o.csv", "--report", work / "r.json")
    assert_message(r, 2, "block.csv", "line 5", "column x")
    assert not (work / "o.csv").exists() and not (work / "r.json").exists()


def test_coordinate_far_outside_the_block_is_an_input_error(work):
    edit_row(work / "block.csv", 5, y="5e7")  # within 1e8 m, but 6000 block extents away
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml")
    assert_message(r, 2, "block.csv", "line 5", "extent")


def test_model_with_coincident_points(work):
    lines = (work / "block.csv").read_text().splitlines()
    model = lines[3].split(",")[1]
    out = [lines[0]]
    for text in lines[1:]:
        f = text.split(",")
        if f[1] == model and f[3] != "pc":
            f[4:7] = ["1000.0", "2000.0", "3.0"]
        out.append(",".join(f))
    (work / "block.csv").write_text("\n".join(out) + "\n")
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml")
    assert_message(r, 2, "block.csv", f"model {model}", "on top of each other")


def test_cr_only_line_endings(work):
    (work / "block.csv").write_bytes((work / "block.csv").read_bytes().replace(b"\n", b"\r"))
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml")
    assert_message(r, 2, "block.csv", "CR only")


@pytest.mark.parametrize("mangle, words", [
    (lambda b: b.replace(b"S1", b"S\xe91", 3), ["<stdin>", "line 2", "UTF-8"]),
    (lambda b: __import__("gzip").compress(b), ["<stdin>", "gzip"]),
    (lambda b: b.decode("utf-8").encode("utf-16"), ["<stdin>", "UTF-16", "iconv -f utf-16"]),
    (lambda b: bytes(range(256)) * 4, ["<stdin>"]),
])
def test_non_utf8_stdin_is_a_message(work, mangle, words):
    data = mangle((work / "block.csv").read_bytes())
    r = run("solve", "-", "--config", work / "postcal.yaml", input=data)
    assert_message(r, 2, *words)
    (work / "bad.csv").write_bytes(data)  # the same bytes from a file: a message too
    assert_message(run("solve", work / "bad.csv", "--config", work / "postcal.yaml"), 2, "bad.csv")


def test_line_numbers_are_physical_lines_with_blank_lines(work):
    lines = (work / "block.csv").read_text().splitlines()
    lines[30] = lines[30].rsplit(",", 1)[0] + ",abc"  # row on line 31 before blank lines
    text = "\n".join(lines[:3] + ["", "   ", ""] + lines[3:10] + [""] + lines[10:]) + "\n"
    (work / "block.csv").write_text(text)
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml")
    assert_message(r, 2, "block.csv", "line 35:", "column z")
    # a semantic error found after parsing: a duplicate row
    lines = (work / "block.csv").read_text().splitlines()
    lines[34] = lines[34].rsplit(",", 1)[0] + ",1.0"
    lines[35] = lines[34]
    (work / "block.csv").write_text("\n".join(lines) + "\n")
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml")
    assert_message(r, 2, "block.csv", "line 36:", "duplicate")


CONTROL = "point,x,y,z,sx,sy,sz\nT000_-01,0.58,-900.05,-0.03,0.05,0.05,0.05\n\n" \
          "T000_+01,0.32,899.76,0.36,{sd},0.05,0.05\nT009_+00,8281.7,-0.2,0.3,0.05,0.05,0.05\n"


@pytest.mark.parametrize("sd", ["1e300", "1e-300", "1e-9"])
def test_control_sd_out_of_range(work, sd):
    (work / "control.csv").write_text(CONTROL.format(sd=sd))
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml", "--method",
            "rigorous", "--control", work / "control.csv")
    assert_message(r, 2, "control.csv", "line 4:", "column sx", "outside")


def test_computation_messages_name_the_file(work):
    import pandas as pd

    t = pd.read_csv(work / "block.csv", dtype=str)
    last = (t["model"] == t["model"].iloc[-1]) & (t["kind"] != "pc")
    t.loc[last, "point"] = t.loc[last, "point"] + "_x"  # tied by one projection centre only
    t.to_csv(work / "lone.csv", index=False)
    assert_message(run("adjust", work / "lone.csv"), 1, "lone.csv", "singular")
    t = pd.read_csv(work / "block.csv", dtype=str)
    tie = t["kind"] != "pc"
    t.loc[tie, "point"] = t.loc[tie, "point"] + "_" + t.loc[tie, "model"]
    t.to_csv(work / "lonely.csv", index=False)
    assert_message(run("solve", work / "lonely.csv", "--config", work / "postcal.yaml"), 2,
                   "lonely.csv", "no tie pairs")
    assert_message(run("solve", work / "block.csv"), 2, "no --config", "no focal length")
    (work / "c.yaml").write_text("p_field: {rows: 3}\n")
    assert_message(run("solve", work / "block.csv", "--config", work / "c.yaml"), 2, "c.yaml",
                   "no focal length")


def test_a_numerical_failure_is_a_stated_computation_error(work, monkeypatch):
    import numpy as np

    import postcal.fit.solve

    def fail(*args, **kwargs):
        raise np.linalg.LinAlgError("Eigenvalues did not converge")

    monkeypatch.setattr(postcal.fit.solve, "solve", fail)
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml")
    assert_message(r, 1, "postcal:", "numerically", "Eigenvalues did not converge")


# --- corrections of blunders -------------------------------------------------------------------


@pytest.mark.parametrize("method", ["direct", "rigorous"])
def test_a_blunder_10_km_off_is_written_uncorrected_and_flagged(work, method):
    import json

    import pandas as pd

    t = pd.read_csv(work / "block.csv", dtype=str)
    row = 20
    point, model = t.loc[row, "point"], t.loc[row, "model"]
    t.loc[row, "x"] = repr(float(t.loc[row, "x"]) + 10_000.0)
    t.to_csv(work / "far.csv", index=False)
    r = run("solve", work / "far.csv", "--config", work / "postcal.yaml", "--method", method,
            "-o", work / "o.csv", "--report", work / "r.json")
    assert_message(r, 0)
    out = pd.read_csv(work / "o.csv", dtype={"correction_flag": str}, keep_default_na=False)
    assert out.loc[row, "correction_flag"] == "outside_model"
    assert (out.loc[row, ["dx", "dy", "dz"]] == 0).all()
    assert out.loc[row, "x"] == pytest.approx(float(t.loc[row, "x"]))  # uncorrected
    partner = (out["point"] == point) & (out["model"] != model)
    assert (out.loc[partner, "correction_flag"] == "blunder").all()
    assert out.loc[out["correction_flag"] == "", ["dx", "dy", "dz"]].abs().max().max() < 5.0
    report = json.loads((work / "r.json").read_text())
    assert report["uncorrected_rows"] == {"blunder": int(partner.sum()), "outside_model": 1}
    # the summary and the HTML headline count them too
    assert f"{int(partner.sum()) + 1} rows cannot be corrected: blunder {int(partner.sum())}, " \
           "outside model 1" in " ".join(r.output.split())
    from postcal.report.html import headline

    assert dict(headline(report))["rows not corrected"].startswith(
        f"{int(partner.sum()) + 1} rows cannot be corrected")


def test_the_uncorrected_rows_warning_only_when_a_file_is_written(work):
    """'N row(s) written uncorrected' is said of -o; without -o nothing is written."""
    import pandas as pd

    t = pd.read_csv(work / "block.csv", dtype=str)
    t.loc[20, "x"] = repr(float(t.loc[20, "x"]) + 10_000.0)
    t.to_csv(work / "far.csv", index=False)
    args = ("solve", work / "far.csv", "--config", work / "postcal.yaml", "--method", "direct")
    r = run(*args, "--report", work / "r.json")
    assert_message(r, 0)
    assert "written uncorrected" not in r.stderr
    r = run(*args, "-o", work / "o.csv")
    assert_message(r, 0)
    assert "written uncorrected (blunder: 1, outside_model: 1)" in r.stderr, r.stderr


def test_clean_blocks_have_no_flags(work):
    import pandas as pd

    block = SAMPLES / "block"
    r = run("solve", block / "block.csv", "--config", block / "postcal.yaml", "-o", work / "o.csv")
    assert_message(r, 0)
    out = pd.read_csv(work / "o.csv", dtype={"correction_flag": str}, keep_default_na=False)
    assert (out["correction_flag"] == "").all()


def test_non_finite_report_values_are_null_not_a_crash(tmp_path):
    import json

    from postcal.io.writers import write_json

    write_json(tmp_path / "r.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2}})
    assert json.loads((tmp_path / "r.json").read_text()) == {"a": None, "b": [1.0, None],
                                                               "c": {"d": 2}}


@pytest.mark.parametrize("value", ["1e-9", "nan", "1e9"])
def test_focal_length_option_range(work, value):
    r = run("solve", work / "block.csv", "--focal-length", value)
    assert_message(r, 2, "--focal-length", "between 1 and 5000 mm")
    assert "--focal-length" in r.output


# --- form: camera files and outputs ------------------------------------------------------------


@pytest.mark.parametrize("text, key", [("focal_length: 1e-9\n", "focal_length"),
                                       ("focal_length: 152\nsd: 1e300\n", "sd"),
                                       ("focal_length: 152\npixel_size: 1e6\n", "pixel_size")])
def test_camera_file_values_range_checked(tmp_path, text, key):
    (tmp_path / "m.csv").write_text("photo,point,x,y\n")
    (tmp_path / "camera.yaml").write_text(text)
    r = run("form", tmp_path / "m.csv", "--camera", tmp_path / "camera.yaml", "-o",
            tmp_path / "out.csv")
    assert_message(r, 2, "camera.yaml", key, "must lie between")


def test_form_outputs_checked_as_a_plan(tmp_path):
    (tmp_path / "m.csv").write_text("photo,point,x,y\n")
    (tmp_path / "camera.yaml").write_text("focal_length: 152\n")
    before = (tmp_path / "camera.yaml").read_bytes()
    r = run("form", tmp_path / "m.csv", "--camera", tmp_path / "camera.yaml", "-o",
            tmp_path / "out.csv", "--report", tmp_path / "camera.yaml", "--force")
    assert_message(r, 2, "camera file")
    r = run("form", tmp_path / "m.csv", "--camera", tmp_path / "camera.yaml", "-o",
            tmp_path / "out.csv", "--models", f"{tmp_path}/./out.csv")
    assert_message(r, 2, "same file")
    assert (tmp_path / "camera.yaml").read_bytes() == before
    assert not (tmp_path / "out.csv").exists()


def test_a_non_finite_correction_is_never_written(work):
    import numpy as np

    from postcal.core.correction import corrected_table
    from postcal.errors import ComputationError

    block = postcal.read_block(work / "block.csv")
    corr = np.zeros((block.kind.size, 3))
    corr[5, 1] = np.nan
    with pytest.raises(ComputationError, match="not finite.*line 7"):
        corrected_table(block, corr)


def _leaves(obj):
    from dataclasses import is_dataclass

    for sec in fields(obj):
        value = getattr(obj, sec.name)
        if is_dataclass(value):
            yield from ((sec.name, f.name) for f in fields(value))


@pytest.mark.parametrize("value", [1e300, -1e300, float("nan"), "abc", [1]])
def test_every_configuration_key_refuses_absurd_values(value):
    """Generic: a key added later is range-checked too, or this test names it."""
    from postcal.config import Config, config_from_mapping

    accepted = []
    for sec, key in _leaves(Config()):
        try:
            config_from_mapping({sec: {key: value}}, source="c.yaml")
        except InputError as exc:
            assert f"{sec}.{key}" in str(exc) and "c.yaml" in str(exc)
        else:
            accepted.append(f"{sec}.{key}")
    assert not accepted


@pytest.mark.parametrize("value", [1e300, -1e300, float("nan"), "abc", [1]])
def test_every_sim_yaml_key_refuses_absurd_values(value):
    from postcal.simulation import SimSpec, spec_from_mapping

    accepted = []
    for sec, key in _leaves(SimSpec()):
        try:
            spec_from_mapping({sec: {key: value}}, source="sim.yaml")
        except InputError as exc:
            assert "sim.yaml" in str(exc)
        else:
            accepted.append(f"{sec}.{key}")
    assert not accepted


@pytest.mark.parametrize("value", [1e300, -1e300, float("nan"), "abc"])
def test_every_camera_file_key_refuses_absurd_values(value):
    from postcal.formation.camera import InteriorOrientation, camera_from_mapping

    accepted = []
    for f in fields(InteriorOrientation):
        if f.name == "source":
            continue
        data = {"focal_length": 152.0, f.name: value}
        try:
            camera_from_mapping(data, "camera.yaml")
        except InputError as exc:
            assert f.name in str(exc) and "camera.yaml" in str(exc)
        else:
            accepted.append(f.name)
    assert not accepted


def test_one_checker_reports_every_unknown_key_of_every_file():
    """postcal.yaml, sim.yaml and camera files: the same checker, every unknown key at once."""
    from postcal.config import config_from_mapping
    from postcal.formation.camera import camera_from_mapping
    from postcal.simulation import spec_from_mapping

    for read, data, words in (
            (config_from_mapping, {"camera": {"focal": 1, "sd": 2}, "cam": {}},
             ["camera.focal", "camera.sd", "section cam"]),
            (spec_from_mapping, {"flight": {"strip": 1}, "points": {"row": 3}, "seeds": 1},
             ["flight.strip", "points.row", "section seeds"]),
            (camera_from_mapping, {"focal": 152, "pp": [0, 0]}, ["key focal", "key pp"])):
        with pytest.raises(InputError) as exc:
            read(data, source="f.yaml")
        assert str(exc.value).startswith("f.yaml: ")
        for w in words:
            assert w in str(exc.value), (w, str(exc.value))
