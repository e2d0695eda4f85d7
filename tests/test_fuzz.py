"""Fuzz test (issue 15): mutated blocks, controls and configurations through the CLI in-process.

Every mutant must end with exit 0, 2 (a message about the input) or 1 (a stated computational
reason), never a traceback; a failed run writes no output and no temporary; the inputs are
byte-identical afterwards.  Hypothesis is seeded and derandomized: the same mutants every run.
"""

from __future__ import annotations

import collections
import os
import shutil
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from postcal.cli import main

SAMPLES = Path(__file__).resolve().parent.parent / "samples"
BLOCK = (SAMPLES / "strip" / "block.csv").read_bytes()
# image_sd 0: no variance-component iterations, a rigorous solve in a fifth of the time
CONFIG = (SAMPLES / "strip" / "postcal.yaml").read_bytes().replace(
    b"camera:\n", b"camera:\n  image_sd: 0\n", 1)
CONTROL = (b"point,x,y,z,sx,sy,sz\n"
           b"T000_-01,0.58,-900.05,-0.03,0.05,0.05,0.05\n"
           b"T000_+01,0.32,899.76,0.36,0.05,0.05,0.05\n"
           b"T009_+00,8281.7,-0.2,0.3,,,0.05\n"
           b"T005_+00,4600.0,0.1,0.2,0.05,0.05,0.05\n")
N_MUTANTS = int(os.environ.get("POSTCAL_FUZZ_EXAMPLES", "600"))  # more on demand
OUTCOMES: collections.Counter = collections.Counter()
STARTED: list[float] = []

NUMBERS = ["0", "-0", "1e-300", "-1e-300", "1e-9", "1e12", "-1e12", "1e99", "1e100", "9e307",
           "1e309", "-1e309", "nan", "NaN", "inf", "-inf", "", " ", "abc", "1,5", "0x10", "1e",
           "--1", "+5", "3.0", "1e7", "-5e7", "123456.789", "2147483648", "\"1\"", "'", "\u00e9"]
CONFIG_VALUES = ["0", "-1", "1e-300", "1e300", "1e-9", ".nan", ".inf", "-.inf", "3.0", "5", "4",
                 "true", "null", "~", "abc", "[1, 2]", "{a: 1}", "''", "1e-8", "152", "0.5",
                 "-152", "1000000", "&a 1", "*a", "[", "auto", "all", "phi1,kappa1"]
CONFIG_KEYS = ["camera.focal_length", "p_field.rows", "p_field.x_node", "p_field.y_node",
               "estimation.pairs", "estimation.params", "estimation.sd_xy", "estimation.sd_z",
               "estimation.rank_tolerance", "estimation.alpha", "estimation.snooping_alpha",
               "estimation.robust", "estimation.snooping", "camera.image_sd", "model.sd_xy", "model.sd_z",
               "estimation.correlation_warning", "estimation.block_from",
               "estimation.correct_with", "adjustment.sd_xy", "adjustment.sd_z",
               "adjustment.control_sd_xy", "adjustment.max_iterations", "adjustment.tolerance",
               "model.y_convention", "display.angle_unit", "camera.nonsense", "nonsense.key"]


def _rows(data: bytes) -> list[list[str]]:
    return [line.split(",") for line in data.decode().splitlines()]


def _join(rows: list[list[str]]) -> bytes:
    return ("\n".join(",".join(r) for r in rows) + "\n").encode("utf-8", "surrogateescape")


