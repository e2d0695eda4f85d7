"""Print the before/after table of the demo loop from the adjustment reports (JSON)."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(folder: str) -> None:
    d = Path(folder)
    rows = [("block as simulated (systematic errors)", "adjust-input.json"),
            ("direct method: corrected, re-adjusted", "adjust-direct.json"),
            ("rigorous method: corrected, re-adjusted", "adjust-rigorous.json"),
            ("reference: same block without systematic errors", "adjust-reference.json")]
    print(f"{'':<50}{'sigma0':>8}{'check-point RMSE (mm)':>30}")
    print(f"{'':<50}{'':>8}{'x':>10}{'y':>10}{'z':>10}")
    for label, name in rows:
        rep = json.loads((d / name).read_text())
        rmse = rep["check_points"]["rmse"]
        print(f"{label:<50}{rep['sigma0']:>8.3f}" + "".join(f"{1000 * rmse[k]:>10.1f}" for k in "xyz"))
    print(f"over {rep['check_points']['count']} check points; sigma0 with the a priori sd of the "
          "model coordinates in the sample's postcal.yaml")


if __name__ == "__main__":
    main(sys.argv[1])
