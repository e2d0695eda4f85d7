"""make accuracy: what limits the rigorous method on blocks simulated from photographs.

For seeds 1-6 of samples/photo/sim.yaml (4 strips of 16 photos): the check-point RMSE after
correction and re-adjustment divided by that of the same block simulated without systematic
errors (same noise), in X, Y, Z, with data snooping on (the default) and off, and with the true
parameters instead of the estimated ones; the good tie pairs snooping rejected; the largest
|estimate - truth| / sd of the parameters.  Prints the figures docs/validation.md quotes.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

import postcal
from postcal import simulation
from postcal.adjustment.plain import adjust_block
from postcal.core import correction, design, geometry
from postcal.core.block import KIND_PC
from postcal.core.parameters import base_names
from postcal.io.block import block_from_table
from postcal.io.configfile import read_yaml

ROOT = Path(__file__).resolve().parent.parent


def truth_of(name: str, truth: dict) -> float:
    return truth[name[:3]] if name[:2] in ("pa", "pb") and len(name) == 4 else truth[name]


def one(spec: simulation.SimSpec) -> dict:
    sim, clean = simulation.simulate(spec), simulation.simulate(spec.without_systematic_errors())
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    block, ctrl = block_from_table(sim.block, "sim"), sim.control_points()
    ref = np.array(clean.adjustment.check_rmse)
    out = {}
    for label, snooping in (("snooping on", True), ("snooping off", False)):
        r = postcal.solve(block, cfg.with_overrides(estimation={"snooping": snooping}),
                          method="rigorous", control=ctrl)
        out[label] = np.array(r.adjustment_after.check_rmse) / ref
        if snooping:
            out["rejected"] = len(r.blunders)
        else:
            truth = sim.truth["parameters"]
            out["max_z"] = max(abs(p.value - truth_of(p.name, truth)) / p.sigma
                               for p in r.block.parameters
                               if p.status.is_unknown)
    geom = geometry.build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    J = design.ground_jacobian(geom, block, cfg.model.y_convention,
                               rows=np.flatnonzero(block.kind != KIND_PC))
    u = np.array([sim.truth["parameters"][n] for n in base_names(cfg.p_field.rows)])
    corr = correction.corrections(J, np.tile(u, (block.n_models, 1)), block)
    out["true parameters"] = np.array(adjust_block(replace(block, xyz=block.xyz + corr), ctrl,
                                                   cfg).check_rmse) / ref
    return out


def main() -> None:
    warnings.simplefilter("ignore")
    base = simulation.spec_from_mapping(read_yaml(ROOT / "samples" / "photo" / "sim.yaml"))
    rows = {s: one(replace(base, seed=s)) for s in range(1, 7)}
    print("check-point RMSE / reference (same block without systematic errors), x y z")
    print(f"{'seed':>4}  {'snooping on':>17}  {'snooping off':>17}  {'true parameters':>17}"
          f"  {'rejected pairs':>14}  {'max |z|':>7}")
    for s, r in rows.items():
        cells = "  ".join(" ".join(f"{v:5.2f}" for v in r[k])
                          for k in ("snooping on", "snooping off", "true parameters"))
        print(f"{s:>4}  {cells}  {r['rejected']:>14}  {r['max_z']:>7.2f}")
    for k in ("snooping on", "snooping off", "true parameters"):
        rms = np.sqrt(np.mean([r[k] ** 2 for r in rows.values()], axis=0))
        print(f"RMS over seeds, {k:<16}: " + " ".join(f"{v:.2f}" for v in rms))


if __name__ == "__main__":
    main()