@st.composite
def csv_mutant(draw, data: bytes) -> bytes:
    """A CSV file with one or a few mutations of cells, rows, columns or bytes."""
    rows = _rows(data)
    for _ in range(draw(st.integers(1, 3))):
        n, width = len(rows), len(rows[0])
        kind = draw(st.sampled_from(["cell", "cell", "cell", "offset", "drop_row", "dup_row",
                                     "swap_rows", "drop_col", "extra_col", "blank", "model_same",
                                     "bytes", "truncate", "crlf", "bom", "header", "id"]))
        r = draw(st.integers(1, n - 1)) if n > 1 else 0
        c = draw(st.integers(0, width - 1))
        if kind == "cell" and c < len(rows[r]):
            rows[r][c] = draw(st.sampled_from(NUMBERS))
        elif kind == "offset" and width > 6 and len(rows[r]) > 6:
            c = draw(st.integers(4, 6)) if "kind" in rows[0] else draw(st.integers(1, 3))
            try:
                v = float(rows[r][c])
            except ValueError:
                continue
            rows[r][c] = repr(v + draw(st.sampled_from([1e2, 1e4, -1e4, 1e5, 1e6, -1e7, 5e7])))
        elif kind == "drop_row" and n > 2:
            del rows[r]
        elif kind == "dup_row":
            rows.insert(r, list(rows[r]))
        elif kind == "swap_rows" and n > 2:
            r2 = draw(st.integers(1, n - 1))
            rows[r], rows[r2] = rows[r2], rows[r]
        elif kind == "drop_col":
            for row in rows:
                if c < len(row):
                    del row[c]
        elif kind == "extra_col":
            for i, row in enumerate(rows):
                row.append("extra" if i == 0 else draw(st.sampled_from(NUMBERS)))
        elif kind == "blank":
            rows.insert(r, [""])
        elif kind == "model_same" and "model" in rows[0] and "kind" in rows[0]:
            mi, ki = rows[0].index("model"), rows[0].index("kind")
            model = rows[r][mi] if mi < len(rows[r]) else ""
            for row in rows[1:]:
                if len(row) == width and row[mi] == model and row[ki] != "pc":
                    row[4:7] = ["100.0", "200.0", "3.0"]
        elif kind == "bytes":
            raw = bytearray(_join(rows))
            pos = draw(st.integers(0, len(raw) - 1))
            raw[pos:pos + 1] = draw(st.sampled_from([b"\xff", b"\x00", b"\r", b"\n", b'"', b";",
                                                     b"\xe9", b"", b",,"]))
            return bytes(raw)
        elif kind == "truncate":
            raw = _join(rows)
            return raw[:draw(st.integers(0, len(raw)))]
        elif kind == "crlf":
            return _join(rows).replace(b"\n", draw(st.sampled_from([b"\r\n", b"\r"])))
        elif kind == "bom":
            return b"\xef\xbb\xbf" + _join(rows)
        elif kind == "header":
            rows[0][c] = draw(st.sampled_from(["X", "x", "point", "", "sx", "kind", "strip "]))
        elif kind == "id" and c < len(rows[r]):
            rows[r][c] = draw(st.sampled_from(["", " ", "S1", "S2", "S1M01", "T000_+00", "pc",
                                               "control", "check", "tie"]))
    return _join(rows)


@st.composite
def config_mutant(draw) -> bytes:
    """postcal.yaml with keys set to odd values, unknown keys, duplicates or broken syntax."""
    sections = {sec: {k: str(v) for k, v in keys.items()}
                for sec, keys in yaml.safe_load(CONFIG).items()}
    tail = ""
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["set", "set", "set", "dup", "garbage"]))
        if how == "garbage":
            tail += draw(st.sampled_from(["\n: :", "\n\t- x", "\ncamera: [", "\n%YAML 9",
                                          "\nx: &a [1]\ny: *a", "\n" + "[" * 200]))
            continue
        sec, name = draw(st.sampled_from(CONFIG_KEYS)).split(".")
        value = draw(st.sampled_from(CONFIG_VALUES))
        if how == "dup":
            tail += f"\n{sec}:\n  {name}: {value}\n"
        else:
            sections.setdefault(sec, {})[name] = value
    text = "".join(f"{sec}:\n" + "".join(f"  {k}: {v}\n" for k, v in keys.items())
                   for sec, keys in sections.items())
    return (text + tail).encode("utf-8")


COMMANDS = ["solve", "solve", "rigorous", "adjust"]  # the rigorous solve is the slowest


class Mutant(tuple):
    """(command, block, control, config) with a short repr: the command and the changed lines."""

    def __repr__(self) -> str:
        parts = [self[0]]
        for name, new, old in zip(("block", "control", "config"), self[1:], (BLOCK, CONTROL, CONFIG)):
            if new != old:
                a, b = old.splitlines(), new.splitlines()
                diff = [f"{i + 1}: {b[i]!r}" for i in range(len(b)) if i >= len(a) or a[i] != b[i]]
                parts.append(f"{name} ({len(a)} -> {len(b)} lines) " + "; ".join(diff[:4]))
        return "Mutant(" + " | ".join(parts) + ")"


@st.composite
def case(draw) -> Mutant:
    target = draw(st.sampled_from(["block", "block", "control", "config", "config"]))
    block = draw(csv_mutant(BLOCK)) if target == "block" else BLOCK
    control = draw(csv_mutant(CONTROL)) if target == "control" else CONTROL
    config = draw(config_mutant()) if target == "config" else CONFIG
    command = draw(st.sampled_from(COMMANDS))
    return Mutant((command, block, control, config))


def _args(command: str, d: Path) -> list[str]:
    common = [str(d / "block.csv")]
    if command == "solve":
        return ["solve", *common, "--method", "direct", "--config", str(d / "postcal.yaml"), "-o",
                str(d / "o.csv"), "--report", str(d / "r.json")]
    if command == "rigorous":
        return ["solve", *common, "--config", str(d / "postcal.yaml"), "--method", "rigorous",
                "--control", str(d / "control.csv"), "-o", str(d / "o.csv"), "--report",
                str(d / "r.json"), "--points", str(d / "p.csv")]
    return ["adjust", *common, "--config", str(d / "postcal.yaml"), "--control",
            str(d / "control.csv"), "-o", str(d / "o.csv"), "--report", str(d / "r.json"),
            "--points", str(d / "p.csv")]


