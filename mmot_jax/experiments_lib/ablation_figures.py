"""The ablation job's figures: BEV tracks (Fig. 3), a bar chart per table, training loss curves."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mmot_jax import figures
from mmot_jax.config import Settings
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib import ablation_cache as cache
from mmot_jax.experiments_lib import ablation_tables as tables_lib

SCENE_NAME_CHARS = 8  # nuScenes scene tokens are 32 hex digits: a prefix identifies them in a title


def pick_scene(gts: list, class_index: int, scene: int | None) -> int:
    """``scene`` if given, else the scene with the most ground-truth ids of the class (ties: first)."""
    if scene is not None:
        if not 0 <= int(scene) < len(gts):
            raise InputError(f"figures.bev.scene={scene}: the tracked split has {len(gts)} scenes")
        return int(scene)
    counts = [np.unique(g.track_id[g.valid & (g.label == class_index)]).size for g in gts]
    return int(np.argmax(counts))


def reported_tracks(outputs: Any, scene: int, class_index: int) -> dict[int, np.ndarray]:
    """{id: [n, 3] (frame, x, y)} of the boxes a tracker reported for one scene and class."""
    keep = np.asarray(outputs.reported[scene]) & (np.asarray(outputs.label[scene]) == class_index)
    return figures.track_points(np.asarray(outputs.box[scene]), np.asarray(outputs.track_id[scene]), keep)


def bev_figure(results: Mapping, s: Settings, labels: Mapping[str, str], fig_dir: Path,
               style: figures.FigureStyle) -> Path | None:
    """Fig. 3: detections | baseline | ours | GT of one scene and class; None if a row is missing."""
    bev = s.job.figures.bev
    category = bev.kitti_class_name if s.data.name == "kitti" else None
    base = results.get((bev.baseline_row, category))
    ours = results.get((bev.ours_row, category))
    if base is None or ours is None:
        return None
    ds = base.dataset
    name = category if category is not None else bev.class_name
    if name not in ds.classes:
        raise InputError(f"figures.bev.class_name={name!r}: not a class of the data {list(ds.classes)}")
    c = ds.classes.index(name)
    s = pick_scene(ds.gts, c, bev.scene)
    gt = ds.gts[s]
    det_keep = np.asarray(ds.dets.valid[s]) & (np.asarray(ds.dets.label[s]) == c)
    gt_tracks = figures.track_points(gt.box, gt.track_id, gt.valid & (gt.label == c))
    track_sets = {
        labels.get(base.spec.name, base.spec.name): reported_tracks(base.outputs, s, c),
        labels.get(ours.spec.name, ours.spec.name): reported_tracks(ours.outputs, s, c),
    }
    path = fig_dir / f"bev_{ds.metas[s].name}_{name}.png"
    title = f"scene {s} ({ds.metas[s].name[:SCENE_NAME_CHARS]}), {name}: BEV tracks, one colour per id"
    det_box, det_score = np.asarray(ds.dets.box[s]), np.asarray(ds.dets.score[s])
    return figures.bev_track_plot(det_box, det_score, det_keep, gt_tracks, track_sets, path, title, style)


def loss_figure(results: Mapping, fig_dir: Path, style: figures.FigureStyle) -> Path | None:
    """Training losses of every checkpoint the learned rows used (one figure); None if none."""
    histories: dict[str, list] = {}
    for r in results.values():
        ckpt = r.info.get("checkpoint")
        if not ckpt:
            continue
        label = r.info.get("mode", "") + (f" {r.category}" if r.category else "")
        if label in histories:
            continue
        metrics = json.loads((Path(ckpt).parent / cache.METRICS_FILE).read_text())
        histories[label] = metrics.get("epochs", [])
    if not histories:
        return None
    title = "training losses (train_metrics.json)"
    return figures.loss_curves(histories, fig_dir / "train_loss.png", title, style)


def make_figures(s: Settings, tables: Mapping[str, Mapping], labels: Mapping[str, str],
                 results: Mapping, fig_dir: Path) -> list[str]:
    """Write the configured figures into ``fig_dir``; returns their paths."""
    style = figures.style_from(s.job.figures.style)
    kitti = s.data.name == "kitti"
    written: list[Path] = []
    for table in s.job.figures.bars:
        if table not in tables:
            continue
        groups, series = tables_lib.bar_series(tables[table], kitti)
        named = {labels.get(r, r): v for r, v in series.items()}
        ylabel = "sAMOTA (%)" if kitti else "AMOTA"
        path = fig_dir / f"bars_{table}.png"
        written.append(figures.ablation_bars(groups, named, path, ylabel, str(table), style))
    for path in (bev_figure(results, s, labels, fig_dir, style), loss_figure(results, fig_dir, style)):
        if path is not None:
            written.append(path)
    return [str(p) for p in written]
