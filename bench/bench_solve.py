"""make bench: time `postcal solve` (library pipeline, read to write) against pandas.read_csv.

Blocks of 10,000 and 100,000 models: one simulated strip of 401 photos (400 models, exact
forward model with noise) repeated side by side with new ids.  Each size runs in its own process
so that the peak memory (ru_maxrss) belongs to it; times are medians of 3 runs.
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

SIZES = (10_000, 100_000)
PER_STRIP = 400


def make_block(n_models: int, path: Path) -> None:
    from postcal.simulate import BlockSpec, simulate_block

    spec = BlockSpec(strips=1, photos=PER_STRIP + 1, model_noise=(0.02, 0.03), seed=1,
                     params={"phi1": 3e-4, "kappa1": -2e-4, "omega2": 2.5e-4, "pa2": -5.0})
    strip, _ = simulate_block(spec)
    copies = []
    for k in range(n_models // PER_STRIP):
        t = strip.copy()
        t["strip"] = f"S{k:04d}"
        t["model"] = f"S{k:04d}" + t["model"]
        t["point"] = f"S{k:04d}" + t["point"]
        t["y"] = t["y"] + 4000.0 * k
        copies.append(t)
    from postcal.reading import write_csv

    write_csv(path, pd.concat(copies, ignore_index=True))


def measure(path: Path) -> dict:
    import postcal

    cfg = postcal.config_from_mapping({"camera": {"focal_length": 152.0},
                                       "p_field": {"x_node": 92.0, "y_node": 90.0}})
    reads, solves = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        pd.read_csv(path)
        reads.append(time.perf_counter() - t0)
        out = path.with_suffix(".out.csv")
        out.unlink(missing_ok=True)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            block = postcal.read_block(path)
            result = postcal.solve(block, cfg, method="direct")
            postcal.write_csv(out, postcal.corrected_table(block, result.corrections))
        solves.append(time.perf_counter() - t0)
    return {"rows": int(block.kind.size), "models": block.n_models,
            "read_csv_s": statistics.median(reads), "solve_s": statistics.median(solves),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--measure":
        print(json.dumps(measure(Path(sys.argv[2]))))
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in SIZES:
            path = Path(tmp) / f"block{n}.csv"
            make_block(n, path)
            out = subprocess.run([sys.executable, __file__, "--measure", str(path)],
                                 check=True, capture_output=True, text=True).stdout
            rows.append(json.loads(out))
    print(f"{'models':>8} {'rows':>9} {'read_csv s':>11} {'solve s':>9} {'ratio':>6} {'peak MB':>8}")
    for r in rows:
        print(f"{r['models']:>8} {r['rows']:>9} {r['read_csv_s']:>11.3f} {r['solve_s']:>9.3f} "
              f"{r['solve_s'] / r['read_csv_s']:>6.2f} {r['peak_rss_mb']:>8.0f}")
    a, b = rows[0], rows[-1]
    print(f"scaling {a['models']} -> {b['models']} models: solve time x "
          f"{b['solve_s'] / a['solve_s']:.1f} for x {b['models'] / a['models']:.0f} models")
    print("solve = read_block + solve + corrected_table + write_csv; medians of 3 runs; "
          "targets: ratio <= 3, linear scaling, peak < 1024 MB")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
