"""Model geometry: model frames, direction tangents, heights and image positions (docs/method.md s. 1).

Model frame of model k: origin at its left projection centre C_L, e_x = (C_R - C_L)/b,
e_z = ground up made orthogonal to e_x, e_y = e_z x e_x; R_k = [e_x e_y e_z] maps model to
ground.  A point with model coordinates (X, Y, Z) has the direction tangents

    m_L = X/Z, n_L = Y/Z, m_R = (X - b)/Z, n_R = Y/Z,    h = Z (< 0),   t = h^2 / b,

and (vertical-photo approximation) image coordinates x_j = -f m_j, y_j = -f n_j in mm.
Everything is computed for all rows at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..errors import InputError
from .block import KIND_PC, Block
from .parameters import row_positions


@dataclass(frozen=True)
class Geometry:
    """Per-model frames and per-row tangents of a block.  Rows of kind pc carry zeros."""

    focal_length: float  # camera constant f, mm
    origin: np.ndarray  # (M, 3) left projection centre of every model, ground, m
    R: np.ndarray  # (M, 3, 3) rotation model -> ground, columns e_x, e_y, e_z
    base: np.ndarray  # (M,) base length b, m
    active: np.ndarray  # (n,) True for model points (every kind but pc)
    mL: np.ndarray  # (n,) direction tangents of the left and right rays
    nL: np.ndarray
    mR: np.ndarray
    nR: np.ndarray
    h: np.ndarray  # (n,) height below the base (negative), m
    t: np.ndarray  # (n,) h^2 / b, m
    x_node: float  # image x of the p-field columns s/d, mm
    y_nodes: np.ndarray  # image y of the p-field rows, mm

    @property
    def image_left(self) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates (x, y) in mm of every row in the left photo."""
        return -self.focal_length * self.mL, -self.focal_length * self.nL

    @property
    def image_right(self) -> tuple[np.ndarray, np.ndarray]:
        return -self.focal_length * self.mR, -self.focal_length * self.nR


