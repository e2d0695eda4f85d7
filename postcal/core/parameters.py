"""Named deformation parameters and the x-parallax field p (docs/method.md section 3).

The *base* parameter vector has K = 5 + 2 R entries for R p-field rows::

    phi1, kappa1, phi2, omega2, kappa2 (rad), pa1 .. paR, pb1 .. pbR (um)

with pa_r = pd_r + ps_r and pb_r = pd_r - ps_r, pd_r = p_d - p_m and ps_r = p_s - p_m the node
values of row r (p_m = 0 is the gauge).  Every other parameter a user can name (pd2, ps13, the
tied pa13 ...) is a fixed linear combination of base parameters: a column of a matrix T with
u_base = T u_named.  The Jacobian is built once for the base vector and every method works with
``J @ T``; that is what lets the direct and the rigorous method share it.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..errors import InputError

FloatArray = npt.NDArray[np.float64]  # the float arrays of the package (shared alias for annotations)

RO_NAMES = ("phi1", "kappa1", "phi2", "omega2", "kappa2")
UM_PER_MM = 1000.0
ANGLE_UNIT = "rad"
P_UNIT = "um"

_P_NAME = re.compile(r"^(pa|pb|pd|ps)([1-9]+)$")


@functools.lru_cache(maxsize=16)
def base_names(rows: int) -> tuple[str, ...]:
    """Names of the base parameters for a p field with ``rows`` rows."""
    return RO_NAMES + tuple(f"pa{r}" for r in range(1, rows + 1)) + tuple(
        f"pb{r}" for r in range(1, rows + 1)
    )


def unit_of(name: str) -> str:
    """Unit of a named parameter: rad for the orientation errors, um for p terms."""
    return ANGLE_UNIT if name in RO_NAMES else P_UNIT


def row_positions(rows: int, y_node: float) -> np.ndarray:
    """Image y of the p-field rows (mm), row 1 high (+y_n) to row R low (-y_n)."""
    if rows == 3:
        return np.array([y_node, 0.0, -y_node])
    if rows == 5:
        return np.array([y_node, y_node / 2, 0.0, -y_node / 2, -y_node])
    raise InputError(f"p_field.rows must be 3 or 5, not {rows}")


def symmetric_pairs(rows: int) -> list[tuple[int, int]]:
    """Rows mirrored about the strip axis: (1, 3) for 3 rows, (1, 5), (2, 4) for 5 rows."""
    return [(r, rows + 1 - r) for r in range(1, rows // 2 + 1)]


def lagrange_rows(y: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Lagrange basis in y through the row positions: shape (len(y), R)."""
    y = np.asarray(y, dtype=float)
    out = np.ones((y.size, nodes.size))
    for r, yr in enumerate(nodes):
        for q, yq in enumerate(nodes):
            if q != r:
                out[:, r] *= (y - yq) / (yr - yq)
    return out


def p_basis(x: np.ndarray, y: np.ndarray, x_node: float, y_nodes: np.ndarray) -> np.ndarray:
    """Basis of the p field at image points (x, y) in mm, for the base (pa, pb) parameters.

    p(x, y) = sum_r L_r(y) [pd_r Ld(x) + ps_r Ls(x)], with Ld, Ls the quadratic Lagrange
    polynomials through x = -x_n (s), 0 (m), +x_n (d) that are 1 at d resp. s.  In pa, pb:
    pa_r multiplies L_r(y) x^2 / (2 x_n^2) and pb_r multiplies L_r(y) x / (2 x_n).

    Returns an array (n, 2R): columns pa1..paR, pb1..pbR; p in the unit of the parameters (um).
    """
    ly = lagrange_rows(y, y_nodes)
    x = np.asarray(x, dtype=float)[:, None]
    return np.hstack([ly * (x * x / (2 * x_node**2)), ly * (x / (2 * x_node))])