@seed(20261215)
@settings(max_examples=N_MUTANTS, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(case())
def test_mutants_never_crash_and_never_lose_data(mutant):
    if not STARTED:
        STARTED.append(time.perf_counter())
    command, block, control, config = mutant
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    try:
        inputs = {"block.csv": block, "control.csv": control, "postcal.yaml": config}
        for name, data in inputs.items():
            (d / name).write_bytes(data)
        r = CliRunner().invoke(main, _args(command, d))
        crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
        assert not crashed, f"traceback: {r.exception!r}\n{r.output}"
        assert r.exit_code in (0, 1, 2), r.output
        assert "Traceback" not in r.output, r.output
        if r.exit_code:
            assert any(line.startswith("postcal: ") for line in r.output.splitlines()), r.output
            assert "numerically" not in r.output, r.output  # the last-resort guard was needed
        for name, data in inputs.items():
            assert (d / name).read_bytes() == data, f"{name} changed"
        outputs = {p.name for p in d.iterdir()} - set(inputs)
        if r.exit_code:
            assert not outputs, f"failed run left {outputs}: {r.output}"
        else:
            assert outputs == {"o.csv", "r.json"} | ({"p.csv"} if command != "solve" else set())
        OUTCOMES[(command, r.exit_code)] += 1
    finally:
        shutil.rmtree(d, ignore_errors=True)


SIM_BASE = {"flight": {"strips": 2, "photos": 4}, "points": {"rows": 3}, "seed": 5}
SIM_KEYS = ["flight.strips", "flight.photos", "flight.focal_length", "flight.format",
            "flight.height", "flight.forward_overlap", "flight.side_overlap", "flight.azimuth",
            "flight.alternate", "flight.attitude_sd", "flight.position_sd", "flight.origin",
            "points.rows", "points.pass_points", "points.relief", "points.control",
            "points.control_every", "points.height_only", "points.check_every", "errors.noise",
            "errors.blunder_share", "errors.blunder_size", "errors.p", "errors.v", "errors.radial",
            "errors.affine_scale", "errors.affine_shear", "formation.y_convention",
            "formation.model_sd_xy", "formation.model_sd_z", "formation.control_sd",
            "formation.ro_bias", "flight.nonsense", "seed"]
SIM_VALUES = CONFIG_VALUES + ["1", "2", "0.6", "0.3", "1e5", "100000", "0.0001", "1e4", "-1e-300",
                              "[1, 2, 3]", "[[1, 2, 3], [1, 2, 3], [1, 2, 3]]", "[[1, 2], [3]]",
                              "[500000, 5200000, 400]", "[1e300, 0, 0]", "ends", "perimeter",
                              "[1, 2, 3, 4, 5]", "[1e9, 0, 0, 0, 0]", "mean"]


@st.composite
def sim_mutant(draw) -> str:
    sections = {k: dict(v) if isinstance(v, dict) else v for k, v in SIM_BASE.items()}
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(SIM_KEYS))
        value = draw(st.sampled_from(SIM_VALUES))
        if key == "seed":
            sections["seed"] = value
        else:
            sec, name = key.split(".")
            sections.setdefault(sec, {})[name] = value
    return "".join(f"{sec}: {keys}\n" if not isinstance(keys, dict) else
                   f"{sec}:\n" + "".join(f"  {k}: {v}\n" for k, v in keys.items())
                   for sec, keys in sections.items())


@seed(20261216)
@settings(max_examples=N_MUTANTS // 4, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(sim_mutant())
def test_sim_yaml_mutants_never_crash(text):
    if not STARTED:
        STARTED.append(time.perf_counter())
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    try:
        (d / "sim.yaml").write_text(text)
        r = CliRunner().invoke(main, ["simulate", "--config", str(d / "sim.yaml"), "--out",
                                      str(d / "out")])
        crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
        assert not crashed, f"traceback: {r.exception!r}\n{r.output}"
        assert r.exit_code in (0, 1, 2) and "Traceback" not in r.output, r.output
        assert (d / "sim.yaml").read_text() == text
        if r.exit_code:
            assert any(line.startswith("postcal: ") for line in r.output.splitlines()), r.output
            assert "numerically" not in r.output, r.output
            assert not (d / "out").exists(), r.output
        OUTCOMES[("simulate", r.exit_code)] += 1
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_fuzz_figures():
    """Run after the fuzz test: enough mutants, in time, and a mix of outcomes."""
    total = sum(OUTCOMES.values())
    if total == 0:
        pytest.skip("the fuzz test did not run in this session")
    seconds = time.perf_counter() - STARTED[0]
    print(f"\nfuzz: {total} mutants in {seconds:.1f} s: "
          + ", ".join(f"{c} exit {e}: {n}" for (c, e), n in sorted(OUTCOMES.items())))
    assert total >= 500 + N_MUTANTS // 4 - 100  # (hypothesis may stop early on duplicates)
    assert seconds < 120 * max(1.0, total / 600)  # two minutes for the default 600
    exits = collections.Counter(e for (_, e), n in OUTCOMES.items() for _ in range(n))
    assert exits[0] > 0 and exits[2] > 0  # the mutants reach the solvers and the checks
