"""Issues 15 and 17: bad inputs are messages (exit 2) or stated computational failures (exit 1),
never tracebacks; configuration files are read strictly; outputs never destroy inputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

import postcal
from postcal.cli import main
from postcal.errors import InputError

SAMPLES = Path(__file__).resolve().parent.parent / "samples"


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
    (work / "c.yaml").write_text("estimation:\n  sd_xy: 1e-2\n")
    assert postcal.read_config(work / "c.yaml").estimation.sd_xy == 0.01


def test_yaml_duplicate_key(work):
    (work / "c.yaml").write_text("camera:\n  focal_length: 152\ncamera:\n  focal_length: 153\n")
    r = run("solve", work / "block.csv", "--config", work / "c.yaml")
    assert_message(r, 2, "c.yaml", "duplicate key 'camera'", "line 3")
    assert "<unicode string>" not in r.output


def test_every_unknown_key_is_reported(work):
    (work / "c.yaml").write_text("camera:\n  focal_length: 152\n  foo: 1\n  bar: 2\nbaz: {}\n")
    r = run("solve", work / "block.csv", "--config", work / "c.yaml")
    assert_message(r, 2, "c.yaml", "camera.'foo'", "camera.'bar'", "'baz'")


@pytest.mark.parametrize("text, words", [
    ("p_field:\n  rows: 3.0\n", ["p_field.rows", "3 or 5"]),
    ("p_field:\n  x_node: 1e-9\n", ["p_field.x_node", "between 1 and 1000 mm"]),
    ("camera:\n  focal_length: 1e-9\n", ["camera.focal_length", "between 1 and 5000 mm"]),
    ("estimation:\n  sd_xy: 1.0e-300\n", ["estimation.sd_xy", "between"]),
    ("adjustment:\n  sd_z: 1e300\n", ["adjustment.sd_z", "between"]),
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
