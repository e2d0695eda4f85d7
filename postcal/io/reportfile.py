"""Reading a report.json for ``postcal report``: every check before a figure is drawn.

1. The size: a file larger than :data:`MAX_BYTES`, or stdin that passes it while being read, is
   refused (``/dev/zero`` on stdin is refused after its first 64 KiB).
2. UTF-8 JSON (no NaN or Infinity), nested at most :data:`postcal.io.schemacheck.MAX_DEPTH` levels
   (measured without recursion; the parser's own recursion limit is a message too).
3. The shipped JSON Schema (postcal/schema/report.schema.json), with the small validator of
   :mod:`postcal.io.schemacheck` (no runtime dependency): a dropped or retyped field is a message
   naming the file and the JSON path (``$.figures.pairs.x[3]``).
4. What a schema cannot say: every number finite and below 1e100 in magnitude, every integer
   within 2^53, the series the
   figures draw side by side of equal lengths, a correlation matrix square and as large as its
   names, histogram bins increasing, the model height of the figures given.

Every problem is an :class:`~postcal.errors.InputError`: exit status 2, never a traceback.
"""

from __future__ import annotations

import json
import sys
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import InputError, printable
from .inputcheck import not_a_file, read_bounded
from .schemacheck import MAX_DEPTH, first_error

MAX_BYTES = 1 << 30  # a report of a block of a million rows is a few MB; beyond: not a report


@lru_cache(maxsize=1)
def report_schema() -> dict[str, Any]:
    """The shipped JSON Schema of report.json."""
    text = (resources.files("postcal") / "schema" / "report.schema.json").read_text(encoding="utf-8")
    schema: dict[str, Any] = json.loads(text)
    return schema


def _read(path: str) -> tuple[bytes, str]:
    if path == "-":
        stdin = getattr(sys.stdin, "buffer", sys.stdin)
        return read_bounded(stdin, "<stdin>", MAX_BYTES, "a JSON report"), "<stdin>"
    p = Path(path)
    if not p.is_file():
        raise InputError(not_a_file(p, "report"))
    if p.stat().st_size > MAX_BYTES:
        raise InputError(f"{p}: larger than {MAX_BYTES >> 20} MiB; this is not a postcal report")
    return p.read_bytes(), printable(str(p))


def _constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def load_report(path: str) -> dict[str, Any]:
    """A report.json of postcal solve, checked (see the module docstring); ``'-'`` = stdin.

    Raises
    ------
    InputError
        Naming the file and, for a field, its JSON path and what it must be.
    """
    data, source = _read(str(path))
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{source}: not a JSON report: not UTF-8 text (byte "
                         f"{data[exc.start]:#04x} at offset {exc.start})") from None
    try:
        report = json.loads(text, parse_constant=_constant)
    except RecursionError:  # the parser's own limit; the schema check limits to MAX_DEPTH
        raise InputError(f"{source}: not a postcal report: JSON nested more than {MAX_DEPTH} "
                         "levels deep") from None
    except ValueError as exc:  # JSONDecodeError, NaN or Infinity (not JSON)
        raise InputError(f"{source}: not a JSON report: {exc}") from None
    if not isinstance(report, dict) or report.get("postcal_report") != 1 or "block" not in report:
        raise InputError(f"{source}: not a report of postcal solve (write one with solve --report)")
    _check_numbers(report, source)
    err = first_error(report, report_schema())
    if err is not None:
        where, what = err
        raise InputError(f"{source}: {where}: {what}; the file does not match the report format "
                         "of postcal solve (docs/formats.md); write it again with solve --report")
    _check_consistent(report, source)
    return report


def _fail(source: str, where: str, what: str) -> InputError:
    return InputError(f"{source}: {where}: {what}; the file does not match the report format of "
                      "postcal solve (docs/formats.md); write it again with solve --report")


MAX_INTEGER = 2 ** 53  # beyond: no count, index or id number of a report (and not a float)
MAX_MAGNITUDE = 1e100  # beyond: no quantity of a report; the figures square and scale them


