"""An exact nonlinear forward model of deformed independent models, and blocks made with it.

For one model (frame of docs/method.md section 1, C_L = 0, C_R = (b, 0, 0)) and true model
coordinates (X, Y, Z):

1. true image coordinates x = -f m, y = -f n of both rays (vertical bundles in the model frame);
2. measured x' = x + p(x, y) (+ noise), y' = y (+ noise), p in um;
3. the image ray (x', y', -f) rotated by the rotation vector (omega, -phi, -kappa) of its bundle:
   (0, -phi1, -kappa1) left, (omega2, -phi2, -kappa2) right (exact rotation, Rodrigues);
4. intersection as in model formation: Z = b / (m_L - m_R), X = m_L Z, Y = n_L Z (left ray)
   or Y = Z (n_L + n_R)/2 (mean).

Nothing here is linearised: it is the reference the linear model in :mod:`postcal.core.design` is
tested against, and what makes the sample blocks.  The model-level stage of the simulator: the
flight of :mod:`.layout`, the intersection of :mod:`.orientation`; no photographs, no relative
orientation (the photo stage, :mod:`.photos`, has both).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..core.geometry import model_frames
from ..core.parameters import UM_PER_MM, base_names, p_basis, row_positions
from ..formation.orientation import intersect
from .layout import (
    Surface,
    flat,
    flight_order,
    heading,
    lateral_rows,
    reversed_strip,
    strip_centres,
    terrain,
    to_ground,
    truth_document,
)


def deform_model(q: np.ndarray, b: float, f: float, u: dict[str, float], x_node: float,
                 y_nodes: np.ndarray, y_convention: str = "left",
                 noise: np.ndarray | None = None) -> np.ndarray:
    """Exact deformed model coordinates (n, 3) of true model coordinates ``q`` (n, 3).

    ``u`` maps base parameter names (phi1 .. kappa2 in rad, pa1.., pb1.. in um) to values;
    missing names are zero.  ``noise`` (n, 4) adds image errors (xL, yL, xR, yR) in mm.
    """
    rows = y_nodes.size
    names = base_names(rows)
    vec = np.array([u.get(n, 0.0) for n in names])
    p_coef = vec[5:]
    X, Y, Z = q.T
    xl, yl, xr, yr = -f * X / Z, -f * Y / Z, -f * (X - b) / Z, -f * Y / Z
    pl = p_basis(xl, yl, x_node, y_nodes) @ p_coef / UM_PER_MM
    pr = p_basis(xr, yr, x_node, y_nodes) @ p_coef / UM_PER_MM
    if noise is not None:
        xl, yl, xr, yr = xl + noise[:, 0], yl + noise[:, 1], xr + noise[:, 2], yr + noise[:, 3]
    model = np.zeros(X.size, dtype=int)  # one model: the intersection of model formation
    return intersect(vec[None, :5], model, np.column_stack([xl + pl, yl]),
                     np.column_stack([xr + pr, yr]), f, b, y_convention)


@dataclass(frozen=True)
class BlockSpec:
    """A simulated block of vertical photographs with tie points at the standard positions."""

    strips: int = 1  # number of strips
    photos: int = 10  # photos per strip (models = photos - 1)
    focal_length: float = 152.0  # camera constant, mm
    height: float = 1520.0  # flying height above the mean ground, m
    base: float = 920.0  # air base, m (60 % forward overlap for 23 cm at 1:10,000)
    tie_offset: float = 900.0  # ground distance of tie rows 1/R from the strip axis, m
    rows: int = 3  # tie rows (3 or 5); adjacent strips share the rows of their side overlap
    azimuth: float = 0.0  # flight direction of strip 1, degrees from the ground x axis
    alternate: bool = False  # fly every second strip in the opposite direction
    relief: float = 0.0  # terrain relief, sd of ground heights in m
    pc_jitter: float = 0.0  # sd of projection-centre perturbations, m (lateral and height)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ground offset, e.g. national grid
    noise: float = 0.0  # sd of image-coordinate noise, um (correlated X, Y, Z after intersection)
    model_noise: tuple[float, float] = (0.0, 0.0)  # sd of independent model-coordinate noise in XY and Z, m
    y_convention: str = "left"  # model formation: Y from the left ray or the mean
    seed: int = 0  # random seed (relief, jitter, noise)
    params: dict[str, float] = field(default_factory=dict)  # true base parameters (rad, um)

    @property
    def x_node(self) -> float:
        return self.focal_length * self.base / self.height

    @property
    def y_node(self) -> float:
        return self.focal_length * self.tie_offset / self.height


def simulate_block(spec: BlockSpec) -> tuple[pd.DataFrame, dict[str, Any]]:
    """A block file (DataFrame in the block.csv schema) and its truth.

    Returns the table and a truth mapping (parameters, node positions, true ground points).
    """
    rng = np.random.default_rng(spec.seed)
    # no draws for a flat terrain: the seeds of flat blocks keep their jitter and noise
    surface = terrain(rng, spec.relief, (1 / 6000, 1 / 2500)) if spec.relief else flat
    half = spec.rows // 2
    rot = heading(spec.azimuth)
    lat = lateral_rows(spec.rows, spec.strips, 2 * spec.tie_offset)
    y_nodes = row_positions(spec.rows, spec.y_node)
    truth_points: dict[str, list[float]] = {}
    out = []
    for s in range(spec.strips):
        photo_idx = flight_order(spec.photos, reversed_strip(spec.alternate, s))
        rows = np.arange(2 * half * s, 2 * half * (s + 1) + 1)  # the strip's lateral rows
        local = strip_centres(spec.photos, spec.base, lat[rows[half]], spec.height)
        local[:, 1:] += rng.normal(0, spec.pc_jitter, size=(spec.photos, 2))
        pcs = to_ground(local, rot, spec.origin)
        for k in range(spec.photos - 1):
            il, ir = photo_idx[k], photo_idx[k + 1]
            out.append(_model_rows(spec, s, k, il, ir, pcs, rows, lat, rot, surface, y_nodes, rng,
                                   truth_points))
    table = pd.concat(out, ignore_index=True)
    truth = truth_document({n: float(spec.params.get(n, 0.0)) for n in base_names(spec.rows)},
                           spec.focal_length, spec.x_node, spec.y_node, spec.y_convention,
                           dict(sorted(truth_points.items())), spec)
    return table, truth


def _model_rows(spec: BlockSpec, s: int, k: int, il: int, ir: int, pcs: np.ndarray,
                rows: np.ndarray, lat: np.ndarray, rot: np.ndarray, surface: Surface,
                y_nodes: np.ndarray, rng: np.random.Generator,
                truth_points: dict[str, list[float]]) -> pd.DataFrame:
    """Rows of one model: its two projection centres and its deformed tie points."""
    along = np.array([il, ir])
    ai, li = np.meshgrid(along, rows, indexing="ij")
    local_xy = np.column_stack([ai.ravel() * spec.base, lat[li.ravel()]])
    zg = surface(local_xy[:, 0], local_xy[:, 1])
    ground = to_ground(np.column_stack([local_xy, zg]), rot, spec.origin)
    half = spec.rows // 2
    ids = [f"T{a:03d}_{b - half:+03d}" for a, b in zip(ai.ravel(), li.ravel())]
    for pid, g in zip(ids, ground):
        truth_points[pid] = [float(v) for v in g]
    c_l, c_r = pcs[il], pcs[ir]
    R, b = model_frames(c_l[None], c_r[None])
    q = (ground - c_l) @ R[0]
    noise = rng.normal(0, spec.noise / UM_PER_MM, size=(q.shape[0], 4)) if spec.noise else None
    qd = deform_model(q, float(b[0]), spec.focal_length, spec.params, spec.x_node, y_nodes,
                      spec.y_convention, noise)
    sxy, sz = spec.model_noise
    if sxy or sz:
        qd = qd + rng.normal(size=qd.shape) * np.array([sxy, sxy, sz])
    pts = c_l + qd @ R[0].T
    strip = f"S{s + 1}"
    model = f"{strip}M{k + 1:02d}"
    photos = [f"{strip}P{il + 1:02d}", f"{strip}P{ir + 1:02d}"]
    xyz = np.vstack([c_l, c_r, pts])
    return pd.DataFrame({"strip": strip, "model": model, "point": photos + ids,
                         "kind": ["pc", "pc"] + ["tie"] * len(ids),
                         "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})
