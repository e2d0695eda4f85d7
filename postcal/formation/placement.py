"""Placement of the formed models (steps 5 and 6 of :mod:`postcal.formation.form`): the
model bases, the strips split at failed models, intersection, and the models placed on the
approximate projection centres or chained along the strips and onto the control.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..core.block import listing
from ..core.parameters import FloatArray
from ..core.rotations import similarity
from ..errors import InputError
from . import orientation
from .inputs import Flight
from .relative import ModelOrientations


def bases(models: pd.DataFrame, flight: Flight, placement: str) -> np.ndarray:
    if placement != "centres":
        return np.ones(len(models))
    return np.array([np.linalg.norm(flight.centres[r] - flight.centres[le])
                     for le, r in zip(models["left"], models["right"])])


def _segments(models: pd.DataFrame, ok: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Strip id of every formed model: a failed model splits its strip into parts (S1, S1.2, ...);
    a part of one model cannot be ordered in block.csv and is left out (empty id)."""
    out = np.full(len(models), "", dtype=object)
    warns = []
    for sid, grp in models.groupby("strip", sort=False):
        idx = grp.index.to_numpy()
        parts, cur = [], []
        for i in idx:
            if ok[i]:
                cur.append(i)
            elif cur:
                parts.append(cur)
                cur = []
        if cur:
            parts.append(cur)
        for j, p in enumerate(parts):
            if len(p) < 2:
                warns.append(f"model {models['model'][p[0]]} is left out: the failed models "
                             "around it leave it alone in its part of the strip")
                continue
            out[p] = sid if j == 0 else f"{sid}.{j + 1}"
        if len(parts) > 1:
            warns.append(f"strip {sid} is split into {len(parts)} parts at failed models")
    return out, warns


def place(models: pd.DataFrame, pts: pd.DataFrame, used: np.ndarray, ro: ModelOrientations,
          xl: np.ndarray, xr: np.ndarray, f: float, flight: Flight, placement: str,
          y_convention: str, control: tuple[dict[str, str], dict[str, np.ndarray]],
          table_models: pd.DataFrame) -> tuple[pd.DataFrame, str, list[str]]:
    """Intersection and placement of the formed models: ``placement`` "centres", "chain" or
    "auto" (centres when every photo has one); returns the block, the placement used and the
    warnings."""
    kinds, ctrl_xyz = control
    photos = set(models["left"]) | set(models["right"])
    if placement == "auto":
        placement = "centres" if photos <= set(flight.centres) else "chain"
    if placement == "centres" and not photos <= set(flight.centres):
        missing = sorted(photos - set(flight.centres))
        raise InputError(f"{flight.source}: photo {listing(missing)} has no approximate "
                         "projection centre; give every photo a centre or place by chaining")
    strip_of, warns = _segments(models, ro.ok)
    keep = strip_of != ""
    table_models.loc[ro.ok & ~keep, "status"] = "left out"
    table_models.loc[ro.ok & ~keep, "note"] = "alone in its part of the strip"
    if keep.sum() < 2:
        raise InputError("fewer than two models could be formed in a row of one strip: nothing "
                         "to write; see the per-model notes (postcal form -v)")
    k = pts["k"].to_numpy()
    b = bases(models, flight, placement)
    sel = used & keep[k]
    q = orientation.intersect(np.nan_to_num(ro.theta), k[sel], xl[sel], xr[sel], f, b[k[sel]],
                           y_convention)
    kk, pid = k[sel], pts["point"].to_numpy()[sel]
    # model coordinates incl. the projection centres (0, 0, 0) and (b, 0, 0)
    mods = np.flatnonzero(keep)
    pc_q = np.zeros((2 * mods.size, 3))
    pc_q[1::2, 0] = b[mods]
    pc_k = np.repeat(mods, 2)
    pc_id = np.column_stack([models["left"].to_numpy()[mods],
                             models["right"].to_numpy()[mods]]).ravel()
    all_k = np.concatenate([pc_k, kk])
    all_q = np.vstack([pc_q, q])
    all_id = np.concatenate([pc_id, pid]).astype(object)
    all_kind = np.concatenate([np.full(pc_k.size, "pc", dtype=object),
                               np.array([kinds.get(str(p), "tie") for p in pid], dtype=object)])
    order = np.lexsort((np.concatenate([np.zeros(pc_k.size), np.ones(kk.size)]), all_k))
    all_k, all_q, all_id, all_kind = all_k[order], all_q[order], all_id[order], all_kind[order]
    if placement == "centres":
        X = _on_centres(models, all_k, all_q, flight)
    else:
        X, w = _chained(models, mods, strip_of, all_k, all_q, all_id, ctrl_xyz)
        warns += w
    block = pd.DataFrame({"strip": strip_of[all_k], "model": models["model"].to_numpy()[all_k],
                          "point": all_id, "kind": all_kind,
                          "x": X[:, 0], "y": X[:, 1], "z": X[:, 2]})
    unused = sorted(set(kinds) - set(pid))
    if unused:
        warns.append(f"control point {listing(unused)} is in no formed model")
    return block, placement, warns


