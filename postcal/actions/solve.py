"""The solve action, once for ``postcal solve`` and ``postcal batch``: read a block (and its
control), solve it, correct it, write its outputs.

:func:`run` reads, solves (:func:`postcal.fit.solve.solve`: its diagnostics on the result, said
once by the caller, in the summary and the report) and corrects
(:func:`postcal.core.correction.corrected_table`: the rows of rejected tie pairs and rows outside
their model written uncorrected and flagged), giving a :class:`Corrected` block;
:func:`write_outputs` writes what was asked for: the corrected block, the JSON report (with the
figure data computed from the result, :func:`postcal.report.figure_data.report_figures`, and
the count of uncorrected rows), the adjusted points and the figures.  How a file or folder
reaches its place is the caller's: the command writes through its output plan, the batch
replaces each output atomically.

The solver and the JSON writer are looked up on their modules at each call
(``fit_solve.solve``, ``writers.write_json``): tests replace them there to make a block fail.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from ..config import Config
from ..core.block import FOCAL_LENGTH_COLUMN, KINDS, Block, Control
from ..core.correction import FLAG_COLUMN, corrected_table, flag_counts
from ..errors import InputError, naming
from ..fit import solve as fit_solve
from ..io import writers
from ..io.block import read_block
from ..io.configfile import read_config
from ..io.control import read_control
from ..report.figure_data import report_figures
from ..report.figures import write_report
from ..report.text import render_text
from ..results.adjust_result import AdjustResult
from ..results.solve_result import SolveResult

if TYPE_CHECKING:  # the tables' types: the direct path imports no pandas (0.5 s of a run)
    import pandas as pd
    import pyarrow as pa

PathLike = str | os.PathLike[str]
Source = PathLike | IO[str]
# put(target, write): write the output at ``target`` by calling ``write`` with the path to
# write to (the target itself, or a temporary path the caller moves into place)
Put = Callable[[PathLike, Callable[[PathLike], Any]], None]


def read_settings(paths: Sequence[PathLike | None] = (),
                  overrides: dict[str, dict[str, Any]] | None = None) -> Config:
    """The configuration: the files in order, each overlaid on the ones before (None: none),
    then ``overrides`` (sections of keys, as the command-line options give them)."""
    cfg = Config()
    for path in paths:
        cfg = read_config(path, base=cfg)
    return cfg.with_overrides(**overrides) if overrides else cfg


@dataclass(frozen=True)
class Corrected:
    """A block solved and corrected: the block, the result of the solve, the corrected table."""

    block: Block
    result: SolveResult
    corrected: pa.Table  # the input rows corrected (block.csv schema plus dx, dy, dz, flag)
    uncorrected: dict[str, int]  # rows written uncorrected, by reason
    # how the report and the summary name settings (None: the library's words; the command
    # line gives its flags)
    words: Mapping[str, str] | None = None

    @cached_property
    def _document(self) -> dict[str, Any]:
        """The report with its figure data, made once for report.json and the summary (1 s at
        1,000,000 models)."""
        return self.result.to_dict(report_figures(self.block, self.result), self.words)

    def report(self, figures: bool = True) -> dict[str, Any]:
        """The JSON report (report.json), with the figure data computed from the result
        (``figures`` False: ``figures`` null, what a summary reads; the report made for
        report.json, where it was, without its figure data)."""
        if figures:
            doc = self._document
        elif "_document" in self.__dict__:
            doc = dict(self._document, figures=None)
        else:
            doc = self.result.to_dict(None, self.words)
        return dict(doc, uncorrected_rows=self.uncorrected)

    def summary(self, full: bool | None = None, corrected_file: str | None = None) -> str:
        """The printed summary, with the rows left uncorrected (``corrected_file``: the file that
        flags them, where one is written)."""
        return render_text(self.report(figures=False), full, self.words, corrected_file)


def with_recorded_camera(cfg: Config, block: Block) -> Config:
    """``cfg`` with the camera constant that ``block`` records (the column
    :data:`~postcal.core.block.FOCAL_LENGTH_COLUMN` of postcal form) where it gives none; an
    InputError where it gives another one (the models were formed with the recorded one)."""
    recorded = block.recorded_focal_length()
    if recorded is None:
        return cfg
    given = cfg.camera.focal_length
    if given is None:
        return cfg.with_overrides(camera={"focal_length": recorded})
    if abs(given - recorded) > 1e-9 * recorded:
        raise InputError.with_settings(
            f"{block.source}: its models were formed with the camera constant {recorded:g} mm "
            f"(column {FOCAL_LENGTH_COLUMN}, the record of postcal form), but the focal length "
            f"given is {given:g} mm; give {recorded:g} mm or none (camera.focal_length, "
            "{focal_length})")
    return cfg


def read_inputs(block: Source, control: Source | None = None) -> tuple[Block, Control | None]:
    """The block and its control (None without one), read and validated: the files before any
    setting is checked, so that a missing file is the first thing named."""
    data = read_block(block)
    return data, (read_control(control, data) if control is not None else None)


def run(block: Source | Block, cfg: Config, method: str = "rigorous",
        control: Source | Control | None = None, unconverged: bool = False,
        words: Mapping[str, str] | None = None) -> Corrected:
    """Read ``block`` and ``control`` (rigorous method; either may be read already,
    :func:`read_inputs`), solve and correct the block.  The camera constant is the
    configuration's, or the one the block records (:func:`with_recorded_camera`).  Errors of
    the computation name the block file; an adjustment that did not converge is one
    (``unconverged``: solved and corrected anyway, marked in the report).  ``words``: how the
    report and the summary name settings (:func:`postcal.errors.reword`)."""
    data = block if isinstance(block, Block) else read_block(block)
    cfg = with_recorded_camera(cfg, data)
    ctrl = control if isinstance(control, Control) or control is None else \
        read_control(control, data)
    with naming(data.source):
        result = fit_solve.solve(data, cfg, method=method, control=ctrl,
                                 **({"unconverged": True} if unconverged else {}))
    corrected = corrected_table(data, result.corrections, result.blunders)
    return Corrected(data, result, corrected, flag_counts(corrected.column(FLAG_COLUMN)),
                     words)


def points_table(block: Block, result: AdjustResult) -> pd.DataFrame:
    """The adjusted points (point, kind, models, x, y, z)."""
    import pandas as pd  # the rigorous method's output only

    kind = pd.Series(block.kind).groupby(block.row_point).max().to_numpy()
    table: pd.DataFrame = pd.DataFrame({"point": result.point_ids, "kind": [KINDS[k] for k in kind],
                                        "models": result.n_models, "x": result.points[:, 0],
                                        "y": result.points[:, 1], "z": result.points[:, 2]})
    return table


def _in_place(target: PathLike, write: Callable[[PathLike], Any]) -> None:
    write(target)


def write_outputs(done: Corrected, corrected: PathLike | None = None,
                  report: PathLike | None = None, points: PathLike | None = None,
                  figures: PathLike | None = None, put_file: Put = _in_place,
                  put_folder: Put = _in_place) -> Path | None:
    """Write the outputs asked for, in this order: the corrected block, the report, the points
    (rigorous method: after correction and re-adjustment), the figures with report.html.
    Returns the path of report.html (None without ``figures``)."""
    if corrected is not None:
        put_file(corrected, lambda p: writers.write_csv(p, done.corrected))
    doc = done.report() if report is not None or figures is not None else {}
    if report is not None:
        put_file(report, lambda p: writers.write_json(p, doc))
    if points is not None:
        after = done.result.adjustment_after
        if after is None:
            raise ValueError("the adjusted points need the rigorous method")
        put_file(points, lambda p: writers.write_csv(p, points_table(done.block, after)))
    if figures is None:
        return None
    pages: list[Path] = []
    put_folder(figures, lambda p: pages.append(write_report(doc, Path(p), words=done.words)[0]))
    return Path(figures) / pages[0].name