def _check_numbers(report: Any, source: str) -> None:
    """Every number finite (``1e400`` parses to infinity) and within :data:`MAX_MAGNITUDE`,
    every integer within :data:`MAX_INTEGER`; walked without recursion."""
    stack: list[tuple[Any, str]] = [(report, "$")]
    while stack:
        v, where = stack.pop()
        if isinstance(v, dict):
            stack.extend((x, f"{where}.{k}") for k, x in v.items())
        elif isinstance(v, list):
            stack.extend((x, f"{where}[{i}]") for i, x in enumerate(v))
        elif isinstance(v, float) and not abs(v) <= MAX_MAGNITUDE:
            raise _fail(source, where, f"{v:g} is not a finite number of magnitude below "
                        f"{MAX_MAGNITUDE:g}")
        elif isinstance(v, int) and not isinstance(v, bool) and abs(v) > MAX_INTEGER:
            raise _fail(source, where, f"the integer {v:.3g} is beyond {MAX_INTEGER:.3g}")


MIN_HEIGHT_SHARE = 1e-6  # |height| / base of the nominal model: below, the model is flat
MIN_NODE = 0.01  # mm: the smallest image y of the first p-field row (and x_node, in the schema)


def _check_geometry(geometry: dict[str, Any], report: dict[str, Any], source: str) -> None:
    """The nominal model of the deformation figure: a height off the base plane, as many
    p-field rows as the configuration has, not all of them on the x axis (the figure spans
    the model to 1.15 times the farthest row: zero would be a model without area)."""
    where = "$.figures.geometry"
    if geometry["height"] is None:
        raise _fail(source, f"{where}.height", "is null (a block without model points): there "
                    "is no deformation to draw")
    if abs(geometry["height"]) < MIN_HEIGHT_SHARE * geometry["base"]:
        raise _fail(source, f"{where}.height", f"is {geometry['height']:g} m against a base of "
                    f"{geometry['base']:g} m: the model points of a stereomodel lie off the "
                    "plane of its base")
    rows = ((report.get("config") or {}).get("p_field") or {}).get("rows")
    nodes = geometry["y_nodes"]
    if isinstance(rows, int) and len(nodes) != rows:
        raise _fail(source, f"{where}.y_nodes", f"has {len(nodes)} elements, "
                    f"$.config.p_field.rows is {rows}; one image y per p-field row")
    if not any(abs(v) > 0 for v in nodes):
        raise _fail(source, f"{where}.y_nodes", "are all 0: the p-field rows lie off the x "
                    "axis of the image (above and below it)")
    expected = [nodes[0] * (1.0 - 2.0 * k / (len(nodes) - 1)) for k in range(len(nodes))]
    if not nodes[0] >= MIN_NODE or any(abs(v - e) > 1e-9 * nodes[0] for v, e in zip(nodes, expected)):
        raise _fail(source, f"{where}.y_nodes", f"must be the rows' image y from +y_n to -y_n at "
                    f"equal steps ({', '.join(f'{e:g}' for e in expected)}), y_n at least "
                    f"{MIN_NODE:g} mm, not {nodes}")


def _check_consistent(report: dict[str, Any], source: str) -> None:
    """Lengths and shapes a schema cannot state (the figures draw these series together)."""
    figures = report.get("figures") or {}
    pairs = figures.get("pairs")
    if pairs:
        n = len(pairs["x"])
        for k in ("y", "strip", "before", "after"):
            if len(pairs[k]) != n:
                raise _fail(source, f"$.figures.pairs.{k}", f"has {len(pairs[k])} elements, "
                            f"$.figures.pairs.x has {n}; the series must have equal lengths")
    junctions = figures.get("junctions")
    if junctions:
        for q, edges in junctions["bins"].items():
            if len(edges) < 2 or any(not b > a for a, b in zip(edges, edges[1:])):
                raise _fail(source, f"$.figures.junctions.bins.{q}", "the bin edges must be at "
                            "least two increasing numbers")
    geometry = figures.get("geometry")
    if geometry:
        _check_geometry(geometry, report, source)
    solutions = [("$.block", report["block"])]
    solutions += [(f"$.strips.{k}", v) for k, v in report["strips"].items()]
    for where, sol in solutions:
        corr = sol.get("correlations") if isinstance(sol, dict) else None
        if isinstance(corr, dict) and isinstance(corr.get("names"), list) \
                and isinstance(corr.get("matrix"), list):
            size = len(corr["names"])
            if len(corr["matrix"]) != size or any(len(row) != size for row in corr["matrix"]):
                raise _fail(source, f"{where}.correlations.matrix", f"must be {size} x {size}, "
                            f"as many rows and columns as {where}.correlations.names")


__all__ = ["MAX_BYTES", "load_report", "report_schema"]
