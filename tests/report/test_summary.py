"""The printed summary: 100 columns for any block size, compact for large blocks, numbers with
the decimals their precision carries, sigma0 always alike, plurals, no nested parentheses."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import pytest
from click.testing import CliRunner

import postcal
from postcal.cli import main
from postcal.cli.wording import FLAGS
from postcal.io.block import block_from_table
from postcal.report.text import COMPACT_STRIPS, WIDTH, decimals, grouped_warnings, render_text, value_sd
from postcal.simulation import BlockSpec, simulate_block

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
TRUE = {"phi1": 3e-4, "kappa1": -2e-4, "phi2": 1.5e-4, "omega2": 2.5e-4, "kappa2": -1.8e-4,
        "pa1": 8.0, "pa2": -5.0, "pa3": 8.0}


def _report(strips: int, **estimation) -> dict:
    spec = BlockSpec(strips=strips, photos=8, relief=20.0, noise=3.0, seed=strips, params=TRUE)
    table, _ = simulate_block(spec)
    block = block_from_table(table.astype({c: str for c in ("strip", "model", "point")}),
                             f"sim{strips}.csv")
    cfg = postcal.config_from_mapping({
        "camera": {"focal_length": spec.focal_length},
        "p_field": {"rows": spec.rows, "x_node": spec.x_node, "y_node": spec.y_node},
        "model": {"sd_xy": 0.014, "sd_z": 0.021}, "estimation": dict(estimation)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return json.loads(json.dumps(postcal.solve(block, cfg, method="direct").to_dict()))


@pytest.fixture(scope="module")
def reports() -> dict[int, dict]:
    return {n: _report(n) for n in (1, 4, 50, 200)}


@pytest.mark.parametrize("strips", [1, 4, 50, 200])
@pytest.mark.parametrize("full", [None, True])
def test_every_line_fits_the_screen(reports, strips, full):
    text = render_text(reports[strips], full)
    long = [line for line in text.splitlines() if len(line) > WIDTH]
    assert not long, long[:3]


def test_compact_summary_for_a_large_block(reports):
    compact = render_text(reports[200]).splitlines()
    full = render_text(reports[200], full=True).splitlines()
    assert len(compact) < 150, len(compact)
    assert len(full) > 200  # every strip in the full one
    strip_rows = [line for line in compact if re.match(r"  S\d+ +\d+ ", line)]
    assert len(strip_rows) <= 2 * 10  # at most 10 flagged strips, in two column blocks
    assert any("fail a test" in line for line in compact)
    # where every strip is: the library names its argument, the command line its flag
    assert "postcal.summary(result, full=True)" in "\n".join(compact)
    assert "--full" in render_text(reports[200], words=FLAGS)
    small = render_text(reports[4]).splitlines()
    assert sum(bool(re.match(r"  S\d+ +\d+ ", line)) for line in small) == 2 * 4  # all strips
    assert COMPACT_STRIPS >= 4


def test_block_wide_strip_list_is_short(reports):
    text = render_text(reports[200])
    line = next(line for line in text.splitlines() if "block-wide from" in line)
    assert len(line) <= WIDTH and ("all 200 strips" in line or "more" in line or len(line) < 90)


def test_sigma0_always_with_three_decimals(reports):
    for strips in (1, 4, 50):
        text = render_text(reports[strips], full=True)
        for m in re.finditer(r"sigma0 a posteriori (\S+)", text):
            assert re.fullmatch(r"\d+\.\d{3}", m.group(1)), m.group(0)
        rows = [line.split() for line in text.splitlines() if re.match(r"  S\d+ +\d+ ", line)]
        for r in rows:
            assert re.fullmatch(r"\d+\.\d{3}|-", r[2]), r


def test_plurals_and_parentheses(reports):
    for strips in (1, 4, 200):
        text = render_text(reports[strips], full=strips < 10)
        assert not re.search(r"\b1 (strips|models|points|tie pairs)\b", text)
        for line in text.splitlines():
            depth = 0
            for ch in line:
                depth += ch == "("
                assert depth <= 1, f"nested parentheses: {line}"
                depth -= ch == ")"
    assert "1 strip," in render_text(reports[1])


def test_value_and_sd_share_the_decimals_of_the_sd():
    assert decimals(0.112) == 2 and decimals(2.44) == 1 and decimals(12.0) == 0
    assert value_sd(19.102, 0.112) == "19.10(0.11)"
    assert value_sd(-8.71, 3.82) == "-8.7(3.8)"
    assert value_sd(1.004, 0.0021) == "1.0040(0.0021)"
    assert value_sd(None, 1.0) == "-"


def test_grouped_warnings():
    ws = [f"strip S{i} is not congruent with the rest (F = {i}.50)" for i in range(1, 5)]
    assert grouped_warnings(ws) == ["4 strips: strip S1 is not congruent with the rest (F = 1.50); "
                                    "the same for S2, S3, S4"]
    assert grouped_warnings(ws[:3]) == ws[:3]
    # "strip *" in the grouping key but no strip named in the warning: listed, not a crash
    odd = ["mainstrip * 1"] * 4
    assert grouped_warnings(odd) == odd


def test_parameter_table_does_not_round_away_the_value(reports):
    text = render_text(reports[4], full=True)
    block = text[text.index("[[Parameters]]"):text.index("[[Correlations]]")]
    for line in block.splitlines()[2:]:
        cells = line.split()
        if line.startswith("     ") or cells[1] == "-":  # a note under a parameter, or no value
            continue
        v, sd = cells[1], cells[2]
        assert len(v.split(".")[-1]) == len(sd.split(".")[-1]) if "." in sd else "." not in v


def test_warnings_printed_once(tmp_path):
    r = CliRunner().invoke(main, ["solve", str(SAMPLES / "strip" / "block.csv"), "--method", "direct", "--config",
                                  str(SAMPLES / "strip" / "postcal.yaml")])
    assert r.exit_code == 0, r.output
    assert "[[Warnings]]" in r.stdout
    first = r.stdout.split("[[Warnings]]")[1].strip().splitlines()[0].strip()
    # the message without the file name (which the header also prints, whatever the clone's path)
    message = first.split("block.csv: ", 1)[-1][:30]
    assert len(message) >= 20
    assert r.output.count(message) == 1  # not also on stderr
    assert "warning" not in r.stderr


def test_full_flag_of_solve(tmp_path):
    spec = BlockSpec(strips=14, photos=5, noise=3.0, params=TRUE)
    table, _ = simulate_block(spec)
    path = tmp_path / "block.csv"
    table.to_csv(path, index=False)
    cfg = tmp_path / "postcal.yaml"
    cfg.write_text(f"camera: {{focal_length: {spec.focal_length}}}\n"
                   f"p_field: {{rows: 3, x_node: {spec.x_node}, y_node: {spec.y_node}}}\n"
                   "model: {sd_xy: 0.014, sd_z: 0.021}\n")
    compact = CliRunner().invoke(main, ["solve", str(path), "--method", "direct", "--config", str(cfg)])
    full = CliRunner().invoke(main, ["solve", str(path), "--method", "direct", "--config", str(cfg), "--full"])
    assert compact.exit_code == 0 and full.exit_code == 0, compact.output + full.output
    assert "only strips that fail a test" in compact.stdout
    assert "only strips that fail a test" not in full.stdout
    assert len(full.stdout.splitlines()) > len(compact.stdout.splitlines())
    assert max(len(line) for line in full.stdout.splitlines()) <= WIDTH


def test_rigorous_summary_fits_and_is_compact_for_many_strips():
    """The default method adds the control note, variance components and the adjustment before
    and after: at 30 strips its summary still fits 100 columns, compact and with --full."""
    from dataclasses import replace

    from postcal import simulation

    spec = simulation.SimSpec(seed=2)
    spec = replace(spec, flight=replace(spec.flight, strips=30, photos=4))
    sim = simulation.simulate(spec)
    block = block_from_table(sim.block, "sim30/block.csv")
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = json.loads(json.dumps(postcal.solve(block, cfg, method="rigorous",
                                                     control=sim.control_points()).to_dict()))
    compact, full = render_text(report), render_text(report, full=True)
    for text in (compact, full):
        long = [line for line in text.splitlines() if len(line) > WIDTH]
        assert not long, long[:3]
    assert "[[Adjustment]]" in compact and "check-point RMSE" in compact
    assert "only strips that fail a test" in compact
    assert len(compact.splitlines()) < len(full.splitlines())
    assert len(compact.splitlines()) < 150


def test_congruency_in_the_words_of_the_test_made():
    """Two of four strips testable: the summary says which, that each against the rest is then
    the overall test, and why nothing was left out (the issue's 'NOT congruent' overall, then
    'congruent' per strip with the same F, then 'block-wide from all 4 strips')."""
    from postcal.report.congruency import congruency_lines
    from postcal.results.report import CongruencyRecord
    from postcal.results.solution import FTest

    failed = FTest(2.127, 7, 100, 0.036, 0.05, False, 0.036)
    why = "cannot determine the common parameter set on its own"
    rec = CongruencyRecord(("phi1", "kappa1"), ("S1", "S2"), {"S3": why, "S4": why}, failed,
                           {"S1": failed, "S2": failed}, (), failed, ("S1", "S2", "S3", "S4"),
                           {"procedure": "holm", "alpha": 0.05, "rounds": 1,
                            "controls": "family-wise error rate (Holm step-down)"})
    text = " ".join(" ".join(congruency_lines(rec, 4, True)).split())
    assert "strips tested: 2 of 4 strips: S1, S2" in text
    assert f"not tested ({why}): S3, S4" in text
    assert "overall F(7, 100) = 2.127, p = 0.036: NOT congruent" in text
    assert "with two strips tested, each against the rest is the overall test" in text
    assert "against the rest: F(" not in text and ": congruent" not in text
    assert ("block-wide from all 4 strips (S3, S4 untested, used as they are): none left out, "
            "the strips fail the overall test, but of two tested neither can be singled out") in text
    # three strips tested, all congruent: each against the rest, and nothing to explain
    ok = FTest(0.5, 7, 150, 0.83, 0.05, True, 1.0)
    rec3 = CongruencyRecord(("phi1",), ("S1", "S2", "S3"), {}, ok, {s: ok for s in "S1 S2 S3".split()},
                            (), ok, ("S1", "S2", "S3"), rec.multiple_testing)
    text3 = " ".join(" ".join(congruency_lines(rec3, 3, True)).split())
    assert "strips tested: all 3 strips" in text3
    assert "strip S2 against the rest: F(7, 150) = 0.500" in text3
    assert text3.endswith("block-wide from all 3 strips")
