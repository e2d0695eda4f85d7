"""Regenerate the sample blocks (deterministic): python samples/make_samples.py."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from postcal.io.writers import write_csv
from postcal.simulation import BlockSpec, simulate_block

HERE = Path(__file__).parent

# the parameters of docs/method.md section 6.3 (rad, um): pa13 = 8 um means pa1 = pa3 = 8 um
TRUE = {"phi1": 3e-4, "kappa1": -2e-4, "phi2": 1.5e-4, "omega2": 2.5e-4, "kappa2": -1.8e-4,
        "pa1": 8.0, "pa2": -5.0, "pa3": 8.0}

SAMPLES = {
    "strip": (BlockSpec(strips=1, photos=12, params=TRUE, model_noise=(0.02, 0.03), seed=1),
              "same-strip", "A single strip, flat ground, 3 tie rows, 2 cm / 3 cm model noise."),
    "block": (BlockSpec(strips=4, photos=12, params=TRUE, relief=40.0, alternate=True,
                        azimuth=35.0, origin=(512345.0, 5123456.0, 250.0), pc_jitter=5.0,
                        model_noise=(0.02, 0.03), seed=2),
              "all", "Four strips flown in alternate directions at azimuth 35 deg on a national "
              "grid, 40 m relief, 2 cm / 3 cm model noise; cross-strip pairs used."),
}


def main() -> None:
    for name, (spec, pairs, text) in SAMPLES.items():
        out = HERE / name
        out.mkdir(exist_ok=True)
        table, truth = simulate_block(spec)
        for f in ("block.csv", "truth.json", "postcal.yaml"):
            (out / f).unlink(missing_ok=True)
        write_csv(out / "block.csv", table)
        truth.pop("points")
        truth["description"] = text
        (out / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
        sxy, sz = spec.model_noise
        config = {
            "camera": {"focal_length": spec.focal_length},
            "model": {"y_convention": spec.y_convention, "sd_xy": sxy, "sd_z": sz},
            "p_field": {"rows": spec.rows, "x_node": round(spec.x_node, 6),
                        "y_node": round(spec.y_node, 6)},
            "estimation": {"pairs": pairs},
        }
        (out / "postcal.yaml").write_text(f"# {text}\n" + yaml.safe_dump(config, sort_keys=False))


if __name__ == "__main__":
    main()
