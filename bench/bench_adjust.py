"""make bench (part 2): the independent-model adjustment and the rigorous solve.

Blocks simulated from photos (postcal.photosim) with strips of fixed length (25 models) and
more strips for more models: 500 and 5,000 models.  Each size runs in its own process so that
the peak memory (ru_maxrss) is its own; times are medians of 3 runs (5,000: 1 run of the rigorous
solve is repeated 3 times too, unless POSTCAL_BENCH_QUICK is set).
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import time
import warnings
from dataclasses import replace

SIZES = (500, 5000)
MODELS_PER_STRIP = 25


def measure(n_models: int) -> dict:
    import postcal
    from postcal import photosim
    from postcal.adjustment import adjust_block
    from postcal.reading import block_from_table

    warnings.simplefilter("ignore")
    spec = photosim.SimSpec(seed=1)
    spec = replace(spec, flight=replace(spec.flight, strips=n_models // MODELS_PER_STRIP,
                                        photos=MODELS_PER_STRIP + 1))
    t0 = time.perf_counter()
    sim = photosim.simulate(spec)
    t_sim = time.perf_counter() - t0
    cfg = postcal.config_from_mapping(photosim.postcal_yaml(spec))
    block = block_from_table(sim.block, "bench")
    ctrl = sim.control_points()
    runs = 1 if os.environ.get("POSTCAL_BENCH_QUICK") else 3
    t_adj, t_rig = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        adj = adjust_block(block, ctrl, cfg)
        t_adj.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        postcal.solve(block, cfg, method="rigorous", control=ctrl)
        t_rig.append(time.perf_counter() - t0)
    return {"models": block.n_models, "rows": int(block.kind.size), "strips": block.n_strips,
            "simulate_s": t_sim, "adjust_s": statistics.median(t_adj),
            "rigorous_s": statistics.median(t_rig), "iterations": adj.iterations,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--measure":
        print(json.dumps(measure(int(sys.argv[2]))))
        return
    rows = []
    for n in SIZES:
        out = subprocess.run([sys.executable, __file__, "--measure", str(n)], check=True,
                             capture_output=True, text=True).stdout
        rows.append(json.loads(out))
    print(f"{'models':>7} {'strips':>6} {'rows':>7} {'simulate s':>10} {'adjust s':>9} "
          f"{'rigorous s':>10} {'peak MB':>8}")
    for r in rows:
        print(f"{r['models']:>7} {r['strips']:>6} {r['rows']:>7} {r['simulate_s']:>10.2f} "
              f"{r['adjust_s']:>9.2f} {r['rigorous_s']:>10.2f} {r['peak_rss_mb']:>8.0f}")
    a, b = rows[0], rows[-1]
    k = b["models"] / a["models"]
    print(f"scaling {a['models']} -> {b['models']} models (x {k:.0f}): adjust x "
          f"{b['adjust_s'] / a['adjust_s']:.1f}, rigorous solve x {b['rigorous_s'] / a['rigorous_s']:.1f}; "
          "target: 5,000 models under 60 s, no worse than linear")


if __name__ == "__main__":
    main()
