"""Make docs/report.png: report.html of a simulated block as a reviewer reads it (the result,
the parameter table with the combined ones, the junction histograms with their RMS and the
model deformation beside what survives the adjustment), shot by headless Chromium.

    python docs/report_screenshot.py        # needs chromium on the PATH and matplotlib

The block is that of samples/photo/sim.yaml (postcal simulate), solved by the default run with
its control; the page is shot at 1100 px wide, and the page down to the histograms and the
deformation figure are put one above the other at 75 %.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from click.testing import CliRunner
from PIL import Image

from postcal.cli import main

ROOT = Path(__file__).resolve().parent.parent
WIDTH, HEIGHT = 1100, 9000


def _run(*args: object) -> None:
    r = CliRunner().invoke(main, [str(a) for a in args])
    if r.exit_code != 0:
        sys.exit(r.output)


def _figure_boxes(img: np.ndarray) -> list[tuple[int, int]]:
    """(top, bottom) of every figure of the page: the rows of its light grey border."""
    grey = (np.abs(img.astype(int) - 221).sum(axis=2) < 6).sum(axis=1) > 0.55 * img.shape[1]
    rows = np.flatnonzero(grey)
    edges = [int(rows[0])] + [int(b) for a, b in zip(rows[:-1], rows[1:]) if b - a > 5]
    return list(zip(edges[::2], edges[1::2]))


def main_() -> None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        sys.exit("chromium is needed (apt-get install chromium)")
    here = Path.cwd()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        os.chdir(tmp)  # the page names the block as the user gave it: sim/block.csv
        try:
            _run("-q", "simulate", "--config", ROOT / "samples" / "photo" / "sim.yaml", "--out",
                 "sim")
            _run("-q", "solve", "sim/block.csv", "--config", "sim/postcal.yaml", "--control",
                 "sim/control.csv", "--report", "report.json")
            _run("-q", "report", "report.json", "--out", "figures")
        finally:
            os.chdir(here)
        shot = tmp / "page.png"
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        "--no-first-run", "--disable-background-networking", "--disable-sync",
                        "--disable-component-update", f"--user-data-dir={tmp / 'profile'}",
                        f"--screenshot={shot}", f"--window-size={WIDTH},{HEIGHT}",
                        (tmp / "figures" / "report.html").as_uri()],
                       check=True, capture_output=True, timeout=300)
        page = Image.open(shot).convert("RGB")
    boxes = _figure_boxes(np.asarray(page))
    hist, deform = boxes[0], boxes[3]  # histograms, vectors before, after, deformation
    # the page down to the histograms (result, parameters, warnings, strips, blunders), then
    # the deformation figure
    parts = [page.crop((0, 0, WIDTH, hist[1] + 30)),
             page.crop((0, deform[0] - 24, WIDTH, deform[1] + 30))]
    out = Image.new("RGB", (WIDTH, sum(p.size[1] for p in parts) + 24), "white")
    y = 0
    for p in parts:
        out.paste(p, (0, y))
        y += p.size[1] + 12
    small = out.resize((int(WIDTH * 0.75), int(out.size[1] * 0.75)), Image.LANCZOS)
    small.quantize(colors=160, method=Image.Quantize.MEDIANCUT).save(ROOT / "docs" / "report.png",
                                                                      optimize=True)
    print(f"docs/report.png: {small.size[0]} x {small.size[1]} px")


if __name__ == "__main__":
    main_()
