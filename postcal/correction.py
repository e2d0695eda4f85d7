"""Correction of the model coordinates: P_corrected = P - R_m J u (docs/method.md section 4)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .reading import KIND_PC, Block


def corrections(J_active: np.ndarray, u_model: np.ndarray, block: Block) -> np.ndarray:
    """Correction (n, 3) added to every row, in metres: -R_m J u; zero for projection centres.

    ``J_active`` is the ground Jacobian of the rows that are not pc, in row order; ``u_model``
    (M, K) the base parameters applied to each model.
    """
    active = np.flatnonzero(block.kind != KIND_PC)
    out = np.zeros((block.kind.size, 3))
    out[active] = -np.einsum("nik,nk->ni", J_active, u_model[block.row_model[active]])
    return out


def corrected_table(block: Block, corr: np.ndarray) -> pd.DataFrame:
    """The input rows, in order, with corrected x, y, z and the correction dx, dy, dz.

    Every input column is kept.  If the input already carries dx, dy, dz (a corrected file
    corrected again) they accumulate, so they always give the total change from the original.
    """
    table = block.table.copy()
    xyz = block.xyz + corr
    for i, c in enumerate("xyz"):
        table[c] = xyz[:, i]
        d = "d" + c
        prior = pd.to_numeric(table[d], errors="coerce").fillna(0.0).to_numpy() if d in table else 0.0
        table[d] = prior + corr[:, i]
    return table
