"""make bench (part 3): postcal batch over 200 sample-sized blocks, --jobs 1 against --jobs 2,
and a --resume of the finished batch (every block up to date: hashing inputs and outputs only).

Each block is a copy of samples/block (44 models); times are wall-clock seconds of the whole
command (process start, reading, solving, writing every output), medians of 3 runs.
"""

from __future__ import annotations

import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

N_BLOCKS = 200
ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    postcal = Path(sys.executable).parent / "postcal"
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "blocks"
        for i in range(N_BLOCKS):
            shutil.copytree(ROOT / "samples" / "block", src / f"b{i:03d}")
        blocks = sorted(str(p) for p in src.iterdir())
        times = {}
        for jobs in (1, 2):
            runs = []
            for r in range(3):
                out = Path(tmp) / f"out{jobs}-{r}"
                t0 = time.perf_counter()
                subprocess.run([str(postcal), "batch", *blocks, "--out", str(out), "--jobs",
                                str(jobs), "-q"], check=True, capture_output=True)
                runs.append(time.perf_counter() - t0)
            times[jobs] = statistics.median(runs)
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            subprocess.run([str(postcal), "batch", *blocks, "--out", str(Path(tmp) / "out2-0"),
                            "--jobs", "2", "-q", "--resume"], check=True, capture_output=True)
            runs.append(time.perf_counter() - t0)
        resume = statistics.median(runs)
    print(f"batch of {N_BLOCKS} blocks (samples/block, 44 models each), medians of 3:")
    for jobs, t in times.items():
        print(f"  --jobs {jobs}: {t:6.2f} s ({1000 * t / N_BLOCKS:.0f} ms per block)")
    print(f"  speed-up --jobs 2 / --jobs 1: {times[1] / times[2]:.2f} (2 cores)")
    print(f"  --resume, all {N_BLOCKS} up to date: {resume:6.2f} s")


if __name__ == "__main__":
    main()
