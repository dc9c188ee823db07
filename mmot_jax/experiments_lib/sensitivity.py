"""Where the learned modules pay off: the tuned ablation over a grid of two world axes.

Axes (``conf/sensitivity.yaml``):

- **feature informativeness** k: the world's latent nuisance terms (``latent.nuisance3d`` /
  ``nuisance2d``) divided by k and its objectness shifts (``latent.objectness_shift3d`` / ``2d``)
  multiplied by k, so one scalar makes the features more (k > 1) or less (k < 1) telling about
  identity and about real-versus-false detections; k = 1 is the preset's world.
- **covariance mismatch**: the ``covariance`` group of every row — ``estimate`` (fitted on the
  world's train split) or ``pt2020`` (PT-2020's published nuScenes values: a mis-fitted distance).

Each cell is one tuned ablation run (:func:`mmot_jax.experiments_lib.ablation.run_ablation`, every row
tuned on the tuning split, learned rows over ``ablation.seeds`` seeds). Its number is the gap between
the best learned row and the tuned baseline in overall AMOTA on the reported split, where "best" is
chosen by the rows' tuning-split scores (never by the reported split), with that row's seed spread.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mmot_jax import figures
from mmot_jax.data.synthetic_config import LatentConfig
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib import ablation_tables as tables_lib
from mmot_jax.io import atomic_write_json
from mmot_jax.settings import SensitivityJob

# (overrides of one cell) -> the ablation's result dict ({"tables": ...}), run into the given folder
RunCell = Callable[[Sequence[str], Path], dict]


def informativeness_overrides(k: float, latent: LatentConfig = LatentConfig()) -> list[str]:
    """Hydra overrides of the world's latent terms for informativeness ``k`` (module docstring)."""
    if not k > 0:
        raise InputError(f"informativeness: values must be > 0, got {k}")

    def vec(values: Sequence[float]) -> str:
        return "[" + ",".join(f"{v / k:.6g}" for v in values) + "]"

    return [
        f"++data.world.latent.nuisance3d={vec(latent.nuisance3d)}",
        f"++data.world.latent.nuisance2d={vec(latent.nuisance2d)}",
        f"++data.world.latent.objectness_shift3d={latent.objectness_shift3d * k:.6g}",
        f"++data.world.latent.objectness_shift2d={latent.objectness_shift2d * k:.6g}",
    ]


def cell_gap(table: dict, baseline: str, learned_rows: Sequence[str]) -> dict:
    """The best learned row (by tuning score) against the baseline in one cell's tuned table."""
    if baseline not in table:
        raise InputError(f"sensitivity: the cell's table has no baseline row {baseline!r}")
    candidates = [r for r in learned_rows if r in table and "tuned" in table[r]]
    if not candidates:
        raise InputError(f"sensitivity: none of the learned rows {list(learned_rows)} was tuned in the cell")
    best = max(candidates, key=lambda r: float(table[r]["tuned"]["score"]))
    entry, base = table[best], table[baseline]
    spread = (entry.get("std") or {}).get(tables_lib.OVERALL)
    return {
        "best_row": best,
        "gap": float(entry[tables_lib.OVERALL]) - float(base[tables_lib.OVERALL]),
        "spread": None if spread is None else float(spread),
        "learned": float(entry[tables_lib.OVERALL]),
        "baseline": float(base[tables_lib.OVERALL]),
        "tuning_scores": {r: float(table[r]["tuned"]["score"]) for r in candidates},
        "rows": {r: float(table[r][tables_lib.OVERALL]) for r in (*candidates, baseline)},
    }


CELL_FILE = "cell.json"  # a finished cell's overrides, written after its tables.json


def finished_cell(folder: Path, overrides: Sequence[str]) -> dict | None:
    """A cell finished earlier in ``folder`` with the same overrides (an interrupted or split study
    goes on from there), as run_ablation's result ({"tables": ...}); else None."""
    try:
        done = json.loads((folder / CELL_FILE).read_text())
        tables = json.loads((folder / "tables.json").read_text())
    except (OSError, ValueError):
        return None
    if done.get("overrides") != list(overrides):
        return None
    return {"tables": tables}


def run_sensitivity(job: SensitivityJob, run_cell: RunCell, out_dir: str | Path, files: Any) -> dict:
    """Run every cell and write ``sensitivity.json`` and the heatmap.

    A cell already finished in its folder with the same overrides is read back, not run again: an
    interrupted study goes on where it stopped, and a study split over processes (e.g. one
    ``covariances=[...]`` value each, into the same folder) is joined by running it once more whole.

    Args:
      job: the study's settings.
      run_cell: runs one cell's ablation (its overrides on top of ``job.base``) into a folder.
      out_dir: the study's folder; ``files``: the SensitivityOutput names.
    Returns:
      The JSON content.
    """
    out_dir = Path(out_dir)
    ks, covs = list(job.informativeness), list(job.covariances)
    cells = [(i, j) for i in range(len(covs)) for j in range(len(ks))]
    gap = np.full((len(covs), len(ks)), math.nan)
    spread = np.full_like(gap, math.nan)
    records = []
    for i, j in tqdm(cells, desc="sensitivity cells", disable=not job.progress, unit="cell"):
        overrides = [*job.base, f"covariance={covs[i]}", *informativeness_overrides(ks[j])]
        folder = out_dir / files.cells / f"{covs[i]}_k{ks[j]:g}"
        result = finished_cell(folder, overrides)
        if result is None:
            result = run_cell(overrides, folder)
            atomic_write_json(folder / CELL_FILE, {"overrides": overrides})
        record = cell_gap(result["tables"]["table4"], job.baseline, job.learned_rows)
        gap[i, j] = record["gap"]
        spread[i, j] = math.nan if record["spread"] is None else record["spread"]
        records.append({"covariance": covs[i], "informativeness": ks[j], "dir": str(folder), **record})
    content = {
        "axes": {"informativeness": ks, "covariance": covs},
        "gap": gap.tolist(),
        "spread": spread.tolist(),
        "cells": records,
        "baseline": job.baseline,
        "learned_rows": list(job.learned_rows),
        "metric": "overall AMOTA, best learned row (by tuning score) - tuned baseline, reported split",
    }
    figure = figures.gap_heatmap(ks, covs, np.where(np.isfinite(gap), gap, np.nan), spread,
                                 "feature informativeness k", "covariance", out_dir / files.figure,
                                 title="AMOTA: best learned - tuned baseline")
    content["figure"] = str(figure)
    atomic_write_json(out_dir / files.json, content)
    return content
