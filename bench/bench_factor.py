"""make bench-factor: the candidates for postcal.linalg.sparse on the real reduced model system N_mm.

    python bench/bench_factor.py [--full] [--work DIR]

N_mm is taken from adjustment.normals.reduce on photo-simulated blocks (postcal.simulation, seed 1) at
the first block-wide reduction of the rigorous solve with the RO-error unknowns (12 per model):
5,000 models as 200 strips of 25 and 50 strips of 100 (--full: also 20 strips of 250 and 800
strips of 25, 20,000 models).  Each candidate runs in its
own process (BLAS at 1 thread) for its peak RSS; the table gives the factorisation time
(ordering included), one solve with 1 and with 10 right-hand sides, the relative residual and
the peak RSS.  Candidates: SuperLU in natural order (what adjustment.py used), SuperLU with
MMD_AT_PLUS_A and COLAMD, reverse Cuthill-McKee + LAPACK banded Cholesky, postcal.linalg.sparse with
its cached ordering (second factorisation of the pattern) as "auto" chooses and as each of its
methods (banded, CHOLMOD through cvxopt if installed), the diagonal blocks of N^-1 of every
model (``Factor.inverse_blocks``, Takahashi on the factor; the time of the selected inverse
alone, its largest error in sd units against solves for 12 models in the note) and, if
installed, QDLDL (qdldl).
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

CANDIDATES = ("splu:NATURAL", "splu:MMD_AT_PLUS_A", "splu:COLAMD", "rcm+banded",
              "postcal.linalg.sparse (reused ordering)",
              "postcal.linalg.sparse banded", "postcal.linalg.sparse cholmod",
              "inverse_blocks auto", "inverse_blocks cholmod", "qdldl")


def extract(block_dir: Path, out: Path) -> Path:
    """N_mm of the first block-wide reduction of the rigorous solve of ``block_dir`` with the
    RO-error unknowns (12 per model: the image noise of photo-simulated blocks), else of the first
    block-wide one (7 per model), saved as .npz."""
    if out.exists():
        return out
    import warnings

    import scipy.sparse as sp

    import postcal
    import postcal.adjustment.normals as adj

    class Got(Exception):
        pass

    cfg = postcal.read_config(block_dir / "postcal.yaml")
    block = postcal.read_block(block_dir / "block.csv")
    ctrl = postcal.read_control(block_dir / "control.csv", block)
    real = adj.factorize

    first = []

    def capture(N, *args, **kwargs):
        if N.shape[0] >= 12 * (block.n_models - 1):  # block-wide with the RO-error unknowns
            sp.save_npz(out, sp.csc_matrix(N))
            raise Got
        if N.shape[0] >= 7 * (block.n_models - 1) and not first:  # block-wide, similarity only
            first.append(sp.csc_matrix(N))
        return real(N, *args, **kwargs)

    adj.factorize = capture
    warnings.simplefilter("ignore")
    try:
        postcal.solve(block, cfg, method="rigorous", control=ctrl)
        sp.save_npz(out, first[0])  # no reduction with RO-error unknowns
    except Got:
        pass
    return out


def peak_mb() -> float:
    """Peak RSS of this process since its exec (VmHWM; ru_maxrss would include the parent's)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def measure(path: Path, which: str) -> dict:
    import numpy as np
    import scipy.linalg as sla
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    N = sp.load_npz(path).tocsc()
    n = N.shape[0]
    B = np.random.default_rng(0).normal(size=(n, 10))
    extra = ""
    nm = 12 if n % 12 in (0, 5) else 7  # free datum: the first model's 7 held, 5 of its 12 left
    first = n % nm
    groups = (np.arange(n) + nm - first) // nm
    method = which.split()[-1] if which.startswith(("postcal.linalg.sparse ", "inverse_blocks ")) else "auto"
    method = "auto" if method == "ordering)" else method
    if which.startswith(("postcal.linalg.sparse", "inverse_blocks")):
        from postcal.linalg import sparse

        f = sparse.factorize(N, method=method, groups=groups)  # first: orders the pattern
    t0, c0 = time.perf_counter(), time.process_time()
    if which.startswith("splu:"):
        lu = spla.splu(N, permc_spec=which[5:], diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
        solve = lu.solve
        extra = f"nnz(L+U) {(lu.L.nnz + lu.U.nnz) / 1e6:.1f} M"
    elif which == "rcm+banded":
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        p = reverse_cuthill_mckee(N, symmetric_mode=True)
        A = N[p][:, p].tocoo()
        low = A.row >= A.col
        bw = int((A.row - A.col)[low].max())
        ab = np.zeros((bw + 1, n))
        ab[(A.row - A.col)[low], A.col[low]] = A.data[low]
        cb = sla.cholesky_banded(ab, lower=True, overwrite_ab=True, check_finite=False)

        def solve(b):
            x = np.empty_like(b)
            x[p] = sla.cho_solve_banded((cb, True), b[p], check_finite=False)
            return x

        extra = f"band {bw}"
    elif which.startswith("postcal.linalg.sparse"):
        f = sparse.factorize(N, method=method, groups=groups)
        solve = f.solve
        extra = f"{f.info.library}, {f.info.ordering}"
    elif which.startswith("inverse_blocks"):
        starts = first + nm * np.arange((n - first) // nm)
        Z = f.inverse_blocks(starts, nm)  # timed: the selected inverse alone
        solve = f.solve
    elif which == "qdldl":
        import qdldl

        s = qdldl.Solver(N)

        def solve(b):  # one right-hand side at a time: its API
            return s.solve(b) if b.ndim == 1 else np.column_stack([s.solve(c) for c in b.T])
    t_f, c_f = time.perf_counter() - t0, time.process_time() - c0
    if which.startswith("inverse_blocks"):  # against solves with unit vectors, 12 models
        pick = np.random.default_rng(0).choice(starts.size, min(12, starts.size), replace=False)
        ref = f._inverse_by_solves(starts[pick][:, None] + np.arange(nm))
        d = np.sqrt(np.einsum("kii->ki", ref))
        err = float(np.abs((Z[pick] - ref) / d[:, :, None] / d[:, None, :]).max())
        extra = f"{f.method}: {starts.size} blocks of {nm}, error {err:.1e} (sd units)"
    t0 = time.perf_counter()
    solve(B[:, 0])
    t_1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    X = solve(B)
    t_10 = time.perf_counter() - t0
    res = float(np.linalg.norm(N @ X - B) / np.linalg.norm(B))
    return {"n": n, "factor_s": t_f, "factor_cpu_s": c_f, "solve1_ms": 1e3 * t_1,
            "solve10_ms": 1e3 * t_10, "residual": res, "rss_mb": peak_mb(), "note": extra}


def available(which: str) -> bool:
    mod = {"postcal.linalg.sparse cholmod": "cvxopt", "inverse_blocks cholmod": "cvxopt", "qdldl": "qdldl"}.get(which)
    if mod is None:
        return True
    import importlib.util

    return importlib.util.find_spec(mod) is not None


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--measure":
        print(json.dumps(measure(Path(sys.argv[2]), sys.argv[3])))
        return
    if len(sys.argv) == 4 and sys.argv[1] == "--extract":
        extract(Path(sys.argv[2]), Path(sys.argv[3]))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--work", type=Path, default=Path("/tmp/postcal-bench"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from blocks import make

    shapes = [(200, 25), (50, 100)] + ([(20, 250), (800, 25)] if args.full else [])
    results = []
    print(f"{'block':>7} {'unknowns':>8} {'candidate':>33} {'factor s':>9} {'cpu s':>6} {'solve1 ms':>9} "
          f"{'solve10 ms':>10} {'residual':>9} {'peak MB':>8}  note", flush=True)
    for strips, per in shapes:
        folder = args.work / f"rigorous-{strips}x{per}"
        make("rigorous", strips, per, folder)
        path = args.work / f"nmm-{strips}x{per}.npz"
        if not path.exists():  # in its own process, as the measurements
            subprocess.run([sys.executable, __file__, "--extract", str(folder), str(path)],
                           check=True)
        for which in CANDIDATES:
            if not available(which):
                continue
            try:
                out = subprocess.run([sys.executable, __file__, "--measure", str(path), which],
                                     check=True, capture_output=True, text=True,
                                     timeout=900).stdout
                r = json.loads(out.strip().splitlines()[-1])
            except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
                print(f"{strips}x{per} {which}: failed ({type(exc).__name__})", flush=True)
                continue
            n = r.pop("n")
            r.update(block=f"{strips}x{per}", unknowns=n, candidate=which)
            results.append(r)
            print(f"{r['block']:>7} {n:>8} {which:>33} {r['factor_s']:>9.2f} {r['factor_cpu_s']:>6.2f} "
                  f"{r['solve1_ms']:>9.1f} {r['solve10_ms']:>10.1f} {r['residual']:>9.1e} "
                  f"{r['rss_mb']:>8.0f}  {r['note']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
