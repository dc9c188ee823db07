"""Held-out tuning of an ablation row's free tracker knobs, and the row's tracking at the chosen knobs.

Every row — baselines and learned rows alike — gets the same chance: its knobs (``tuning.grids`` of its
``tracker.distance``: T, min_hits, max_age, the score floor; the centre tracker's gate scale; the
IoU / GIoU thresholds) are chosen by ONE compiled grid sweep (:func:`.sweep_grid.run_grid`) on a tuning
split that is neither the split the modules train on nor the reported split, scored with the row's own
metric, and the row is then tracked once on the reported split at the chosen knobs.

- Synthetic world / nuScenes layout: the preset's ``tune`` split; with ``tuning.per_class`` each class
  takes its own best point (nuScenes AMOTA averages per-class AMOTA). Classes never interact in the
  tracker (a pair of different classes is never admissible; the slots they share never run out, as
  the ablation tracks a row again at twice the capacity while a new track does not fit), so tracking
  the reported split at the chosen points and keeping each class's tracks from its own point
  (:func:`compose_by_class`) is the tracker with per-class knobs.
- KITTI (one category per run, no third split): k-fold cross-validation over the train sequences
  (:func:`tune_kitti`): for each fold the covariances and modules are fitted on the other folds.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mmot_jax import datasets, runner, tracker, tracklet_filter
from mmot_jax import settings as st
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib import sweep_grid, sweep_report
from mmot_jax.metrics import kitti as kitti_metrics
from mmot_jax.metrics import nuscenes as nusc_metrics
from mmot_jax.types import TrackerConfig, TrackerParams, TrackOutputs

ID_STRIDE = 1_000_000  # track ids of class c's block in a composed output: id + c * ID_STRIDE


@dataclasses.dataclass
class Choice:
    """What the tuning chose for a row.

    Attributes:
      points: the distinct chosen grid points ({axis: value}).
      class_point: [C] index into ``points`` of each class's point.
      score: the tuning split's score at the choice (overall AMOTA: the mean of the classes' AMOTA).
      record: JSON record for tables.json ("split", "params", "score", grid size).
      tracklet_min_score: KITTI: the offline tracklet filter's threshold (None: no filter).
    """

    points: list[dict]
    class_point: list[int]
    score: float
    record: dict
    tracklet_min_score: float | None = None


def row_grid(s: Any, kitti: bool) -> sweep_grid.Grid:
    """The tuning grid of a row: ``tuning.kitti_grids`` (KITTI's folds) or ``tuning.grids`` (the
    world's tuning split), for its ``tracker.distance``."""
    tuning = s.job.tuning
    return grid_for(tuning.kitti_grids if kitti else tuning.grids, s.tracker.distance)


def grid_for(grids: Mapping[str, Mapping[str, Sequence[float]]], distance: str) -> sweep_grid.Grid:
    """The tuning grid of ``tracker.distance`` (``tuning.grids``)."""
    if distance not in grids:
        raise InputError(f"tuning.grids: no grid for tracker.distance={distance!r} (has {sorted(grids)})")
    return sweep_grid.make_grid(dict(grids[distance]))


def with_split(data: st.DataSettings, split: str) -> st.DataSettings:
    """The same dataset settings tracking ``split`` instead."""
    if not isinstance(data, st.WorldData):
        raise InputError(f"data.tune_split: a tuning split needs a synthetic world (data.name={data.name!r})")
    return dataclasses.replace(data, split=split)


def choose(points: list[dict], records: list[dict], classes: Sequence[str], per_class: bool) -> tuple:
    """(distinct points, class -> point index, score) from the grid's per-point metrics.

    With ``per_class`` each class takes the point of its best AMOTA (first of ties; a class without
    GT on the tuning split takes the overall best); the score is then the mean of those AMOTAs.
    """
    best = sweep_report.best_points(points, records, classes)
    overall = best[sweep_grid.OVERALL]
    if overall is None:
        raise InputError("tuning: no grid point has a finite AMOTA on the tuning split")
    if not per_class:
        return [overall["point"]], [0] * len(classes), float(overall["amota"])
    chosen: list[int] = []
    values = []
    for c in classes:
        pick = best["per_class"][c]
        index = overall["index"] if pick is None else pick["index"]
        chosen.append(index)
        value = records[index]["per_class"][c]["amota"]
        if np.isfinite(value):
            values.append(value)
    distinct = sorted(set(chosen))
    return ([points[g] for g in distinct], [distinct.index(g) for g in chosen],
            float(np.mean(values)) if values else float("nan"))


def tune_world(
    s: Any, base: TrackerParams, config: TrackerConfig, make_inputs: Any, run: st.RunSettings,
    classes: Sequence[str],
) -> Choice:
    """Tune a nuScenes-layout row on the tuning split.

    Args:
      s: the row's settings (data: WorldData; job.tuning).
      base: the row's tracker params (covariances from its own training split).
      config: static tracker config.
      make_inputs: (data settings, loaded split) -> runner.TrackerInputs of the row (baseline or
        learned, on that split's features).
      run: the scene layout.
      classes: the tracked classes.
    """
    tuning = s.job.tuning
    data = with_split(s.data, s.data.tune_split)
    ds = datasets.load_data(data)
    if tuple(ds.classes) != tuple(classes):
        raise InputError(f"tuning split classes {ds.classes} differ from the tracked classes {classes}")
    grid = row_grid(s, kitti=False)
    points = grid.points()
    inputs = make_inputs(data, ds)
    outputs, timing = sweep_grid.run_grid(inputs, sweep_grid.stack_params(base, grid), ds.dets, run)
    prepared = nusc_metrics.prepare_gt(nusc_metrics.read_json(datasets.gt_path(data), "GT"))
    records, _ = sweep_report.evaluate_grid(lambda g: sweep_grid.take_point(outputs, g), grid.size, ds.metas,
                                            prepared, classes)
    distinct, class_point, score = choose(points, records, classes, tuning.per_class)
    params = ({c: distinct[i] for c, i in zip(classes, class_point, strict=True)} if tuning.per_class
              else distinct[0])
    record = {"split": s.data.tune_split, "params": params, "score": score, "per_class": tuning.per_class,
              "grid": {"names": list(grid.names), "size": grid.size}, "timing_s": timing,
              "overflow": int(np.asarray(outputs.overflow).sum())}
    return Choice(distinct, class_point, score, record)


def track_choice(
    choice: Choice, base: TrackerParams, dets: Any, config: TrackerConfig, inputs: runner.TrackerInputs,
    run: st.RunSettings,
) -> tuple[TrackOutputs, dict]:
    """Track the reported split at the chosen points (one compiled call) and compose the classes."""
    tracker.validate_detections(dets, config)
    grid_points = [sweep_grid.point_params(base, p) for p in choice.points]
    stacked = jax.tree.map(lambda *x: jax.numpy.stack(x), *grid_points)
    outputs, timing = sweep_grid.run_grid(inputs, stacked, dets, run)
    per_point = [sweep_grid.take_point(outputs, g) for g in range(len(choice.points))]
    return compose_by_class(per_point, choice.class_point), timing


def compose_by_class(per_point: Sequence[TrackOutputs], class_point: Sequence[int]) -> TrackOutputs:
    """One TrackOutputs [S, T, C * M, ...]: block c holds class c's tracks of its point's outputs.

    Track ids of block c are offset by ``c * ID_STRIDE`` (unique across blocks); a single point with
    every class on it is returned unchanged.
    """
    if len(per_point) == 1:
        return per_point[0]
    blocks = []
    for c, g in enumerate(class_point):
        out = per_point[g]
        label = np.asarray(out.label)
        mine = label == c
        track_id = np.asarray(out.track_id)
        blocks.append(out.replace(
            reported=np.asarray(out.reported) & mine,
            track_id=np.where(mine & (track_id >= 0), track_id + c * ID_STRIDE, track_id),
        ))
    cat = lambda name: np.concatenate([np.asarray(getattr(b, name)) for b in blocks], axis=2)  # noqa: E731
    return TrackOutputs(
        box=cat("box"), vel=cat("vel"), track_id=cat("track_id"), score=cat("score"), label=cat("label"),
        reported=cat("reported"), det_index=cat("det_index"),
        overflow=np.max(np.stack([np.asarray(p.overflow) for p in per_point]), axis=0),
        pair_overflow=None if per_point[0].pair_overflow is None else np.max(
            np.stack([np.asarray(p.pair_overflow) for p in per_point]), axis=0),
    )


def kitti_folds(data: st.KittiData, folds: int) -> list[list[str]]:
    """The train sequences split into ``folds`` interleaved folds (sequence i goes to fold i mod k)."""
    seqs = datasets.kitti_sequences(data, data.train_split, explicit=False)
    if len(seqs) < folds:
        raise InputError(f"tuning.kitti_folds={folds}: the train split has only {len(seqs)} sequences")
    return [seqs[i::folds] for i in range(folds)]


def tune_kitti(
    s: Any, setup: Any, run: st.RunSettings, iou_threshold: str, scratch: Path,
) -> Choice:
    """Tune a KITTI row (one category) by k-fold cross-validation over the train sequences.

    For fold i, the covariances and the learned modules are fitted on the other folds and every grid
    point is scored by sAMOTA (at ``iou_threshold``) on fold i; the point of the best mean score wins.

    Args:
      s: the row's settings (data: KittiData; job.tuning).
      setup: fold data settings -> (TrackerParams, TrackerConfig, runner.TrackerInputs, loaded fold).
      run: the scene layout.
      iou_threshold: the metrics key of the table ("0.25").
      scratch: a folder for the grid points' result files (removed afterwards).
    """
    tuning = s.job.tuning
    grid = row_grid(s, kitti=True)
    points = grid.points()
    # filter axis: None (every tracklet kept) first, then the thresholds of the offline tracklet filter
    filters: list[float | None] = [None, *tuning.kitti_tracklet_min_score]
    scores = np.zeros((tuning.kitti_folds, grid.size, len(filters)))
    timing: dict[str, float] = {"compile_s": 0.0, "run_s": 0.0}
    folds = kitti_folds(s.data, tuning.kitti_folds)

    def score(ds: Any, outputs: TrackOutputs, folder: Path, held: list[str]) -> float:
        datasets.write_outputs(ds, outputs, folder)
        metrics = kitti_metrics.evaluate(folder / "results", root=s.data.root, seqs=held,
                                         category=s.data.category, iou_thresholds=(float(iou_threshold),))
        return metrics[next(iter(metrics))]["sAMOTA"]

    for i, held in enumerate(folds):
        fit = [q for j, f in enumerate(folds) if j != i for q in f]
        data = dataclasses.replace(s.data, split=s.data.train_split, sequences=held, train_sequences=fit)
        base, config, inputs, ds = setup(data)
        tracker.validate_detections(ds.dets, config)
        outputs, t = sweep_grid.run_grid(inputs, sweep_grid.stack_params(base, grid), ds.dets, run)
        timing = {k: timing[k] + t[k] for k in timing}
        for g in range(grid.size):
            point = sweep_grid.take_point(outputs, g)
            for k, threshold in enumerate(filters):
                kept, _ = tracklet_filter.filter_tracklets(point, threshold)
                scores[i, g, k] = score(ds, kept, scratch / f"fold{i}" / f"point{g}_{k}", held)
    shutil.rmtree(scratch, ignore_errors=True)
    mean = scores.mean(axis=0)  # [G, F]
    best, k_best = (int(v) for v in np.unravel_index(np.argmax(mean), mean.shape))  # ties: the first
    params = dict(points[best])
    if len(filters) > 1:
        params["tracklet_min_score"] = "off" if filters[k_best] is None else filters[k_best]
    record = {"split": f"train, {tuning.kitti_folds}-fold CV over sequences", "params": params,
              "score": float(mean[best, k_best]), "fold_scores": scores[:, best, k_best].tolist(),
              "folds": folds, "grid": {"names": list(grid.names), "size": grid.size,
                                       "tracklet_min_score": [("off" if f is None else f) for f in filters]},
              "timing_s": timing}
    return Choice([points[best]], [0], float(mean[best, k_best]), record, filters[k_best])