@dataclass(frozen=True)
class Parameterisation:
    """A set of named parameters as columns of T (u_base = T u_named)."""

    names: tuple[str, ...]
    T: np.ndarray  # (K_base, K_named)
    base: tuple[str, ...]
    # the names the t tests of ``params: auto-significant`` removed from the estimable set, in
    # the order they were removed (their rows are held at 0 for being insignificant, not
    # for being undetermined)
    dropped: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.T.setflags(write=False)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @classmethod
    def of(cls, names: list[str] | tuple[str, ...], rows: int) -> Parameterisation:
        """The parameterisation of a list of names (no checks; see :func:`parameterisation`)."""
        return _parameterisation_of(tuple(names), rows)

    def tangent_scale(self, f: float) -> np.ndarray:
        """Column scale to tangent units: 1 for angles (rad), 1000 f for p terms (um -> p/f)."""
        return np.array([1.0 if n in RO_NAMES else UM_PER_MM * f for n in self.names])


@functools.lru_cache(maxsize=4096)
def _parameterisation_of(names: tuple[str, ...], rows: int) -> Parameterisation:
    cols = [named_column(n, rows) for n in names]
    K = len(base_names(rows))
    T = np.column_stack(cols) if cols else np.zeros((K, 0))
    return Parameterisation(names, T, base_names(rows))


@functools.lru_cache(maxsize=1024)
def named_column(name: str, rows: int) -> np.ndarray:
    """The base-space column of a named parameter (RO name, pa/pb/pd/ps with one or more rows).

    ``pd13`` means pd1 = pd3 = value (rows tied), ``pa2`` is pa of row 2, and so on.
    The array is cached and read-only.
    """
    col = _named_column(name, rows)
    col.setflags(write=False)
    return col


def _named_column(name: str, rows: int) -> np.ndarray:
    base = base_names(rows)
    col = np.zeros(len(base))
    if name in RO_NAMES:
        col[base.index(name)] = 1.0
        return col
    match = _P_NAME.match(name)
    if not match:
        raise InputError(
            f"unknown parameter {name!r}: use {', '.join(RO_NAMES)} or pa/pb/pd/ps followed by "
            f"row numbers (1..{rows}), e.g. pa2 or pd13 (rows 1 and 3 tied)"
        )
    kind, digits = match.groups()
    row_set = sorted({int(d) for d in digits})
    if len(row_set) != len(digits) or row_set[-1] > rows:
        raise InputError(f"parameter {name!r}: rows must be distinct and within 1..{rows}")
    for r in row_set:
        ia, ib = base.index(f"pa{r}"), base.index(f"pb{r}")
        # pd = (pa + pb)/2 and ps = (pa - pb)/2, so a unit pd is pa = pb = 1, a unit ps pa = 1, pb = -1
        if kind == "pa":
            col[ia] = 1.0
        elif kind == "pb":
            col[ib] = 1.0
        elif kind == "pd":
            col[ia], col[ib] = 1.0, 1.0
        else:
            col[ia], col[ib] = 1.0, -1.0
    return col


def parameterisation(names: list[str] | tuple[str, ...], rows: int) -> Parameterisation:
    """Build the T matrix for an explicit list of named parameters."""
    names = tuple(names)
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"parameter list names {', '.join(dup)} more than once")
    if not names:
        raise InputError("the parameter list is empty")
    param = Parameterisation.of(names, rows)
    if np.linalg.matrix_rank(param.T) < len(names):
        raise InputError(
            f"the parameters {', '.join(names)} are not independent by definition "
            "(e.g. pa1 together with pd1 and ps1); drop one of them"
        )
    return param


def paper_nine(rows: int = 3) -> list[str]:
    """The paper's 9-unknown set: RO errors, pd and ps of rows 1/3 tied and of row 2."""
    if rows != 3:
        raise InputError("the paper's 9-parameter set is defined for 3 p-field rows")
    return list(RO_NAMES) + ["pd13", "ps13", "pd2", "ps2"]


def candidate_groups(rows: int) -> list[tuple[str, ...]]:
    """Groups tried in order by the automatic selection.

    The relative-orientation errors come first, then the well-determined pa terms, then pb.
    A group of two mirrored rows is tried separately first and tied (e.g. pa13) second.
    """
    groups: list[tuple[str, ...]] = [(n,) for n in RO_NAMES]
    for kind in ("pa", "pb"):
        if rows % 2:
            groups.append((f"{kind}{rows // 2 + 1}",))
        for r, s in symmetric_pairs(rows):
            groups.append((f"{kind}{r}", f"{kind}{s}"))
    return groups