def _on_centres(models: pd.DataFrame, k: np.ndarray, q: np.ndarray, flight: Flight) -> np.ndarray:
    """Ground coordinates: X = C_L + R_m q, R_m = [e_x e_y e_z], e_x along C_R - C_L, e_z the
    ground up made orthogonal to e_x, e_y = e_z x e_x (the model frame of docs/method.md)."""
    CL = np.array([flight.centres[p] for p in models["left"]])
    CR = np.array([flight.centres[p] for p in models["right"]])
    ex = CR - CL
    ex /= np.linalg.norm(ex, axis=1, keepdims=True)
    up = np.asarray(flight.up, dtype=float)
    ez = up - (ex @ up)[:, None] * ex
    ez /= np.linalg.norm(ez, axis=1, keepdims=True)
    ey = np.cross(ez, ex)
    R = np.stack([ex, ey, ez], axis=2)  # columns
    X: FloatArray = CL[k] + np.einsum("nij,nj->ni", R[k], q)
    return X


def _chained(models: pd.DataFrame, mods: np.ndarray, strip_of: np.ndarray, k: np.ndarray,
             q: np.ndarray, ids: np.ndarray, ctrl_xyz: dict[str, np.ndarray]
             ) -> tuple[np.ndarray, list[str]]:
    """Chain the models of each strip part by similarities on their common points (the shared
    projection centre and the points seen in three photos), join the strips by their common
    points, move the whole onto the full control if it holds three points."""
    warns = []
    X = q.copy()
    done = np.zeros(k.size, dtype=bool)
    start = np.searchsorted(k, np.arange(len(models) + 1))  # the rows are sorted by model
    for sid in pd.unique(strip_of[mods]):
        part = [m for m in mods if strip_of[m] == sid]
        for prev, m in zip(part[:-1], part[1:]):
            a, bm = np.arange(start[prev], start[prev + 1]), np.arange(start[m], start[m + 1])
            common, ia, ib = np.intersect1d(ids[a], ids[bm], return_indices=True)
            if common.size < 3:
                warns.append(f"models {models['model'][prev]} and {models['model'][m]} share "
                             f"{common.size} points; chained on fewer than 3: the placement is "
                             "poor")
                if common.size == 0:
                    continue
            if common.size >= 3:
                s, Rm, ms, md = similarity(X[bm[ib]], X[a[ia]])
                X[bm] = md + s * (X[bm] - ms) @ Rm.T
            else:
                X[bm] += X[a[ia]].mean(0) - X[bm[ib]].mean(0)
        rows = np.concatenate([np.arange(start[m], start[m + 1]) for m in part])
        if done.any():  # join onto what is placed: by the points they share
            placed = pd.DataFrame({"id": ids[done], "x": X[done, 0], "y": X[done, 1],
                                   "z": X[done, 2]}).groupby("id").mean()
            here = pd.DataFrame({"id": ids[rows], "x": X[rows, 0], "y": X[rows, 1],
                                 "z": X[rows, 2]}).groupby("id").mean()
            common = here.index.intersection(placed.index)
            if common.size >= 3:
                s, Rm, ms, md = similarity(here.loc[common].to_numpy(),
                                           placed.loc[common].to_numpy())
                X[rows] = md + s * (X[rows] - ms) @ Rm.T
            else:
                warns.append(f"strip {sid} shares fewer than 3 points with the strips before it: "
                             "left in its own frame")
        done[rows] = True
    if ctrl_xyz:
        here = pd.DataFrame({"id": ids, "x": X[:, 0], "y": X[:, 1], "z": X[:, 2]}).groupby("id").mean()
        controlled = [p for p in here.index if p in ctrl_xyz]
        if len(controlled) >= 3:
            s, Rm, ms, md = similarity(here.loc[controlled].to_numpy(),
                                       np.array([ctrl_xyz[p] for p in controlled]))
            X = md + s * (X - ms) @ Rm.T
        else:
            warns.append("fewer than 3 full control points in the block: the chained block is "
                         "left in the frame of its first model")
    return X, warns
