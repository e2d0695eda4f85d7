"""A priori accuracy of post-calibration for a block (``postcal predict block``; docs/method.md
section 9), and its action :func:`run`: read a block or plan one, predict, write the JSON.

For the direct and the rigorous method: which parameters the block determines, their a priori
standard deviations and correlations (from the a priori sd of the observations in the
configuration), and the leakage G = Q T^T A^T P A_p of effects the parameters do not model into
each estimated parameter: every base parameter left out of the chosen set (pb terms, rows tied
together), radial distortion, and a model formed with the other Y convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..adjustment.adjust import control_map, observations
from ..adjustment.geometry_checks import named
from ..adjustment.iteration import iterate
from ..config import Config, config_from_mapping, require_focal_length
from ..core.block import KIND_PC, Block, Control
from ..core.design import displacement, ground_jacobian, pair_design
from ..core.geometry import Geometry, build_geometry
from ..core.parameters import UM_PER_MM, Parameterisation, base_names, paper_nine, parameterisation
from ..errors import InputError, SingularModels
from ..fit.fitter import tie_rows as _rows
from ..io.block import block_from_table, read_block
from ..io.configfile import read_config, read_yaml
from ..io.control import read_control
from ..io.writers import write_json
from ..report.prediction import render_prediction
from ..simulation import SimSpec, postcal_yaml, simulate, spec_from_mapping
from ..stats.estimability import select_auto
from ..stats.normals import Normals, normals, solve_normals
from .solve import PathLike, Source

RADIAL = "radial distortion (1 um at r = 100 mm)"


@dataclass(frozen=True)
class MethodPrediction:
    """A priori precision of one method on one block."""

    method: str  # "direct" or "rigorous"
    names: tuple[str, ...]  # the estimable set (auto) or the requested one
    sd: dict[str, float | None]  # a priori sd (rad, um); None: not estimable
    correlation: np.ndarray = field(repr=False)  # of the estimated parameters
    not_estimable: tuple[str, ...] = ()  # base parameters the data do not determine separately
    leakage: dict[str, dict[str, float]] = field(default_factory=dict)  # effect -> parameter -> bias per unit
    y_convention_leakage: dict[str, dict[str, float]] = field(default_factory=dict)  # true base param -> estimated

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "parameters": list(self.names), "sd": dict(self.sd),
                "correlation": np.round(self.correlation, 4).tolist(),
                "not_estimable": list(self.not_estimable), "leakage": self.leakage,
                "wrong_y_convention": self.y_convention_leakage}


@dataclass(frozen=True)
class BlockPrediction:
    source: str
    direct: MethodPrediction
    rigorous: MethodPrediction | None
    config: dict[str, Any]
    schemes: tuple[dict[str, Any], ...] = ()  # comparison of tie-point schemes (planned blocks)

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "direct": self.direct.to_dict(),
                "rigorous": self.rigorous.to_dict() if self.rigorous else None,
                "schemes": list(self.schemes), "config": self.config}

    def summary(self) -> str:
        return render_prediction(self.to_dict())


def _extra_columns(geom: Geometry, block: Block, rows: np.ndarray, y_convention: str) -> np.ndarray:
    """Ground displacement (n, 3, 1 + K) of unmodelled effects: radial distortion, then the
    difference of the other Y convention's Jacobian from the used one (K columns)."""
    f = geom.focal_length
    m = block.row_model[rows]
    mL, nL, mR, nR, h = geom.mL[rows], geom.nL[rows], geom.mR[rows], geom.nR[rows], geom.h[rows]
    b = geom.base[m]

    def radial(mm: np.ndarray, nn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = -f * mm, -f * nn
        # dr = 1 um (r/100)^3, i.e. dx = x r^2 / 100^3 um (r, x in mm), in mm
        k = (x * x + y * y) / 100.0 ** 3 / UM_PER_MM
        return (-(k * x) / f)[:, None], (-(k * y) / f)[:, None]

    dmL, dnL = radial(mL, nL)
    dmR, dnR = radial(mR, nR)
    rad = displacement(dmL, dnL, dmR, dnR, mL, nL, nR, h, b, y_convention)
    other = "mean" if y_convention == "left" else "left"
    J_used = ground_jacobian(geom, block, y_convention, rows=rows)
    J_other = ground_jacobian(geom, block, other, rows=rows)
    out = np.concatenate([np.einsum("nij,njk->nik", geom.R[m], rad), J_other - J_used], axis=2)
    out[~geom.active[rows]] = 0.0
    return out


def _method_prediction(method: str, N: np.ndarray, cfg: Config, f: float, K: int) -> MethodPrediction:
    """From the normal matrix of [base parameters | extra columns] (a priori unit weight)."""
    rows, tol = cfg.p_field.rows, cfg.estimation.rank_tolerance
    Nb = N[:K, :K]
    params = cfg.estimation.params
    if params in ("auto", "auto-significant"):
        param = select_auto(Nb, rows, f, tol)
    elif params == "paper":
        param = parameterisation(paper_nine(rows), rows)
    else:
        param = parameterisation(list(params), rows)
    est = solve_normals(Normals(Nb, np.zeros(K), 0.0, 1), param, f, tol)
    sd = {n: (float(np.sqrt(est.cofactor[i, i])) if est.estimable[i] else None)
          for i, n in enumerate(param.names)}
    keep = np.flatnonzero(est.estimable)
    Q = est.cofactor[np.ix_(keep, keep)]
    d = np.sqrt(np.diag(Q))
    corr = Q / np.outer(d, d) if keep.size else np.zeros((0, 0))
    T = param.T[:, keep]
    names = [param.names[i] for i in keep]
    leak = {}
    base = base_names(rows)
    modelled = Parameterisation.of(names, rows).T
    for j, b in enumerate(base):
        col = np.zeros(K)
        col[j] = 1.0
        # a base direction the chosen set reproduces exactly is modelled, not leaking
        coef, *_ = np.linalg.lstsq(modelled, col, rcond=None) if names else (np.zeros(0),)
        if names and np.allclose(modelled @ coef, col, atol=1e-9):
            continue
        g = Q @ (T.T @ Nb[:, j])
        leak[f"{b} (1 {'rad' if j < 5 else 'um'})"] = dict(zip(names, g.tolist()))
    g = Q @ (T.T @ N[:K, K])
    leak[RADIAL] = dict(zip(names, g.tolist()))
    Gy = Q @ (T.T @ N[:K, K + 1:K + 1 + K])
    yleak = {b: dict(zip(names, Gy[:, j].tolist())) for j, b in enumerate(base)}
    not_est = tuple(b for b in base if b not in names)
    return MethodPrediction(method, tuple(param.names), sd, corr, not_est, leak, yleak)


def predict_block(block: Block, config: Config, control: Control | None = None, rigorous: bool = True,
                  method_pairs: str | None = None) -> BlockPrediction:
    """A priori precision and leakage for the direct and (if ``rigorous``) the rigorous method.

    The a priori sd are those of one model coordinate (model.sd_xy, sd_z, the same settings
    ``solve`` reads); the direct method's discrepancies have sqrt(2) times them.
    """
    if config.model.sd_xy is None or config.model.sd_z is None:
        raise InputError("predict needs the a priori sd of one model coordinate: give model.sd_xy "
                         "and model.sd_z (m) in the configuration")
    sd_xy, sd_z = config.model.sd_xy, config.model.sd_z
    geom = build_geometry(block, require_focal_length(config), config.p_field)
    f = geom.focal_length
    K = 5 + 2 * config.p_field.rows
    rows_, J, pairs = _rows(block, geom, config, image=False)  # the sd alone
    active = np.flatnonzero(block.kind != KIND_PC)
    extra = _extra_columns(geom, block, active, config.model.y_convention)
    # direct: the pair design with the extra columns, whitened with the a priori sd
    pos = np.full(block.kind.size, -1)
    pos[active] = np.arange(active.size)
    use = rows_.same if (method_pairs or config.estimation.pairs) == "same-strip" else np.ones_like(rows_.same)
    full = np.concatenate([J, extra], axis=2)
    A, _ = pair_design(full, pos, pairs.select(use), block.xyz)
    Aw = (A / rows_.sd[None, :, None]).reshape(-1, full.shape[2])
    direct = _method_prediction("direct", normals(Aw, np.zeros(Aw.shape[0])).N, config, f, K)
    rig = None
    if rigorous:
        adj = config.adjustment
        ctrl, _, _ = control_map(block, control, adj)  # its findings: not a prediction's
        obs = observations(block.xyz, block.row_model, block.row_point,
                           np.arange(block.kind.size), ctrl, (sd_xy, sd_z))
        G = np.zeros((block.kind.size, 3, full.shape[2]))
        G[active] = full
        try:
            red = iterate(obs, None, adj.max_iterations, adj.convergence, G[obs.rows]).red
        except SingularModels as exc:  # named by id
            raise named(exc, block, obs) from None
        rig = _method_prediction("rigorous", red.normals.N, config, f, K)
    return BlockPrediction(block.source, direct, rig, config.to_dict())


SCHEMES: list[dict[str, Any]] = [{"rows": r, "pairs": p, "control": c} for r in (3, 5) for p in ("same-strip", "all")
           for c in ("ends", "perimeter")]


def compare_schemes(spec: SimSpec, config: Config | None = None) -> tuple[dict[str, Any], ...]:
    """A priori sd of the main parameters for tie-point schemes of a planned block (a sim spec):
    3 or 5 tie rows, same-strip or all pairs (direct method), control at the strip ends or along
    the perimeter (rigorous method).  The planned block is simulated without any error."""
    out = []
    clean = spec.without_systematic_errors()
    clean = replace(clean, errors=replace(clean.errors, noise=0.0))
    for scheme in SCHEMES:
        s = replace(clean, points=replace(clean.points, rows=scheme["rows"],
                                          control=scheme["control"]))
        sim = simulate(s)
        base = config if config is not None and config.model.sd_xy is not None else None
        cfg = config_from_mapping({**postcal_yaml(s, with_sd=base is None),
                                   "estimation": {"pairs": scheme["pairs"]}}, base=config)
        cfg = cfg.with_overrides(p_field={"rows": scheme["rows"], "x_node": s.x_node,
                                          "y_node": s.y_node})
        ctrl = sim.control_points()
        pred = predict_block(block_from_table(sim.block, "planned"), cfg, ctrl)
        assert pred.rigorous is not None  # predict_block(..., rigorous=True), the default
        out.append({**scheme, "direct": pred.direct.sd, "rigorous": pred.rigorous.sd})
    return tuple(out)


def run(block: Source | None = None, sim: PathLike | None = None, control: PathLike | None = None,
        config: PathLike | None = None, json: PathLike | None = None) -> BlockPrediction:
    """Predict ``block`` (with ``control`` for the rigorous method) or, with ``sim`` (a sim.yaml)
    instead, the block it plans, then also the tie-point schemes (:func:`compare_schemes`);
    written to ``json`` if given.  A planned block has the sd the simulation forms its models
    with, unless the configuration gives others."""
    ctrl: Control | None
    if sim is not None:  # not its truth value: --sim "" is given too (a missing file)
        spec = spec_from_mapping(read_yaml(sim), str(sim))
        cfg = read_config(config, config_from_mapping(postcal_yaml(spec, with_sd=True)))
        planned = simulate(spec)
        data = block_from_table(planned.block, f"planned block ({sim})")
        ctrl = planned.control_points()
    else:
        assert block is not None  # one of block and sim
        cfg = read_config(config)
        data = read_block(block)
        ctrl = read_control(control, data) if control else None
    pred = predict_block(data, cfg, ctrl)
    if sim is not None:
        pred = replace(pred, schemes=compare_schemes(spec, cfg))
    if json:
        write_json(json, pred.to_dict())
    return pred
