"""Two batches started together on one --out (issue 29, R08): neither replaces the other's
outputs; every block folder holds the outputs of one run, consistent with its job.json."""

from __future__ import annotations

import json
import subprocess
import time

from postcal.batch.jobs import sha256_file

from ..cli.test_batch import small_blocks
from ..io.test_outputs import postcal_process


def test_two_batches_on_one_out_never_replace_each_other(tmp_path):
    """Two `postcal batch b00 ... b05 --out out` started together (no --force): at most one
    exits 0 (the other is refused at its start, or has its blocks refused where the first
    wrote; exit 2 either way), no traceback, and each block folder holds one run's complete
    outputs (job.json's hashes match every file) or none of them (R08: both exited 0 and the
    later replaced the other's outputs)."""
    folders = small_blocks(tmp_path / "in", 6)
    out = tmp_path / "out"
    args = ("batch", *folders, "--out", out, "--jobs", 1, "--method", "direct", "--config",
            tmp_path / "in" / "common.yaml")
    procs = [postcal_process(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(2)]
    results = []
    for p in procs:
        o, e = p.communicate(timeout=600)
        results.append((p.returncode, o.decode() + e.decode()))
    codes = sorted(c for c, _ in results)
    assert codes in ([0, 2], [2, 2]), results
    assert all("Traceback" not in text for _, text in results), results
    time.sleep(0.1)
    complete = 0
    for folder in sorted(out.glob("b*")):
        job = folder / "job.json"
        if not job.is_file():
            continue
        record = json.loads(job.read_text())
        for rel, digest in record["outputs"].items():
            assert sha256_file(folder / rel) == digest, (folder, rel)
        complete += 1
    assert complete >= 1
