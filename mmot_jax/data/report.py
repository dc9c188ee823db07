"""What the readers kept and left out, per scene: the ``inputs`` record of ``summary.json``.

Readers note, on each scene's ``SceneMeta.extra``:

- ``"input_drops"``: ``{file: {reason: count}}``, rows a protocol leaves out (KITTI DontCare regions
  and label rows of other types, detections over a fixed capacity), never silently;
- ``"empty_files"``: input files of the scene that hold no row (a 0-byte detection file is legal,
  the sequence is then tracked as empty, but it is said);
- ``"counts"``: the nuScenes reader's counted skips (``mmot_jax.data.nuscenes.load_report``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

from mmot_jax.types import Detections, SceneGT, SceneMeta

logger = logging.getLogger(__name__)


def scene_counts(dets: Detections, gts: Sequence[SceneGT], metas: Sequence[SceneMeta]) -> dict:
    """Per-scene detection and GT counts and the rows the readers left out.

    Args:
      dets: padded detections [S, T, N] (NumPy or jnp leaves).
      gts: S ``SceneGT``.
      metas: S ``SceneMeta`` (``extra`` as in the module docstring).

    Returns:
      {"per_scene": {name: {"frames", "detections", "gt"[, "dropped", "empty_files", "reader_counts"]}},
       "dropped": {file: {reason: count}} over all scenes, "empty_files": [file]}.
    """
    valid = np.asarray(dets.valid)
    per_scene, dropped, empty = {}, {}, []
    for s, meta in enumerate(metas):
        entry: dict[str, Any] = {
            "frames": meta.num_frames,
            "detections": int(valid[s].sum()),
            "gt": int(np.asarray(gts[s].valid).sum()) if s < len(gts) else 0,
        }
        drops = {f: dict(r) for f, r in meta.extra.get("input_drops", {}).items() if r}
        if drops:
            entry["dropped"] = drops
            for f, reasons in drops.items():
                total = dropped.setdefault(f, {})
                for reason, n in reasons.items():
                    total[reason] = total.get(reason, 0) + int(n)
        files = list(meta.extra.get("empty_files", []))
        if files:
            entry["empty_files"] = files
            empty += files
        if "counts" in meta.extra:
            entry["reader_counts"] = meta.extra["counts"]
        per_scene[meta.name] = entry
    return {"per_scene": per_scene, "dropped": dropped, "empty_files": empty}


def input_message(counts: dict) -> str | None:
    """One console line for :func:`scene_counts`'s drops and empty files (None when there are none)."""
    parts = []
    if counts["empty_files"]:
        names = ", ".join(str(f) for f in counts["empty_files"])
        parts.append(f"{len(counts['empty_files'])} empty input file(s), tracked as empty: {names}")
    by_reason: dict[str, int] = {}
    for reasons in counts["dropped"].values():
        for reason, n in reasons.items():
            by_reason[reason] = by_reason.get(reason, 0) + n
    if by_reason:
        total = sum(by_reason.values())
        detail = ", ".join(f"{reason} {n}" for reason, n in sorted(by_reason.items()))
        parts.append(f"{total} input rows not used ({detail}; per file in summary.json)")
    return "; ".join(parts) if parts else None


def report_inputs(dets: Detections, gts: Sequence[SceneGT], metas: Sequence[SceneMeta]) -> dict:
    """:func:`scene_counts`, with its one-line message logged (Hydra prints it on the console)."""
    counts = scene_counts(dets, gts, metas)
    message = input_message(counts)
    if message:
        logger.warning(message)
    return counts
