"""make bench: every row of the scale table in one run, each timing next to a pandas.read_csv
process of the same file.

    python bench/run.py [--quick | --full] [--work DIR] [--json FILE]

--quick (the default of make bench, under 10 minutes on 2 shared cores): the direct method at
100,000 models in two shapes, the rigorous method at 5,000 models in two shapes, postcal report
at 5,000 models, the report.json size, the start-up, and the growth of each stage at 10,000 and
100,000 models (direct) and 500 and 5,000 (rigorous).  --full adds the 1,000,000-model direct
block and the 100,000-model rigorous block (expect an hour, most of it simulating photos).

Every command runs as its own process (``postcal ...`` as a user types it, BLAS threads at the
default 1); its wall time and peak RSS (wait4) are measured; times are medians of 3 runs, except
that a command whose first run takes over 20 s is not repeated in --quick (marked "1 run").
The read_csv process (``python -c "import pandas; pandas.read_csv(f)"``, import included, as the
postcal process includes its own) is always run 3 times.  Blocks are kept in --work (default
/tmp/postcal-bench) and reused by later runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

PY = sys.executable
POSTCAL = str(Path(PY).parent / "postcal")
READ_CSV = [PY, "-c", "import sys, pandas; pandas.read_csv(sys.argv[1])"]


def run_once(cmd: list[str]) -> tuple[float, float, float]:
    """Wall time (s), peak RSS (MB) and CPU time (s, user + system) of one process.

    The CPU time is less sensitive than the wall time to the other processes of a shared
    machine (it still pays for their use of the caches)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{err[-2000:]}")
    return wall, usage.ru_maxrss / 1024, usage.ru_utime + usage.ru_stime


def timed(cmd: list[str], quick: bool, runs: int = 3) -> dict:
    """Median wall time and largest peak RSS over ``runs`` runs."""
    times, rss, cpu = [], [], []
    for i in range(runs):
        t, m, c = run_once(cmd)
        times.append(t)
        rss.append(m)
        cpu.append(c)
        if quick and i == 0 and t > 20:
            break
    return {"s": statistics.median(times), "runs": len(times), "rss_mb": max(rss),
            "cpu_s": statistics.median(cpu)}


def row(label: str, cmd: list[str], csv: Path, quick: bool, target: str, **extra) -> dict:
    r = timed(cmd, quick)
    base = timed([*READ_CSV, str(csv)], False)
    out = {"row": label, "postcal_s": r["s"], "postcal_cpu_s": r["cpu_s"], "runs": r["runs"],
           "rss_mb": r["rss_mb"], "read_csv_s": base["s"], "read_csv_cpu_s": base["cpu_s"],
           "ratio": r["s"] / base["s"], "cpu_ratio": r["cpu_s"] / base["cpu_s"], "target": target,
           **extra}
    solver = ""
    if "--report" in cmd:  # the factorisations of the solve, from its report
        try:
            rec = json.loads(Path(cmd[cmd.index("--report") + 1]).read_text()).get("solver") or {}
            out["factorisations"] = rec.get("factorisations")
            out["adjustments"] = rec.get("adjustments")
            if rec:
                solver = f", {rec.get('factorisations')} factorisations"
        except (OSError, ValueError):
            pass
    print(f"  {label}: {r['s']:.2f} s (cpu {r['cpu_s']:.2f} s; {r['runs']} "
          f"run{'s' if r['runs'] > 1 else ''}), read_csv {base['s']:.2f} s (cpu "
          f"{base['cpu_s']:.2f} s), ratio {out['ratio']:.1f} (cpu {out['cpu_ratio']:.1f}), peak "
          f"{r['rss_mb']:.0f} MB{solver}", flush=True)
    return out


def solve_cmd(folder: Path, method: str = "direct", control: bool = True) -> list[str]:
    """postcal solve as a user types it; the rigorous method with the folder's control.csv, or
    (``control`` False) in a free datum."""
    tag = method if control or method == "direct" else f"{method}-free"
    cmd = [POSTCAL, "solve", str(folder / "block.csv"), "--config", str(folder / "postcal.yaml"),
           "-o", str(folder / f"corrected-{tag}.csv"), "--report",
           str(folder / f"report-{tag}.json"), "--force", "-q", "--method", method]
    if method == "rigorous" and control:
        cmd += ["--control", str(folder / "control.csv")]
    return cmd


