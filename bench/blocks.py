"""Blocks for make bench: synthetic blocks for the direct method, photo-simulated ones for the
rigorous method, written as block.csv (+ control.csv) and postcal.yaml in a folder.

numpy and pandas are imported inside the functions: the benchmark's parent process imports this
module and must stay small (see :func:`make`)."""

from __future__ import annotations

import json
import sys
import warnings
from dataclasses import replace
from pathlib import Path

PARAMS = {"phi1": 3e-4, "kappa1": -2e-4, "omega2": 2.5e-4, "pa2": -5.0}
GROUP = 2  # strips simulated together (they share their side-overlap tie rows), then repeated


def direct_block(strips: int, per_strip: int, out: Path) -> Path:
    """``strips`` strips of ``per_strip`` models: a simulated group of two strips (exact forward
    model, noise; postcal.simulation.simulate_block) repeated side by side with new ids.

    simulate_block builds one DataFrame per model (17 s for 10,000 models), so the block is
    made of copies of a small one; only the ids and the lateral position differ, which is all
    the solver's cost depends on.  Returns the block file.
    """
    import numpy as np
    import pandas as pd

    from postcal.io.writers import write_csv
    from postcal.simulation import BlockSpec, simulate_block

    out.mkdir(parents=True, exist_ok=True)
    path = out / "block.csv"
    if path.exists():
        return path
    group = min(GROUP, strips)
    spec = BlockSpec(strips=group, photos=per_strip + 1, model_noise=(0.02, 0.03), seed=1,
                     params=PARAMS)
    base, _ = simulate_block(spec)
    copies = strips // group
    n = len(base)
    prefix = pd.Series(np.repeat([f"G{k:05d}" for k in range(copies)], n))
    table = pd.DataFrame({
        "strip": prefix + np.tile(base["strip"].to_numpy(dtype=object), copies),
        "model": prefix + np.tile(base["model"].to_numpy(dtype=object), copies),
        "point": prefix + np.tile(base["point"].to_numpy(dtype=object), copies),
        "kind": np.tile(base["kind"].to_numpy(dtype=object), copies),
        "x": np.tile(base["x"].to_numpy(), copies),
        # one group beside the other: 2 x tie_offset between strip axes
        "y": np.tile(base["y"].to_numpy(), copies) + np.repeat(
            np.arange(copies) * group * 2 * spec.tie_offset, n),
        "z": np.tile(base["z"].to_numpy(), copies),
    })
    write_csv(path, table)
    (out / "postcal.yaml").write_text(json.dumps({
        "camera": {"focal_length": spec.focal_length},
        "p_field": {"x_node": spec.x_node, "y_node": spec.y_node}}))  # JSON is YAML
    return path


def flat_block(strips: int, per_strip: int, out: Path) -> Path:
    """:func:`rigorous_block` on flat ground: neighbouring strips share one line of points."""
    return rigorous_block(strips, per_strip, out, relief=0.0)


def rigorous_block(strips: int, per_strip: int, out: Path, relief: float | None = None) -> Path:
    """A block simulated from photos (postcal.simulation, seed 1): block.csv, control.csv and
    postcal.yaml in ``out``.  Returns the block file.

    Above 20,000 models the photos' attitude sd is 0.5 gon instead of 1: at 1 gon, 2 of 100,000
    models (seed 1, 1000 strips of 100) drew attitudes that leave fewer than 6 points in their
    overlap, and the simulator refuses such a model.  The cost of a solve does not depend on it.
    """
    from postcal import simulation
    from postcal.io.writers import write_csv, write_yaml

    out.mkdir(parents=True, exist_ok=True)
    path = out / "block.csv"
    if path.exists():
        return path
    warnings.simplefilter("ignore")
    spec = simulation.SimSpec(seed=1)
    attitude = spec.flight.attitude_sd if strips * per_strip <= 20_000 else 0.5
    spec = replace(spec, flight=replace(spec.flight, strips=strips, photos=per_strip + 1,
                                        attitude_sd=attitude))
    if relief is not None:
        spec = replace(spec, points=replace(spec.points, relief=relief))
    sim = simulation.simulate(spec)
    write_csv(out / "control.csv", sim.control)
    write_yaml(out / "postcal.yaml", simulation.postcal_yaml(spec))
    write_csv(path, sim.block)
    return path


def make(kind: str, strips: int, per_strip: int, out: Path) -> Path:
    """The block of ``kind`` ("direct", "rigorous" or "flat") in ``out``, made in a separate
    process.

    The benchmark's own process stays small: a child's peak RSS (ru_maxrss) starts from its
    parent's at fork time on Linux, so a parent that had simulated 5,000 models would inflate
    every measured peak.
    """
    import subprocess

    if not (out / "block.csv").exists():
        subprocess.run([sys.executable, __file__, kind, str(strips), str(per_strip), str(out)],
                       check=True)
    return out / "block.csv"


if __name__ == "__main__":
    kind, strips, per, folder = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
    {"direct": direct_block, "rigorous": rigorous_block, "flat": flat_block}[kind](strips, per, folder)
