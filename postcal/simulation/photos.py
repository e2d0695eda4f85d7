"""A block simulated from photographs: flight, image errors, relative orientation, intersection
and the independent-model block adjustment (``postcal simulate``).

1. Flight: strips of photos with forward and side overlap at a flying height, any azimuth,
   alternate directions, random attitudes and projection-centre perturbations; terrain with relief.
2. Points on a grid: one column per photo nadir, rows across the strips at the strip axis and in
   the side overlaps (3 or 5 rows per strip), so that the standard tie positions are shared by
   the three photos of a column and the side rows by neighbouring strips; random pass points;
   control at the strip ends (``ends``) or also along the block edges (``perimeter``); check points.
3. Image coordinates by collinearity, plus systematic errors (x and y fields given at the
   9 positions of the paper's Fig. 1 and interpolated, radial distortion, affine film
   deformation), random noise and optional blunders.
4. Relative orientation of every model (symmetric: phi1, kappa1 left, phi2, omega2, kappa2 right,
   rotation vectors (omega, -phi, -kappa) as in docs/method.md section 1) by Gauss-Newton on the
   coplanarity condition, for all models at once; model coordinates by intersection (Y
   convention a setting), model base = the nominal air base.
5. Models placed near the ground (start values from the known truth: the adjustment converges to
   its own solution whatever the start) and adjusted as independent models with the control.

The relative-orientation errors that the image errors cause are the differences of the
orientation from the erroneous images and from error-free images of the same photos (rotation
error Delta R = R_est R_true^T of each bundle, expressed in the model's parameters, the common
rotation about the base removed).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from ..adjustment.plain import adjust_block
from ..config import SD, Config, config_from_mapping
from ..core.block import Control
from ..core.parameters import RO_NAMES, UM_PER_MM, FloatArray, lagrange_rows, row_positions
from ..core.rotations import rodrigues, similarity
from ..errors import InputError
from ..formation.inputs import Flight
from ..formation.orientation import intersect, project, relative_orientation, ro_errors
from ..io.block import block_from_table
from ..results.adjust_result import AdjustResult
from ..settings import key, overlay
from .layout import (
    flight_order,
    heading,
    lateral_rows,
    reversed_strip,
    spec_dict,
    strip_centres,
    terrain,
    to_ground,
    truth_document,
)

RO = RO_NAMES  # the orientation parameters, in the order of the model


@dataclass(frozen=True)
class FlightPlan:
    """The ``flight`` section of sim.yaml: the flight to simulate, as numbers (strips, photos,
    overlaps, height, attitude and position scatter).  Not :class:`postcal.formation.inputs.Flight`,
    the strips flown as ordered photo lists with their approximate projection centres, what
    model formation reads: the simulator makes its photos from a plan."""

    strips: int = key(2, lo=1, hi=100)  # number of strips
    photos: int = key(8, lo=3, hi=500)  # photos per strip
    focal_length: float = key(152.0, lo=1.0, hi=5000.0, unit="mm")  # camera constant, mm
    format: float = key(230.0, lo=10.0, hi=1000.0, unit="mm")  # image format (square), mm
    height: float = key(1520.0, lo=1.0, hi=1e5, unit="m")  # flying height above the mean terrain, m
    # share of the format along the strip
    forward_overlap: float = key(0.6, lo=0.5, hi=0.67, open=(True, True),
                                 why="so that the tie points of a photo lie in its two models only")
    side_overlap: float = key(0.25, lo=0.1, hi=0.4)  # share of the format across the strips
    # flight direction of the first strip, degrees from ground x
    azimuth: float = key(0.0, lo=-360.0, hi=360.0, unit="degrees")
    alternate: bool = True  # every second strip flown in the opposite direction
    attitude_sd: float = key(1.0, lo=0.0, hi=50.0, unit="gon")  # sd of random omega, phi, kappa of each photo, gon
    position_sd: float = key(5.0, lo=0.0, hi=1e4, unit="m")  # sd of projection-centre perturbations, m
    # ground offset of the block, m
    origin: tuple[float, float, float] = key((500000.0, 5200000.0, 400.0), lo=-1e8, hi=1e8, unit="m")


@dataclass(frozen=True)
class Points:
    rows: int = key(3, choices=(3, 5))  # tie rows per strip (3 or 5); the outer rows lie in the side overlap
    pass_points: int = key(0, lo=0, hi=1000)  # extra random points per model
    relief: float = key(30.0, lo=0.0, hi=1e4, unit="m")  # sd of the terrain heights, m
    # "ends" (full control at both strip ends) or "perimeter" (also along the block edges)
    control: str = key("perimeter", choices=("ends", "perimeter"))
    control_every: int = key(3, lo=1, hi=1000)  # perimeter: full control every n-th column along the outer edges
    height_only: bool = True  # control points inside the strip ends are height-only
    # every n-th interior grid point (not control) is a check point; 0: none
    check_every: int = key(2, lo=0, hi=1000)


IMAGE_UM = {"lo": -1e4, "hi": 1e4, "unit": "um"}  # an image error


@dataclass(frozen=True)
class ImageErrors:
    noise: float = key(3.0, lo=0.0, hi=1e3, unit="um")  # sd of random image-coordinate errors, um
    blunder_share: float = key(0.0, lo=0.0, hi=1.0)  # share of image measurements with a gross error
    blunder_size: float = key(60.0, lo=0.0, hi=1e5, unit="um")  # size of a gross error, um
    # systematic x (p) and y (v) errors at the 9 positions of Fig. 1, um: rows top (+y),
    # middle, bottom (-y); columns s (-x), m (0), d (+x); interpolated quadratically
    p: tuple[tuple[float, float, float], ...] = key(((6.0, 0.0, 10.0), (-4.0, 0.0, -6.0), (6.0, 0.0, 10.0)),
                                                    **IMAGE_UM)
    v: tuple[tuple[float, float, float], ...] = key(((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                                                    **IMAGE_UM)
    # radial distortion at 100 mm radius, um (cubic: dr = radial (r/100)^3)
    radial: float = key(0.0, **IMAGE_UM)
    affine_scale: float = key(0.0, lo=-1e5, hi=1e5, unit="ppm")  # film: scale difference of y against x, ppm
    affine_shear: float = key(0.0, lo=-1e5, hi=1e5, unit="ppm")  # film: shear, ppm


@dataclass(frozen=True)
class Formation:
    # model Y from the left ray ("left") or the mean of both ("mean")
    y_convention: str = key("left", choices=("left", "mean"))
    model_sd_xy: float = key(0.1, **SD, unit="m")  # sd of model coordinates X, Y used in the adjustment, m
    model_sd_z: float = key(0.15, **SD, unit="m")  # sd of model coordinates Z, m
    # sd of the control coordinates, m: their simulated errors, also written to control.csv
    control_sd: float = key(0.02, **SD, unit="m")
    # systematic errors of the relative orientation itself (e.g. a mis-set instrument), added to
    # every model's orientation: phi1, kappa1, phi2, omega2, kappa2 in microradians
    ro_bias: tuple[float, float, float, float, float] = key((300.0, -200.0, 150.0, 250.0, -180.0),
                                                            lo=-1e5, hi=1e5, unit="urad")


@dataclass(frozen=True)
class SimSpec:
    flight: FlightPlan = field(default_factory=FlightPlan)
    points: Points = field(default_factory=Points)
    errors: ImageErrors = field(default_factory=ImageErrors)
    formation: Formation = field(default_factory=Formation)
    # random seed: the same seed gives the same noise with or without systematic errors
    seed: int = key(1, lo=0, hi=2**63 - 1)

    @property
    def base(self) -> float:
        """Air base B, m."""
        f = self.flight
        return (1 - f.forward_overlap) * f.format / f.focal_length * f.height

    @property
    def spacing(self) -> float:
        """Strip spacing, m."""
        f = self.flight
        return (1 - f.side_overlap) * f.format / f.focal_length * f.height

    @property
    def x_node(self) -> float:
        return self.flight.focal_length * self.base / self.flight.height

    @property
    def y_node(self) -> float:
        return self.flight.focal_length * self.spacing / 2 / self.flight.height

    def without_systematic_errors(self) -> SimSpec:
        zero = ((0.0,) * 3,) * 3
        e = replace(self.errors, p=zero, v=zero, radial=0.0, affine_scale=0.0, affine_shear=0.0)
        return replace(self, errors=e, formation=replace(self.formation, ro_bias=(0.0,) * 5))

    def to_dict(self) -> dict[str, Any]:
        return spec_dict(self)


def spec_from_mapping(data: Any, source: str = "sim.yaml") -> SimSpec:
    """Overlay a mapping (as read from sim.yaml) on the defaults (:func:`postcal.settings.overlay`:
    every unknown key at once, every value type- and range-checked, the message naming the file,
    the key and the allowed range); then the checks that span keys."""
    spec = overlay(SimSpec(), data, source, "simulation settings")
    _check_spec(spec, source)
    return spec


# the size of a block postcal simulate makes (the library itself has no limit: bench/ simulates
# 100,000 models): about 5 ms a model and 0.5 ms and 2 KB a pass point on one quiet core, so at
# the limits some 2 and 4 minutes and 1 GB; beyond, hours and all of the memory
MAX_MODELS = 20_000
MAX_ROWS = 500_000  # estimated rows of block.csv


def estimated_size(spec: SimSpec) -> tuple[int, int]:
    """(models, rows of block.csv) a spec simulates, estimated before any work.

    Each of the strips x (photos - 1) models has its 2 projection centres, 2 tie points per tie
    row (the tie rows of its two photos' neighbours) and ``pass_points`` extra points.
    """
    models = spec.flight.strips * (spec.flight.photos - 1)
    return models, models * (2 + 2 * spec.points.rows + spec.points.pass_points)


def _check_spec(spec: SimSpec, source: str) -> None:
    f = spec.flight
    models, rows = estimated_size(spec)
    if models > MAX_MODELS or rows > MAX_ROWS:
        raise InputError(f"{source}: flight.strips x (flight.photos - 1) = {models:,} models "
                         f"with points.pass_points {spec.points.pass_points} give about "
                         f"{rows:,} rows; postcal simulate makes at most {MAX_MODELS:,} models "
                         f"and {MAX_ROWS:,} rows (time and memory): fewer strips, photos or pass "
                         "points")
    if spec.points.relief + f.position_sd > f.height / 10:  # terrain and camera must not meet
        raise InputError(f"{source}: points.relief + flight.position_sd ({spec.points.relief:g} + "
                         f"{f.position_sd:g} m) must not exceed a tenth of flight.height "
                         f"({f.height:g} m)")
    if not 0.05 <= f.format / f.focal_length <= 5.0:  # beyond: no aerial camera, no stable geometry
        raise InputError(f"{source}: flight.format / flight.focal_length is "
                         f"{f.format / f.focal_length:.3g}; it must lie between 0.05 and 5 "
                         "(a super-wide-angle camera has 2.6)")


# --- flight and points ---------------------------------------------------------------------------


def _angles_to_rotvec(omega: np.ndarray, phi: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    return np.column_stack([omega, -phi, -kappa])


@dataclass(frozen=True)
class Layout:
    """The photos and the ground points of a simulated block."""

    C: np.ndarray  # (F, 3) projection centres, ground
    R: np.ndarray  # (F, 3, 3) camera -> ground rotations
    photo_ids: list[str]
    models: list[tuple[int, int, int]]  # (strip, left photo, right photo) in flight order
    point_ids: list[str]
    P: np.ndarray  # (N, 3) ground points
    role: np.ndarray  # (N,) "tie", "control", "height", "check"


def photo_layout(spec: SimSpec, rng: np.random.Generator) -> Layout:
    """The flight of :mod:`.layout` with random positions and attitudes, the grid of points on
    the terrain, pass points and the roles of the points (the first draws of a simulation)."""
    f, pt = spec.flight, spec.points
    B, S = spec.base, spec.spacing
    rot2 = heading(f.azimuth)
    surface = terrain(rng, pt.relief, (0.4, 1.0), 2.5 * S)
    C: list[FloatArray] = []
    R: list[FloatArray] = []
    photo_ids: list[str] = []
    models: list[tuple[int, int, int]] = []
    attitude = np.radians(f.attitude_sd * 0.9)  # gon -> degrees -> rad
    Raz = np.eye(3)
    Raz[:2, :2] = rot2
    for s in range(f.strips):
        reverse = reversed_strip(f.alternate, s)
        local = strip_centres(f.photos, B, s * S, f.height)
        local += rng.normal(0, f.position_sd, size=local.shape)
        w = _angles_to_rotvec(*rng.normal(0, attitude, size=(3, f.photos)))
        Rl = rodrigues(w)
        # kappa = 200 gon on a strip flown back: image x along the flight
        turn = np.diag([-1.0, -1.0, 1.0]) if reverse else np.eye(3)
        base_index = len(C)
        C += list(to_ground(local, rot2, f.origin))
        R += [Raz @ turn @ Rl[i] for i in range(f.photos)]
        photo_ids += [f"S{s + 1}F{i + 1:03d}" for i in range(f.photos)]
        order = flight_order(f.photos, reverse)
        models += [(s, base_index + int(order[k]), base_index + int(order[k + 1]))
                   for k in range(f.photos - 1)]
    lat = lateral_rows(pt.rows, f.strips, S)  # from half a spacing below strip 1
    n_lat = lat.size
    cols = np.arange(f.photos) * B
    gx, gy = np.meshgrid(cols, lat, indexing="ij")
    ids = [f"P{i + 1:03d}_{j + 1:02d}" for i in range(f.photos) for j in range(n_lat)]
    role = _roles(spec, f.photos, n_lat)
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    if pt.pass_points:
        n_models = (f.photos - 1) * f.strips
        px = rng.uniform(0.15, 0.85, size=(n_models, pt.pass_points)) * B
        py = rng.uniform(-0.4, 0.4, size=(n_models, pt.pass_points)) * S
        mi = np.arange(n_models)
        ox = (mi % (f.photos - 1)) * B
        oy = (mi // (f.photos - 1)) * S
        xy = np.vstack([xy, np.column_stack([(px + ox[:, None]).ravel(), (py + oy[:, None]).ravel()])])
        ids += [f"Q{m + 1:04d}_{j + 1}" for m in range(n_models) for j in range(pt.pass_points)]
        role = np.concatenate([role, np.full(n_models * pt.pass_points, "tie")])
    z = surface(xy[:, 0], xy[:, 1])
    ground = to_ground(np.column_stack([xy, z]), rot2, f.origin)
    return Layout(np.array(C), np.array(R), photo_ids, models, ids, ground, role)


def _roles(spec: SimSpec, n_cols: int, n_lat: int) -> np.ndarray:
    pt = spec.points
    role = np.full((n_cols, n_lat), "tie", dtype=object)
    ends = [0, n_cols - 1]
    for i in ends:
        role[i, :] = "control"
        if pt.height_only and n_lat > 2:
            role[i, 1:-1] = "height"
    if pt.control == "perimeter":
        for i in range(0, n_cols, max(pt.control_every, 1)):
            role[i, 0] = role[i, -1] = "control"
    if pt.check_every:
        inner = [(i, j) for i in range(1, n_cols - 1) for j in range(1, n_lat - 1)]
        for idx, (i, j) in enumerate(inner):
            if idx % pt.check_every == 0:
                role[i, j] = "check"
    return role.ravel()


# --- images ------------------------------------------------------------------------------------


def image_errors(xy: np.ndarray, e: ImageErrors, x_node: float, y_node: float) -> np.ndarray:
    """Systematic image errors (n, 2) in mm at image points (n, 2) in mm."""
    x, y = xy[:, 0], xy[:, 1]
    ly = lagrange_rows(y, np.array([y_node, 0.0, -y_node]))  # rows top, middle, bottom
    lx = lagrange_rows(x, np.array([-x_node, 0.0, x_node]))  # columns s, m, d
    dx = np.einsum("nr,rc,nc->n", ly, np.asarray(e.p), lx)
    dy = np.einsum("nr,rc,nc->n", ly, np.asarray(e.v), lx)
    r2 = (x * x + y * y) / 100.0**2
    dx = dx + e.radial * r2 * x / 100.0
    dy = dy + e.radial * r2 * y / 100.0
    dx = dx + e.affine_shear * 1e-6 * y * UM_PER_MM
    dy = dy + e.affine_scale * 1e-6 * y * UM_PER_MM
    errors: FloatArray = np.column_stack([dx, dy]) / UM_PER_MM
    return errors


# --- the whole simulation ----------------------------------------------------------------------


@dataclass(frozen=True)
class Simulation:
    """What ``postcal simulate`` writes."""

    block: pd.DataFrame  # block.csv: the adjusted independent models
    control: pd.DataFrame  # control.csv: control and check points with sd
    truth: dict[str, Any]  # truth.json (a JSON document)
    adjustment: AdjustResult  # the simulated block adjustment

    def control_points(self) -> Control:
        """control.csv as the :class:`~postcal.adjustment.adjust.Control` that read_control would give."""
        return _control_of(self.control)


class _Measured(NamedTuple):
    """Every (model, point) seen in both photos: image coordinates (n, 2) in mm, left and right."""

    model: np.ndarray  # (n,) model index
    point: np.ndarray  # (n,) point index
    tl: np.ndarray  # true
    tr: np.ndarray
    rl: np.ndarray  # with the random errors (noise, blunders): without systematic errors
    rr: np.ndarray
    ml: np.ndarray  # measured: with the systematic errors too
    mr: np.ndarray
    blunder: np.ndarray  # (n,) bool: a blunder in one of the four coordinates


def photo_measurements(spec: SimSpec, lay: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One exact measurement per (photo, point) inside the format (3 mm from its edge), as an
    image matcher gives them: photo and point indices into ``lay`` and image x, y in mm, photo
    by photo, points in their order (no noise, no systematic errors)."""
    ip, jp = (a.ravel() for a in np.meshgrid(np.arange(len(lay.photo_ids)),
                                             np.arange(len(lay.point_ids)), indexing="ij"))
    xy = project(lay.C[ip], lay.R[ip], lay.P[jp], spec.flight.focal_length)
    seen = (np.abs(xy) < spec.flight.format / 2 - 3.0).all(axis=1)
    return ip[seen], jp[seen], xy[seen]


def flight_of(lay: Layout) -> Flight:
    """The flight of ``lay`` as postcal form reads it: each strip's photos in flight order (the
    left photo of its first model, then every right photo) and the projection centres."""
    strips = sorted({m[0] for m in lay.models})
    order = tuple((f"S{s + 1}", tuple(lay.photo_ids[i] for i in
                                      [m[1] for m in lay.models if m[0] == s][:1]
                                      + [m[2] for m in lay.models if m[0] == s]))
                  for s in strips)
    return Flight("f", order, {p: c for p, c in zip(lay.photo_ids, lay.C)})


def _measure(spec: SimSpec, lay: Layout, rng: np.random.Generator) -> _Measured:
    """Image coordinates of every (model, point) seen in both photos: true and measured."""
    from scipy.spatial import cKDTree

    f = spec.flight.focal_length
    half = spec.flight.format / 2 - 3.0
    # candidates: points within the ground footprint radius of the model's centre
    reach = 0.75 * spec.flight.format / f * spec.flight.height
    il, ir = np.array([m[1] for m in lay.models]), np.array([m[2] for m in lay.models])
    centre = (lay.C[il] + lay.C[ir])[:, :2] / 2
    near = cKDTree(lay.P[:, :2]).query_ball_point(centre, reach)
    cand_m = np.repeat(np.arange(len(lay.models)), [len(n) for n in near])
    cand_p = np.concatenate([np.asarray(n, dtype=int) for n in near])
    xl = project(lay.C[il[cand_m]], lay.R[il[cand_m]], lay.P[cand_p], f)
    xr = project(lay.C[ir[cand_m]], lay.R[ir[cand_m]], lay.P[cand_p], f)
    seen = (np.abs(xl) < half).all(axis=1) & (np.abs(xr) < half).all(axis=1)
    keep = np.flatnonzero(seen)[np.lexsort((cand_p[seen], cand_m[seen]))]  # by model, then point
    model, point, tl, tr = cand_m[keep], cand_p[keep], xl[keep], xr[keep]
    e = spec.errors
    # random draws first and always, so that the same seed gives the same noise with or
    # without systematic errors
    noise = rng.normal(0, e.noise / UM_PER_MM, size=(model.size, 4))
    blunder = rng.random(model.size) < e.blunder_share
    sign = rng.choice([-1.0, 1.0], size=(model.size, 4))
    which = rng.integers(0, 4, size=model.size)
    gross = np.zeros((model.size, 4))
    gross[np.arange(model.size), which] = e.blunder_size / UM_PER_MM
    gross *= sign * blunder[:, None]
    xn, yn = spec.x_node, spec.y_node
    rl = tl + noise[:, :2] + gross[:, :2]  # what the photos would give without systematic errors
    rr = tr + noise[:, 2:] + gross[:, 2:]
    ml, mr = rl + image_errors(tl, e, xn, yn), rr + image_errors(tr, e, xn, yn)
    return _Measured(model, point, tl, tr, rl, rr, ml, mr, blunder)


def simulate(spec: SimSpec, config: Config | None = None) -> Simulation:
    """Run the whole simulation; ``config`` (a postcal Config) gives the adjustment settings."""
    rng = np.random.default_rng(spec.seed)
    lay = photo_layout(spec, rng)
    model, point, tl, tr, rl, rr, ml, mr, blunder = _measure(spec, lay, rng)
    f, n_models = spec.flight.focal_length, len(lay.models)
    theta = relative_orientation(model, ml, mr, f, n_models)
    theta += np.asarray(spec.formation.ro_bias) * 1e-6
    theta_random = relative_orientation(model, rl, rr, f, n_models)  # random errors only
    theta_true = relative_orientation(model, tl, tr, f, n_models)
    q = intersect(theta, model, ml, mr, f, spec.base, spec.formation.y_convention)
    table = _placed_table(spec, lay, model, point, q)
    form = spec.formation
    config = config or config_from_mapping({"model": {"sd_xy": form.model_sd_xy,
                                                      "sd_z": form.model_sd_z}})
    # control errors drawn after the image noise, so that the seeds keep their image noise
    control = _control_table(spec, lay, rng.normal(0.0, spec.formation.control_sd, size=lay.P.shape))
    ctrl = _control_of(control)
    block = block_from_table(table, "simulated block")
    # the earlier adjustment that placed the models: all the control, as simulated
    adj = adjust_block(block, ctrl, config, test_control=False, unconverged=True)
    out = table.copy()
    out[["x", "y", "z"]] = adj.transformed
    truth = _truth(spec, lay, ro_errors(theta, theta_random), ro_errors(theta_random, theta_true),
                   blunder, model, point)
    return Simulation(out, control, truth, adj)


def _placed_table(spec: SimSpec, lay: Layout, model: np.ndarray, point: np.ndarray,
                  q: np.ndarray) -> pd.DataFrame:
    """Block table with each model placed near the ground by a similarity fitted to the truth."""
    b = spec.base
    n_models = len(lay.models)
    starts = np.searchsorted(model, np.arange(n_models + 1))
    placed, names, kinds, strips, models = [], [], [], [], []
    roles = np.array([_kind(r) for r in lay.role], dtype=object)
    pids = np.array(lay.point_ids, dtype=object)
    for k, (s, il, ir) in enumerate(lay.models):
        sel = slice(starts[k], starts[k + 1])
        src = np.vstack([[0.0, 0.0, 0.0], [b, 0.0, 0.0], q[sel]])
        dst = np.vstack([lay.C[il], lay.C[ir], lay.P[point[sel]]])
        placed.append(similarity_fit(src, dst))
        names += [lay.photo_ids[il], lay.photo_ids[ir]]
        names += list(pids[point[sel]])
        kinds += ["pc", "pc"] + list(roles[point[sel]])
        n = 2 + starts[k + 1] - starts[k]
        strips += [f"S{s + 1}"] * n
        models += [f"S{s + 1}M{k + 1:04d}"] * n
    xyz = np.vstack(placed)
    return pd.DataFrame({"strip": strips, "model": models, "point": names, "kind": kinds,
                         "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})


def _kind(role: str) -> str:
    return {"height": "control"}.get(role, role)


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """src moved by the least-squares similarity onto dst (Umeyama)."""
    scale, Rm, ms, md = similarity(src, dst)
    moved: FloatArray = md + scale * (src - ms) @ Rm.T
    return moved




def _control_table(spec: SimSpec, lay: Layout, error: np.ndarray) -> pd.DataFrame:
    """control.csv: control points measured with errors of sd control_sd (``error``, one row
    per point, m; height points only in Z), check points exact (they are the truth compared)."""
    roles = lay.role
    keep = np.isin(roles, ["control", "height", "check"])
    sd = spec.formation.control_sd
    idx = np.flatnonzero(keep)
    role = roles[idx]
    err = error[idx] * (role != "check")[:, None]
    err[role == "height", :2] = 0.0
    P = lay.P[idx] + err
    planim = np.where(roles[idx] == "height", "", f"{sd}")
    return pd.DataFrame({"point": [lay.point_ids[i] for i in idx], "x": P[:, 0], "y": P[:, 1],
                         "z": P[:, 2], "sx": planim, "sy": planim, "sz": f"{sd}"})


def _control_of(control: pd.DataFrame) -> Control:
    """The Control of a control table (what read_control gives for control.csv)."""
    return Control("control.csv", control["point"].to_numpy(dtype=object),
                   control[["x", "y", "z"]].to_numpy(), _control_sd(control))


def _control_sd(control: pd.DataFrame) -> np.ndarray:
    sd = control[["sx", "sy", "sz"]].replace("", np.nan).astype(float).to_numpy()
    return np.where(np.isnan(sd), np.inf, sd)


def _truth(spec: SimSpec, lay: Layout, err: np.ndarray, random: np.ndarray, blunder: np.ndarray,
           model: np.ndarray, point: np.ndarray) -> dict[str, Any]:
    p = np.asarray(spec.errors.p)
    rows = spec.points.rows
    # the model's parameters: pd = p_d - p_m, ps = p_s - p_m per row (gauge p_m = 0),
    # pa = pd + ps, pb = pd - ps; rows 1 top, 2 middle, 3 bottom (5 rows: interpolated)
    y3 = np.array([spec.y_node, 0.0, -spec.y_node])
    ly = lagrange_rows(row_positions(rows, spec.y_node), y3)
    pd_r = ly @ (p[:, 2] - p[:, 1])
    ps_r = ly @ (p[:, 0] - p[:, 1])
    params = {n: float(v) for n, v in zip(RO, err.mean(axis=0))}
    params.update({f"pa{r + 1}": float(pd_r[r] + ps_r[r]) for r in range(rows)})
    params.update({f"pb{r + 1}": float(pd_r[r] - ps_r[r]) for r in range(rows)})
    return truth_document(
        params, spec.flight.focal_length, spec.x_node, spec.y_node, spec.formation.y_convention,
        {pid: lay.P[i].tolist() for i, pid in enumerate(lay.point_ids)}, spec,
        units={"phi1..kappa2": "rad", "pa, pb": "um"},
        ro_errors_systematic={"mean": dict(zip(RO, err.mean(axis=0).tolist())),
                              "sd": dict(zip(RO, err.std(axis=0).tolist()))},
        ro_errors_random={"mean": dict(zip(RO, random.mean(axis=0).tolist())),
                          "sd": dict(zip(RO, random.std(axis=0).tolist()))},
        note=("phi1..kappa2: the relative-orientation errors caused by the systematic errors "
              "(orientation bias and image-error fields; mean over models, orientation from the "
              "erroneous images against the orientation from the same images without the "
              "systematic errors); the random image errors cause random orientation errors per "
              "model besides (ro_errors_random). pa, pb: the injected x errors in the model's "
              "gauge (middle column 0). y errors, radial distortion and film deformation have no "
              "parameter of their own: they act through the orientation errors and leave the rest "
              "unmodelled."),
        blunders=[{"model": int(m), "point": lay.point_ids[p]}
                  for m, p in zip(model[blunder], point[blunder])],
        photos={pid: {"centre": lay.C[i].tolist()} for i, pid in enumerate(lay.photo_ids)})


def postcal_yaml(spec: SimSpec, with_sd: bool = False) -> dict[str, Any]:
    """The postcal.yaml that fits a simulated block.  The sd of a model coordinate are left
    out (estimated by solve), unless ``with_sd`` (a priori prediction of a planned block: the
    sd the simulation forms its models with)."""
    sd = ({"sd_xy": spec.formation.model_sd_xy, "sd_z": spec.formation.model_sd_z}
          if with_sd else {})
    return {"camera": {"focal_length": spec.flight.focal_length},
            "model": {"y_convention": spec.formation.y_convention, **sd},
            "p_field": {"rows": spec.points.rows, "x_node": round(spec.x_node, 3),
                        "y_node": round(spec.y_node, 3)}}