def stages(folder: Path, method: str) -> dict:
    """In-process time of each stage of postcal solve (one run, BLAS at 1 thread)."""
    code = f"""
import json, time, warnings, resource
from pathlib import Path
from postcal.threads import blas_threads
f = Path({str(folder)!r})
t = {{}}
t0 = time.perf_counter()
import postcal
from postcal.core import correction
import postcal.io.block, postcal.io.writers
from postcal.report.figure_data import report_figures  # the figure data: built after the solve
t['import'] = time.perf_counter() - t0
with blas_threads(1), warnings.catch_warnings():
    warnings.simplefilter('ignore')
    t0 = time.perf_counter(); cfg = postcal.read_config(f / 'postcal.yaml')
    block = postcal.read_block(f / 'block.csv'); t['read'] = time.perf_counter() - t0
    ctrl = postcal.read_control(f / 'control.csv', block) if {method!r} == 'rigorous' else None
    t0 = time.perf_counter(); res = postcal.solve(block, cfg, method={method!r}, control=ctrl)
    t['solve'] = time.perf_counter() - t0
    t0 = time.perf_counter(); tab = postcal.corrected_table(block, res.corrections)
    t['correct'] = time.perf_counter() - t0
    t0 = time.perf_counter(); postcal.write_csv(f / 'stage-out.csv', tab)
    t['write_csv'] = time.perf_counter() - t0
    t0 = time.perf_counter(); d = res.to_dict(report_figures(block, res))
    postcal.write_json(f / 'stage-report.json', d)
    t['report_json'] = time.perf_counter() - t0
t['models'] = block.n_models; t['strips'] = block.n_strips; t['rows'] = int(block.kind.size)
t['rss_mb'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(t))
"""
    out = subprocess.run([PY, "-c", code], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def startup(quick: bool) -> list[dict]:
    rows = []
    for label, cmd in (("python -c pass", [PY, "-c", "pass"]),
                       ("import postcal", [PY, "-c", "import postcal"]),
                       ("postcal --help", [POSTCAL, "--help"])):
        times = [run_once(cmd)[0] for _ in range(5)]
        rows.append({"row": label, "s": statistics.median(times)})
        print(f"  {label}: {statistics.median(times):.3f} s (median of 5)", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="the default: under 10 minutes")
    mode.add_argument("--full", action="store_true", help="also 1,000,000 (direct) and 100,000 "
                                                          "(rigorous) models")
    ap.add_argument("--work", type=Path, default=Path("/tmp/postcal-bench"))
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    ap.add_argument("--only", help="comma-separated row groups: direct,rigorous,report,startup,growth")
    args = ap.parse_args()
    quick = not args.full
    only = set(args.only.split(",")) if args.only else None
    from blocks import make

    def direct_block(strips: int, per: int, folder: Path) -> Path:
        return make("direct", strips, per, folder)

    def rigorous_block(strips: int, per: int, folder: Path) -> Path:
        return make("rigorous", strips, per, folder)


    w = args.work
    res: dict = {"mode": "quick" if quick else "full", "cpus": os.cpu_count(),
                 "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    t_start = time.perf_counter()

    def want(group: str) -> bool:
        return only is None or group in only

    print(f"make bench ({res['mode']}), {res['cpus']} cores, blocks in {w}", flush=True)
    d100 = w / "direct-1000x100"
    if want("direct") or want("report") or want("growth"):
        print("direct method (postcal solve -o corrected.csv --report report.json)", flush=True)
        direct_block(1000, 100, d100)
    if want("direct"):
        rows = [row("direct 100,000 models, 1000 strips of 100", solve_cmd(d100),
                    d100 / "block.csv", quick, "<= 4 x read_csv")]
        d1000 = w / "direct-100x1000"
        direct_block(100, 1000, d1000)
        rows.append(row("direct 100,000 models, 100 strips of 1000", solve_cmd(d1000),
                        d1000 / "block.csv", quick, "<= 4 x read_csv"))
        if not quick:
            d1m = w / "direct-10000x100"
            direct_block(10_000, 100, d1m)
            rows.append(row("direct 1,000,000 models, 10000 strips of 100", solve_cmd(d1m),
                            d1m / "block.csv", quick, "<= 4 x read_csv, <= 3 GB"))
        res["direct"] = rows
    r25 = w / "rigorous-200x25"
    if want("rigorous") or want("report"):
        print("rigorous method, the default run (postcal solve; free datum: no --control; with "
              "control: --control control.csv)", flush=True)
        rigorous_block(200, 25, r25)
    if want("rigorous"):
        rows = []
        # the blocks of the scale table: flat ground (one line of sidelap points between
        # neighbouring strips: a hinge at every junction of a free datum), then the bench's
        # photo block (30 m of relief)
        shapes = [(60, 25), (100, 25), (200, 25), (50, 100), (100, 100)]
        for strips, per in shapes:
            folder = w / f"flat-{strips}x{per}"
            make("flat", strips, per, folder)
            n = strips * per
            target = ("<= 6 s" if (strips, per) == (200, 25) else "<= 10 s" if (strips, per) == (50, 100)
                      else "<= 30 s, <= 2.5 GB" if n == 10_000 else "converges")
            for datum in ("free", "control"):
                rows.append(row(f"rigorous {n:,} models, {strips} strips of {per}, flat, {datum}",
                                solve_cmd(folder, "rigorous", control=datum == "control"),
                                folder / "block.csv", quick, target, datum=datum))
        # (the photo block with control only, as the scale table has it: in a free datum its
        # edge strip floats on a direction its relief hardly determines, and the adjustment
        # stops, naming it)
        rows.append(row("rigorous 5,000 models, 200 strips of 25, photo block (relief), control",
                        solve_cmd(r25, "rigorous"), r25 / "block.csv", quick, "<= 6 s",
                        datum="control"))
        r100 = w / "rigorous-50x100"
        rigorous_block(50, 100, r100)
        rows.append(row("rigorous 5,000 models, 50 strips of 100, photo block (relief), control",
                        solve_cmd(r100, "rigorous"), r100 / "block.csv", quick, "<= 10 s",
                        datum="control"))
        if not quick:
            for strips, per in ((1000, 100), (100, 1000)):
                rbig = w / f"rigorous-{strips}x{per}"
                rigorous_block(strips, per, rbig)
                for datum in ("free", "control"):
                    rows.append(row(f"rigorous 100,000 models, {strips} strips of {per}, {datum}",
                                    solve_cmd(rbig, "rigorous", control=datum == "control"),
                                    rbig / "block.csv", quick, "<= 10 min, <= 6 GB", datum=datum))
        res["rigorous"] = rows
    if want("report"):
        print("postcal report (figures and report.html) and report.json size", flush=True)
        rep = r25 / "report-rigorous.json"
        if not rep.exists():
            run_once(solve_cmd(r25, "rigorous"))
        res["report"] = [row("postcal report, 5,000 models (rigorous report)",
                             [POSTCAL, "report", str(rep), "--out", str(r25 / "figures"), "--force"],
                             r25 / "block.csv", quick, "<= 15 s")]
        drep = d100 / "report-direct.json"
        if not drep.exists():
            run_once(solve_cmd(d100))
        size = drep.stat().st_size / 1e6
        res["report_json_mb"] = size
        print(f"  report.json of the 100,000-model direct block: {size:.1f} MB (target <= 3 MB)",
              flush=True)
    if want("startup"):
        print("start-up (process wall time)", flush=True)
        res["startup"] = startup(quick)
    if want("growth"):
        print("growth of each stage (in-process, s)", flush=True)
        sizes = [("direct", 100, 100), ("direct", 1000, 100)]
        if not quick:
            sizes.append(("direct", 10_000, 100))
        sizes += [("rigorous", 20, 25), ("rigorous", 200, 25)]
        if not quick:
            sizes.append(("rigorous", 1000, 100))
        grow = []
        for method, strips, per in sizes:
            folder = w / f"{method}-{strips}x{per}"
            make(method, strips, per, folder)
            st = stages(folder, method)
            st["method"] = method
            grow.append(st)
            print(f"  {method:>8} {st['models']:>8} models {st['strips']:>6} strips: " + ", ".join(
                f"{k} {st[k]:.2f}" for k in ("read", "solve", "correct", "write_csv",
                                             "report_json")) + f"; peak {st['rss_mb']:.0f} MB",
                  flush=True)
        res["growth"] = grow
    res["bench_s"] = time.perf_counter() - t_start
    print(f"bench took {res['bench_s']:.0f} s", flush=True)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
