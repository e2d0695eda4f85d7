"""The formatting rules of every printed line (docs/cli.md): at most :data:`WIDTH` characters,
a value with the decimals of its sd (:func:`decimals`, :func:`value_sd`), ratios with three
decimals, counts with their noun in the right number (:func:`plural`), ids listed up to
:data:`SHOWN_IDS`; the summary (:mod:`postcal.report.text`) and its sections are written with
them.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping

from ..config import ANGLE_UNITS
from ..core.block import plural as plural  # one rule for the report and the messages

CORRELATION_SHOWN = 0.5
WIDTH = 100  # screen width of every line of a summary
COMPACT_STRIPS = 12  # more strips than this: compact summary unless full
SHOWN_STRIPS = 10  # compact: at most this many flagged strips in the strip table
SHOWN_BLUNDERS = 10  # compact: the worst blunders listed (full: 20)
SHOWN_IDS = 8  # ids listed before "and N more"


def display_scale(unit: str, angle_unit: str) -> tuple[float, str]:
    return (ANGLE_UNITS[angle_unit], angle_unit) if unit == "rad" else (1.0, unit)


def decimals(sd: float | None, digits: int = 2, missing: int = 3, most: int | None = 6) -> int:
    """Decimals that show ``sd`` with ``digits`` significant digits: postcal's one rule for the
    decimals of a value and its sd (the summary, the HTML page, the batch table).

    Two cases:

    - with an sd (finite, > 0): ``digits - 1 - floor(log10(sd))``, at least 0 and at most
      ``most`` (6 on screen; None: no upper limit, as the batch table has it);
    - without an sd (None, 0, negative, NaN or infinite): ``missing`` decimals, 3 on screen (a
      value alone, as sigma0), 6 in the batch table (``missing=6``).

    Parameters
    ----------
    sd : float or None
        A standard deviation (display unit), or the value itself for ``digits`` significant
        digits of it.
    digits : int
        Significant digits of the sd.
    missing : int
        Decimals without an sd.
    most : int or None
        Most decimals with an sd (None: no limit).

    Returns
    -------
    int
        Number of decimals for the sd and for the value it belongs to.
    """
    if sd is None or not math.isfinite(sd) or sd <= 0:
        return missing
    d = max(0, digits - 1 - math.floor(math.log10(sd)))
    return d if most is None else min(most, d)


def value_sd(value: float | None, sd: float | None) -> str:
    """``value(sd)`` with the decimals of the sd (``-`` without a value).

    Parameters
    ----------
    value, sd : float or None
        In the display unit.

    Returns
    -------
    str
        E.g. ``19.10(0.11)``, ``-8.7(3.8)``, ``5.2`` without an sd.
    """
    if value is None:
        return "-"
    d = decimals(sd)
    return f"{value:.{d}f}" + ("" if sd is None else f"({sd:.{d}f})")


def ratio(v: float | None) -> str:
    """sigma0 and other dimensionless ratios: three decimals (``-`` for None)."""
    return "-" if v is None else f"{v:.3f}"


def id_list(ids: list[str], shown: int = SHOWN_IDS) -> str:
    """At most ``shown`` ids, then ``and N more``."""
    ids = [str(i) for i in ids]
    if len(ids) <= shown:
        return ", ".join(ids)
    return ", ".join(ids[:shown]) + f" and {len(ids) - shown} more"


def wrap(text: str, indent: str = "  ", hang: str = "    ") -> list[str]:
    """One logical line wrapped to :data:`WIDTH` (continuation lines indented further)."""
    return textwrap.wrap(text, WIDTH, initial_indent=indent, subsequent_indent=hang,
                         break_on_hyphens=False, break_long_words=True) or [indent]


def number(v: float | None, width: int = 10, digits: int = 3) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:>{width}.{digits}f}"


def xyz_mm(d: Mapping[str, float]) -> str:
    return "  ".join(f"{k} {1000 * v:8.1f}" for k, v in d.items())


def in_brackets(text: str) -> str:
    """A note to be put in parentheses: its own parentheses become commas."""
    return text.replace(" (", ", ").replace("(", "").replace(")", "")


def pack(cells: list[str], sep: str = ";  ", indent: str = "  ") -> list[str]:
    """Cells joined by ``sep`` into lines of at most :data:`WIDTH`, never breaking a cell."""
    lines, cur = [], ""
    for c in cells:
        if cur and len(indent) + len(cur) + len(sep) + len(c) > WIDTH:
            lines.append(indent + cur)
            cur = c
        else:
            cur = c if not cur else cur + sep + c
    return lines + ([indent + cur] if cur else [])
