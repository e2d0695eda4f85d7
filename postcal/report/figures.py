"""Figures and the HTML page of ``postcal report``, drawn from the JSON report alone.

:func:`render` lists the figures of a report and has them drawn (:mod:`postcal.report.plots`,
by the workers of :mod:`postcal.report.pool`); :func:`write_report` writes them and the page
(:mod:`postcal.report.html`).
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from ..errors import InputError
from ..io.atomic import atomic_write
from ..results.records import SolutionRecord
from .html import html_page
from .plots import (
    Figure,
    check_points,
    correlations,
    deformation,
    histograms,
    parameters,
    require_matplotlib,
    vectors,
)
from .pool import draw_all
from .text import strip_flags

if TYPE_CHECKING:
    from .plots import Drawing

MAX_STRIP_FIGURES = 6  # per-strip figures by default: the worst flagged strips only


def render(report: dict[str, Any], out_dir: str | Path, per_strip: bool | None = None,
           progress: Callable[[int, int, str], None] | None = None) -> list[Figure]:
    """The figures of a report as PNG files in ``out_dir``.

    Parameters
    ----------
    report : dict
        A solve report mapping.
    out_dir : str or Path
        An existing folder.
    per_strip : bool or None
        True: the per-strip figures of every strip; None (default): only of the strips that fail
        a test, the worst :data:`MAX_STRIP_FIGURES`; False: none.
    progress : callable or None
        Called with (done, total, name) after each figure.

    Returns
    -------
    list of Figure
    """
    plt = require_matplotlib()
    out = Path(out_dir)
    if per_strip:
        strips = list(report["strips"])
    elif per_strip is None:
        strips = list(strip_flags(report))[:MAX_STRIP_FIGURES]
    else:
        strips = []
    jobs: list[tuple[str, str, Callable[[], Drawing]]]
    jobs = [("histograms_block.png", "Junction discrepancies, block, before and after the "
             "correction with their RMS", lambda: histograms(report))]
    jobs += [("vectors_before.png", "Discrepancies before correction (the scales of after)",
              lambda: vectors(report, "before")),
             ("vectors_after.png", "Discrepancies after correction (the scales of before)",
              lambda: vectors(report, "after")),
             ("deformation_block.png", "Deformation of one model, block-wide: as estimated, and "
              "what survives each model's best-fitting similarity", lambda: deformation(report)),
             ("parameters.png", "Parameters per strip and block-wide", lambda: parameters(report)),
             ("correlations.png", "Correlations", lambda: correlations(report))]
    if "adjustment" in report and report["adjustment"]["before"]["check_points"]["errors"]:
        jobs.append(("check_points.png", "Check-point errors", lambda: check_points(report)))
    if "adjustment" in report and report["adjustment"]["after"].get("control_residuals"):
        jobs.append(("control_points.png", "Control-point residuals",
                     lambda: check_points(report, "control")))
    names = strip_file_names(list(report["strips"]))
    for s in strips:
        jobs.append((f"histograms_strip_{names[s]}.png", f"Junction discrepancies, strip {s}",
                     functools.partial(histograms, report, s)))
        if SolutionRecord.from_dict(report["strips"][s]).unknowns:
            jobs.append((f"deformation_strip_{names[s]}.png", f"Deformation of one model, strip {s}: "
                         "as estimated, and what survives each model's similarity",
                         functools.partial(deformation, report, s)))
    figures = []
    drawn = draw_all((out / name, make) for name, _, make in jobs)
    try:
        for i, data in enumerate(drawn):
            name, caption, _ = jobs[i]
            figures.append(Figure(name, caption, data))
            if progress is not None:
                progress(i + 1, len(jobs), name)
    finally:
        drawn.close()  # a figure that failed: the workers end now
    plt.close("all")
    return figures


def strip_file_names(strips: list[str]) -> dict[str, str]:
    """The part of a per-strip figure's file name for each strip id: unique and safe.

    The id itself when it is plain ASCII (letters, digits, ``-``, ``_``, at most 40 characters)
    and no other id has it in any case (case-insensitive file systems); otherwise a slug of
    the id and the first 8 hexadecimal digits of its SHA-256, so that ``A/B``, ``A_B`` and
    ``A B`` draw three files (``A_B``, ``A_B-<hash>``, ``A_B-<hash>``).
    """
    out: dict[str, str] = {}
    used: set[str] = set()
    slugs = [_slug(s) for s in strips]
    plain = {s: slug == str(s) and 0 < len(slug) <= 40 for s, slug in zip(strips, slugs)}
    folded = [str(s).lower() for s in strips if plain[s]]
    plain = {s: p and folded.count(str(s).lower()) == 1 for s, p in plain.items()}  # S1 and s1
    for s in strips:  # the plain ids first: they keep their names whatever the order
        if plain[s]:
            out[s] = str(s)
            used.add(str(s).lower())
    for s, slug in zip(strips, slugs):
        if s in out:
            continue
        name = f"{slug[:40]}-{hashlib.sha256(str(s).encode('utf-8')).hexdigest()[:8]}"
        k = 2
        while name.lower() in used:  # a plain id that happens to look like a hashed name
            name = f"{name}-{k}"
            k += 1
        used.add(name.lower())
        out[s] = name
    return out


def _slug(s: str) -> str:
    return "".join(c if c.isascii() and (c.isalnum() or c in "-_") else "_" for c in str(s))


def write_report(report: dict[str, Any], out_dir: str | Path, per_strip: bool | None = None,
                 progress: Callable[[int, int, str], None] | None = None,
                 words: Mapping[str, str] | None = None) -> tuple[Path, list[Figure]]:
    """Figures and report.html in ``out_dir`` (created); see :func:`render` (``words``: how
    the page's summary names settings, :func:`postcal.report.html.html_page`)."""
    out = Path(out_dir)
    if not report.get("figures"):
        raise InputError("the report holds no figure data (it was written by an older postcal); "
                         "solve the block again")
    out.mkdir(parents=True, exist_ok=True)
    figures = render(report, out, per_strip, progress)
    page = html_page(report, figures, out, words)
    def write(h: IO[bytes]) -> None:
        h.write(page.encode("utf-8"))

    atomic_write(out / "report.html", write)
    return out / "report.html", figures

def png_size(data: bytes) -> tuple[int, int]:
    """Width and height of a PNG from its IHDR chunk (ValueError if it is not a PNG)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise ValueError("not a PNG file")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


__all__ = ["render", "write_report", "png_size", "strip_file_names", "MAX_STRIP_FIGURES"]
