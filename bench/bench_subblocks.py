"""make bench-subblocks: the sub-block factorisation (postcal.linalg.subblocks) on the real reduced
model system N_mm of photo-simulated blocks of 100,000 models.

    python bench/bench_subblocks.py [--shapes 1000x100,100x1000] [--work DIR] [--json FILE]

N_mm is captured as in bench/bench_factor.py (the first block-wide reduction of the rigorous solve
with the RO-error unknowns, 12 per model; bench/blocks.py makes the blocks, which takes about 12
minutes each at 100,000 models).  Each row runs in its own process (BLAS at 1 thread) for its
peak RSS (VmHWM): the plan (the partition and the orders, once per pattern), one factorisation
(cpu and wall seconds), the memory held by the factor, one solve with 1 and with 10 right-hand
sides, B^T N^-1 B for 10 columns, the error of a solve (the step of one iterative refinement
relative to the solution; the residual itself says little at the scales of these unknowns), and
the diagonal blocks of N^-1 of every model (``--inverse``).  Rows: the default budget of held
factors (``KEEP_BYTES``: the sub-blocks beyond it are factorised again at each sweep) and every
factor held.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

ROWS = ("default budget", "all held")


def measure(path: Path, which: str, inverse: bool) -> dict:
    import numpy as np
    import scipy.linalg  # noqa: F401  (loaded before the thread limit, which binds loaded libraries)
    import scipy.sparse as sp
    from bench_factor import peak_mb
    from threadpoolctl import threadpool_limits

    from postcal.linalg import ordering, subblocks

    threadpool_limits(1)
    N = sp.load_npz(path).tocsc()
    n = N.shape[0]
    nm = 12 if n % 12 in (0, 5) else 7  # free datum: the first model's 7 held, 5 of its 12 left
    first = n % nm
    groups = (np.arange(n) + nm - first) // nm
    c0 = time.process_time()
    o = ordering.analyse(N, "subblocks", groups)
    t_plan = time.process_time() - c0
    keep = subblocks.KEEP_BYTES if which == "default budget" else 2**62
    c0, w0 = time.process_time(), time.perf_counter()
    f = subblocks.factorize_subblocks(N, o, N.diagonal(), keep=keep)
    t_f, w_f = time.process_time() - c0, time.perf_counter() - w0
    B = np.random.default_rng(0).normal(size=(n, 10))
    c0 = time.process_time()
    x = f.solve(B[:, 0])
    t_1 = time.process_time() - c0
    c0 = time.process_time()
    X = f.solve(B)
    t_10 = time.process_time() - c0
    c0 = time.process_time()
    f.quadratic(B)
    t_q = time.process_time() - c0
    dx = f.solve(B[:, 0] - N @ x)  # one step of iterative refinement: the error of x
    err = float(np.abs(dx).max() / np.abs(x).max())
    del X
    t_z = float("nan")
    if inverse:
        starts = first + nm * np.arange((n - first) // nm)
        c0 = time.process_time()
        f.inverse_blocks(starts, nm)
        t_z = time.process_time() - c0
    plan = o.template
    return {"n": n, "subblocks": len(plan.interiors), "interface": int(plan.interface.size),
            "plan_s": t_plan, "factor_cpu_s": t_f, "factor_wall_s": w_f,
            "held_gb": f.nbytes / 1e9, "held": f.held, "solve1_s": t_1, "solve10_s": t_10,
            "quadratic10_s": t_q, "inverse_s": t_z, "error": err, "rss_mb": peak_mb(),
            "method": f.info.method}


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--measure":
        print(json.dumps(measure(Path(sys.argv[2]), sys.argv[3], sys.argv[4] == "1")))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", default="1000x100,100x1000")
    ap.add_argument("--work", type=Path, default=Path("/tmp/postcal-bench"))
    ap.add_argument("--inverse", action="store_true", help="also every model's block of N^-1")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from blocks import make

    results = []
    print(f"{'block':>9} {'row':>14} {'K':>3} {'plan s':>6} {'factor cpu s':>12} {'wall s':>7} "
          f"{'held GB':>7} {'solve1 s':>8} {'solve10 s':>9} {'quad10 s':>8} {'inverse s':>9} "
          f"{'error':>8} {'peak MB':>8}", flush=True)
    for shape in args.shapes.split(","):
        strips, per = (int(v) for v in shape.split("x"))
        folder = args.work / f"rigorous-{strips}x{per}"
        make("rigorous", strips, per, folder)
        path = args.work / f"nmm-{strips}x{per}.npz"
        if not path.exists():  # in its own process, as the measurements
            subprocess.run([sys.executable, str(HERE / "bench_factor.py"), "--extract", str(folder),
                            str(path)], check=True)
        for which in ROWS:
            out = subprocess.run([sys.executable, __file__, "--measure", str(path), which,
                                  "1" if args.inverse else "0"],
                                 check=True, capture_output=True, text=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            r.update(block=shape, row=which)
            results.append(r)
            print(f"{shape:>9} {which:>14} {r['subblocks']:>3} {r['plan_s']:>6.1f} "
                  f"{r['factor_cpu_s']:>12.1f} {r['factor_wall_s']:>7.1f} {r['held_gb']:>7.2f} "
                  f"{r['solve1_s']:>8.2f} {r['solve10_s']:>9.2f} {r['quadratic10_s']:>8.2f} "
                  f"{r['inverse_s']:>9.1f} {r['error']:>8.1e} {r['rss_mb']:>8.0f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
