"""The solver record of report.json (postcal.linalg.factors, records.SolverRecord) and the progress
lines (postcal.progress)."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import pytest
import scipy.sparse as sp

import postcal
from postcal import progress
from postcal.linalg.factors import record_factorisation, recording
from postcal.linalg.sparse import factorize
from postcal.results.records import SolverRecord

ROOT = Path(__file__).resolve().parents[2]


def test_the_record_counts_every_factorisation_of_an_adjustment() -> None:
    block = postcal.read_block(ROOT / "samples/strip/block.csv")
    cfg = postcal.read_config(ROOT / "samples/strip/postcal.yaml")
    with recording() as log:
        res = postcal.adjust_block(block, None, cfg)
    rec = log.record()
    # one factorisation per full Gauss-Newton step (the last one's serves the statistics; a
    # plain adjustment's last step may be a simplified one, solved with the factor it has)
    assert res.iterations - 1 <= rec.factorisations <= res.iterations and rec.factorisations >= 2
    # 7 unknowns per model, less the 7 of the first model held by the free datum
    assert rec.peak_unknowns == 7 * block.n_models - 7
    assert rec.method in ("banded", "superlu", "cholmod")
    assert rec.library and rec.ordering
    if rec.method == "banded":
        assert rec.bandwidth is not None and 0 < rec.bandwidth < rec.peak_unknowns
    # nothing is counted outside a recording
    record_factorisation(factorize(sp.identity(3, format="csc")))
    assert log.record().factorisations == rec.factorisations


def test_the_record_reads_back_and_says_what_ran() -> None:
    rec = SolverRecord("LAPACK dpbtrf", "banded", "Cuthill-McKee", 9, 59993, 323)
    assert SolverRecord.from_dict(rec.to_dict()) == rec
    line = rec.summary()
    assert "9 factorisations" in line and "59,993 unknowns" in line and "band 323" in line
    none = SolverRecord.from_dict({"library": None, "method": None, "ordering": None,
                                   "factorisations": 0, "peak_unknowns": 0})
    assert "no model system" in none.summary()




class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def switch() -> Iterator[None]:
    yield
    progress.enable(False)  # as a library call has it


def _terminal(monkeypatch: pytest.MonkeyPatch) -> _Terminal:
    # in the test itself: pytest puts its own capture back on sys.stderr after the fixtures
    err = _Terminal()
    monkeypatch.setattr("sys.stderr", err)
    return err


def test_progress_is_one_line_on_a_terminal_and_cleared(switch: None,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _terminal(monkeypatch)
    progress.enable(True)
    with progress.stage("adjustment of 5,000 models", large=True) as say:
        say("iteration 1")
        say("iteration 2")
    out = terminal.getvalue()
    assert out.startswith("\rpostcal: adjustment of 5,000 models: iteration 1")
    assert "\rpostcal: adjustment of 5,000 models: iteration 2" in out
    assert "\n" not in out and out.endswith("\r")  # rewritten in place, cleared at the end


def test_progress_is_silent_when_off_small_or_not_a_terminal(switch: None,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _terminal(monkeypatch)
    progress.enable(False)  # -q, batch, or a library call
    with progress.stage("x", large=True) as say:
        say("y")
    progress.enable(True)
    with progress.stage("x") as say:  # a short stage of a small block
        say("y")
    assert terminal.getvalue() == ""
    monkeypatch.setattr("sys.stderr", io.StringIO())  # a file or a pipe
    assert not progress.enabled()
