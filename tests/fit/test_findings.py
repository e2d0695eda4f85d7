"""What a solve says besides its numbers (postcal.fit.findings, postcal.results.messages): the
diagnostics are typed records on the result, issued as no Python warning, in report.json's
``warnings`` in their order; the notes name settings in the library's words and in the command
line's flags."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
from click.testing import CliRunner

import postcal
from postcal.cli import main
from postcal.cli.wording import FLAGS
from postcal.errors import SETTING_WORDS, InputError, naming, reword
from postcal.results.messages import Diagnostic, Note

ROOT = Path(__file__).resolve().parents[2]
STRIP = ROOT / "samples" / "strip"


@pytest.fixture(scope="module")
def strip() -> tuple[postcal.Block, postcal.SolveResult]:
    block = postcal.read_block(STRIP / "block.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the library issues none
        result = postcal.solve(block, postcal.read_config(STRIP / "postcal.yaml"))
    return block, result


def test_the_diagnostics_are_records_on_the_result(strip):
    block, res = strip
    codes = [d.code for d in res.diagnostics]
    assert codes[0] == "data.single-model-points"  # met first, when the tie pairs are made
    lone = res.diagnostics[0]
    assert len(lone.ids) == res.counts["points_in_one_model"] == 6
    assert set(lone.ids) <= set(block.point_ids.astype(str))
    assert lone.text.startswith(f"{block.source}: 6 model points seen in one model only")
    assert lone.category is postcal.DataWarning
    assert all(d.code.split(".")[0] in ("data", "correlation", "estimability", "congruency",
                                       "blunder") for d in res.diagnostics)
    assert res.to_dict()["warnings"] == [d.text for d in res.diagnostics]
    assert len({d.text for d in res.diagnostics}) == len(res.diagnostics)  # each once


def test_a_diagnostic_has_a_known_kind():
    with pytest.raises(ValueError, match="kind"):
        Diagnostic("loud.noise", "text")
    assert Diagnostic("congruency.strip-rejected", "t", ("S2",)).category is postcal.CongruencyWarning


def test_the_notes_name_the_setting_and_the_command_line_its_flag(strip, tmp_path):
    _, res = strip
    free = next(n for n in res.notes if n.code == "datum.free")
    assert "--" not in free.text and "(no control given)" in free.text
    cli = free.worded(FLAGS)
    assert "datum: free (no --control)" in cli and "(--control control.csv) that fixes" in cli
    assert res.to_dict()["notes"] == [n.text for n in res.notes]
    assert res.to_dict(words=FLAGS)["notes"] == [n.worded(FLAGS) for n in res.notes]
    out = tmp_path / "r.json"
    r = CliRunner().invoke(main, ["solve", str(STRIP / "block.csv"), "--config",
                                  str(STRIP / "postcal.yaml"), "--report", str(out)])
    assert r.exit_code == 0, r.output
    assert cli in json.loads(out.read_text())["notes"]  # report.json of the command: its flags


def test_every_setting_has_the_words_of_the_library_and_of_the_command_line():
    assert set(FLAGS) == set(SETTING_WORDS)
    assert all(w.startswith("--") for w in FLAGS.values())
    assert all("--" not in w for w in SETTING_WORDS.values())
    # only the fields of settings are replaced: a file name with braces stays as it is
    assert reword("{x}.csv: no {control}", FLAGS) == "{x}.csv: no --control"
    assert Note("n", "no {control}").text == "no control given"


def test_an_error_keeps_its_settings_when_the_file_is_named():
    with pytest.raises(InputError) as err, naming("block.csv"):
        raise InputError.with_settings("give the strips ({strips})")
    assert str(err.value) == "block.csv: give the strips (the argument strips, a strips.csv)"
    assert err.value.worded(FLAGS) == "block.csv: give the strips (--strips)"