def model_frames(c_left: np.ndarray, c_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices (M, 3, 3) and base lengths (M,) from the two projection centres."""
    d = c_right - c_left
    b = np.linalg.norm(d, axis=1)
    ex = d / np.where(b > 0, b, 1.0)[:, None]
    up = np.array([0.0, 0.0, 1.0])
    ez = up - ex[:, 2:3] * ex
    ez /= np.linalg.norm(ez, axis=1)[:, None]
    ey = np.cross(ez, ex)
    return np.stack([ex, ey, ez], axis=2), b


CHUNK_ROWS = 65536  # rows whose model frames are gathered at once (R[m]: 72 bytes a row)


class PFieldNodes(Protocol):
    """Where the p-field nodes stand (the ``p_field`` section of the configuration)."""

    @property
    def rows(self) -> int: ...  # 3 or 5 rows of nodes
    @property
    def x_node(self) -> float | None: ...  # image x of the s/d columns (mm); None: from the block
    @property
    def y_node(self) -> float | None: ...  # image y of rows 1/R (mm); None: from the tie points


def build_geometry(block: Block, f: float, p_field: PFieldNodes) -> Geometry:
    """Model frames and tangents of every row of ``block``, for the camera constant ``f`` (mm).

    Raises InputError for a zero base, a vertical base, or a model point at or above the base.
    """
    c_left, c_right = block.xyz[block.left_pc_row], block.xyz[block.right_pc_row]
    R, b = model_frames(c_left, c_right)
    scale = np.maximum(np.abs(c_left).max(axis=1), 1.0)
    flat = b <= 1e-9 * scale
    if flat.any():
        raise InputError(f"{block.source}: model {', '.join(block.model_ids[flat][:5])}: the two "
                         "projection centres coincide (zero base); check the pc rows")
    steep = np.abs(R[:, 2, 0]) > 0.5  # base inclined by more than 30 degrees
    if steep.any():
        raise InputError(f"{block.source}: model {', '.join(block.model_ids[steep][:5])}: the base "
                         "is steeper than 30 degrees; the pc rows are not those of an aerial model")
    m = block.row_model
    active = block.kind != KIND_PC
    n = active.size
    mL, nL, mR, h = (np.empty(n) for _ in range(4))
    above = np.zeros(n, dtype=bool)
    for start in range(0, n, CHUNK_ROWS):  # the model-frame coordinates a chunk at a time
        rows = slice(start, start + CHUNK_ROWS)
        mm, act = m[rows], active[rows]
        q = np.einsum("nji,nj->ni", R[mm], block.xyz[rows] - c_left[mm])  # R^T (P - C_L)
        Z = q[:, 2]
        above[rows] = act & (Z >= -1e-6 * b[mm])
        Zs = np.where(act, Z, -1.0)
        mL[rows], nL[rows] = np.where(act, q[:, 0] / Zs, 0.0), np.where(act, q[:, 1] / Zs, 0.0)
        mR[rows] = np.where(act, (q[:, 0] - b[mm]) / Zs, 0.0)
        h[rows] = np.where(act, Z, 0.0)
    if above.any():
        raise InputError(block.describe_rows(np.flatnonzero(above), "point at or above the base "
                         "(model height >= 0); check its coordinates, its model or its kind"))
    t = h * h / b[m]
    x_node, y_nodes = _p_nodes(p_field, f, b[m], h, nL, active)
    # n_R = n_L in this approximation: one array for both (read-only; 64 MB at 8 M rows)
    return Geometry(f, c_left, R, b, active, mL, nL, mR, nL, h, t, x_node, y_nodes)


def _p_nodes(pf: PFieldNodes, f: float, b_row: np.ndarray, h: np.ndarray, n: np.ndarray,
             active: np.ndarray) -> tuple[float, np.ndarray]:
    """Node positions of the p field: image base x_n and row offset y_n (mm), block-wide."""
    x_node = pf.x_node
    if x_node is None:
        x_node = float(np.median(f * b_row[active] / np.abs(h[active])))
    y_node = pf.y_node
    if y_node is None:
        ay = np.abs(f * n[active])
        off = ay[ay > 0.3 * np.percentile(ay, 95)] if ay.size else ay
        if off.size == 0:
            raise InputError("cannot place the p-field rows: no off-axis tie points; "
                             "give p_field.y_node (mm) in the configuration")
        y_node = float(np.median(off))
    return x_node, row_positions(pf.rows, y_node)


LARGEST_FORMAT = 230.0  # mm: the side of the largest aerial photograph (film)
OVERLAP = 0.6  # the usual forward overlap, for the focal length a base-to-height ratio implies
NODE_FACTOR = 3.0  # configured p-field nodes this many times off the image positions: an error


def check_camera(block: Block, geom: Geometry, p_field: PFieldNodes) -> None:
    """The focal length against the models: an InputError (naming the setting
    ``{focal_length}``) where it puts the model points or the image base outside any aerial
    photograph, or the configured p-field nodes far from the image positions of the points.

    With f the camera constant, a point of tangents (m, n) is imaged at (-f m, -f n) and the
    image base is f b / |h|.  No photograph is larger than :data:`LARGEST_FORMAT`: 95 % of the
    points within 1.5 times half of it (max-norm), and an image base within it (the two photos
    of a model overlap).  A ``p_field.x_node`` or ``y_node`` :data:`NODE_FACTOR` times the image
    base or the median off-axis |y| of the tie points (or a third of it) was set for another
    camera constant.  The message gives what the models imply: f = (1 - p) F / (b / h) for the
    forward overlap p = :data:`OVERLAP` on a format F = :data:`LARGEST_FORMAT`.
    """
    act = geom.active
    if not act.any():
        return
    f = geom.focal_length
    extent = np.maximum.reduce([np.abs(geom.mL[act]), np.abs(geom.nL[act]),
                                np.abs(geom.mR[act])])  # tangents, max-norm, both images
    r95 = float(np.percentile(f * extent, 95))  # mm
    bh = float(np.median(geom.base[block.row_model[act]] / np.abs(geom.h[act])))
    image_base = f * bh
    problems = []
    if r95 > 0.75 * LARGEST_FORMAT:
        problems.append(f"it puts 95 % of the model points within {r95:.0f} mm of the principal "
                        f"point, beyond any aerial photograph (at most {0.75 * LARGEST_FORMAT:.1f}"
                        f" mm on a {LARGEST_FORMAT:.0f} mm format)")
    if image_base > LARGEST_FORMAT:
        problems.append(f"it puts the image base f b/h at {image_base:.0f} mm, beyond any aerial "
                        f"photograph ({LARGEST_FORMAT:.0f} mm)")
    ay = np.abs(f * geom.nL[act])
    off = ay[ay > 0.3 * np.percentile(ay, 95)]
    at = {"x_node": image_base, "y_node": float(np.median(off)) if off.size else 0.0}
    nodes = {"x_node": p_field.x_node, "y_node": p_field.y_node}
    wrong = [k for k, v in nodes.items() if v is not None and at[k] > 0
             and not 1 / NODE_FACTOR <= v / at[k] <= NODE_FACTOR
             and not (k == "x_node" and image_base > LARGEST_FORMAT)]  # said once
    if wrong:
        problems.append("it places " + " and ".join(
            f"{'the image base' if k == 'x_node' else 'the off-axis tie points'} at {at[k]:.1f} mm"
            for k in wrong) + ", where " + " and ".join(f"p_field.{k} is {nodes[k]:g} mm"
                                                        for k in wrong))
    if not problems:
        return
    raise InputError.with_settings(
        f"{block.source}: the focal length {f:g} mm does not fit the models: "
        + "; ".join(problems) + f". Their base-to-height ratio {bh:.2f} implies f = "
        f"{(1 - OVERLAP) * LARGEST_FORMAT / bh:.0f} mm ({100 * OVERLAP:.0f} % forward overlap on "
        f"a {LARGEST_FORMAT:.0f} mm photograph); give the calibrated camera constant (mm) in "
        "camera.focal_length or {focal_length}")


def flight_directions(block: Block) -> dict[str, dict[str, object]]:
    """Per strip the photo order found and the flight direction.

    The models of a strip are read in flight order: the left photo of a model is the one it does
    not share with the next model (the earlier exposure).  The flight direction is the azimuth
    of the line from the strip's first to its last projection centre, in degrees clockwise from
    ground +y (north on a grid), and the photos are listed first and last.
    """
    out: dict[str, dict[str, object]] = {}
    # the first and last model of every strip at once (a stable sort by strip keeps the model
    # order: already sorted, as the reader numbers the models, it costs one pass)
    order = np.argsort(block.model_strip, kind="stable")
    count = np.bincount(block.model_strip, minlength=block.n_strips)
    end = np.cumsum(count)
    have = np.flatnonzero(count > 0)
    first = block.left_pc_row[order[end[have] - count[have]]]
    last = block.right_pc_row[order[end[have] - 1]]
    d = block.xyz[last] - block.xyz[first]
    azimuth = np.degrees(np.arctan2(d[:, 0], d[:, 1])) % 360.0
    first_photo = block.point_ids[block.row_point[first]]
    last_photo = block.point_ids[block.row_point[last]]
    for i, s in enumerate(have):
        out[str(block.strip_ids[s])] = {"first_photo": str(first_photo[i]),
                                        "last_photo": str(last_photo[i]),
                                        "photos": int(count[s] + 1),
                                        "azimuth_deg": round(float(azimuth[i]), 2)}
    return out


def describe_flights(flights: dict[str, dict[str, Any]]) -> str:
    """One line: the strips grouped by flight direction (to 1 degree)."""
    groups: dict[int, list[str]] = {}
    for sid, f in flights.items():
        groups.setdefault(int(round(float(f["azimuth_deg"]))) % 360, []).append(sid)
    parts = []
    for az, sids in sorted(groups.items()):
        names = ", ".join(sids[:4]) + (f" and {len(sids) - 4} more" if len(sids) > 4 else "")
        parts.append(f"azimuth {az} deg: {names}")
    return "flight directions (left photo = earlier exposure, models in file order): " + \
        "; ".join(parts)
