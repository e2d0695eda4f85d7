"""The direct method's command (read, solve, correct, write corrected.csv and report.json)
imports neither pandas nor scipy: their imports were 0.8 s of every run (issue 33), and pyarrow
imports pandas on its first numpy conversion unless postcal keeps to buffers
(postcal.core.table)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "samples" / "block"

RUN = """
import sys
from postcal.cli import main
try:
    main(sys.argv[1:], prog_name="postcal")
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
print("imported:", *sorted({m.split(".")[0] for m in sys.modules} & {"pandas", "scipy", "matplotlib"}))
"""


def test_a_direct_solve_imports_neither_pandas_nor_scipy(tmp_path):
    table = pd.read_csv(SAMPLE / "block.csv", dtype=str, keep_default_na=False)
    tie = (table["kind"] == "tie").to_numpy()
    row = int(tie.nonzero()[0][7])
    table.loc[row, "z"] = str(float(table.loc[row, "z"]) + 2.0)  # a blunder: the flags' path too
    table.to_csv(tmp_path / "block.csv", index=False)
    args = ["-q", "solve", str(tmp_path / "block.csv"), "--config", str(SAMPLE / "postcal.yaml"),
            "--method", "direct", "-o", str(tmp_path / "corrected.csv"), "--report",
            str(tmp_path / "report.json")]
    r = subprocess.run([sys.executable, "-c", RUN, *args], capture_output=True, text=True,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "imported:", r.stdout[-300:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["uncorrected_rows"]["blunder"] == 2  # the pair was found and its rows flagged
    out = pd.read_csv(tmp_path / "corrected.csv", keep_default_na=False)
    assert (out["correction_flag"] == "blunder").sum() == 2
