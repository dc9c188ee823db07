"""Configuration and the devkit's pre-processing (filters, track scores, interpolation) for nuScenes metrics.

Mirrors what nuscenes-devkit 1.2.0 does before its CLEAR-MOT accumulation (eval/common/loaders.py
``add_center_dist`` / ``filter_eval_boxes`` and eval/tracking/loaders.py ``create_tracks``), on flat
NumPy arrays instead of lists of ``TrackingBox`` objects:

1. range filter: BEV distance to the sample's ego pose < the class range (strict, as the devkit);
2. boxes with ``num_pts == 0`` dropped (GT, and predictions that carry the field);
3. predictions: each box's score replaced by the mean score of its track (scene, tracking_id), over
   the boxes that survived the filters, before interpolation;
4. gaps inside every track (GT and predictions) filled by linear interpolation between the closest
   boxes before and after. The devkit 1.2.0 passes the LEFT weight as ``right_ratio``
   (nuscenes-devkit issue #1141), so filled boxes lean to the wrong end for gaps of >= 2 frames;
   ``TrackingMetricsConfig.fix_interpolation`` switches to the correct weights.

Bike-rack filtering of bicycles/motorcycles needs the nuScenes map annotations, which the project's
GT JSON does not carry: it is not applied (the GT JSON should already exclude those boxes).

The row order of boxes inside a frame is kept exactly as the devkit builds its lists (submission or
GT JSON order, then interpolated boxes by their track's first appearance), because motmetrics'
carry-forward step resolves conflicts by row order and the Hungarian solver breaks ties by it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from mmot_jax.classes import NUSCENES_CLASS_RANGE, NUSCENES_CLASSES

# tracking_nips_2019.json values (nuscenes-devkit 1.2.0, eval/tracking/configs).
DIST_TH_TP = 2.0  # metres, centre distance for a true positive
MIN_RECALL = 0.1
NUM_THRESHOLDS = 40
MAX_BOXES_PER_SAMPLE = 500
METRIC_WORST: dict[str, float] = {
    "amota": 0.0,
    "amotp": 2.0,
    "recall": 0.0,
    "motar": 0.0,
    "mota": 0.0,
    "motp": 2.0,
    "mt": 0.0,
    "ml": -1.0,
    "faf": 500.0,
    "gt": -1.0,
    "tp": 0.0,
    "fp": -1.0,
    "fn": -1.0,
    "ids": -1.0,
    "frag": -1.0,
    "tid": 20.0,
    "lgd": 20.0,
}
# Hard-coded in the devkit's metrics.py (TID/LGD): approximate sample period of nuScenes keyframes.
SAMPLE_PERIOD_S = 0.5
# motmetrics' mostly-tracked / mostly-lost ratios (metrics.py).
MOSTLY_TRACKED_RATIO = 0.8
MOSTLY_LOST_RATIO = 0.2
GT_SCORE = -1.0  # TrackingBox default score of GT boxes
NO_NUM_PTS = -1  # TrackingBox default num_pts ("unknown": never filtered)
EMPTY_NUM_PTS = 0  # boxes with exactly zero lidar+radar points are dropped


@dataclasses.dataclass(frozen=True)
class TrackingMetricsConfig:
    """The devkit's tracking_nips_2019 configuration plus two documented deviations (off by default).

    Attributes:
      class_names: evaluated classes (sorted, as the devkit's ``TrackingConfig.class_names``).
      class_range: class -> max BEV distance to the ego pose (metres, strict ``<``).
      dist_th_tp: centre-distance match threshold (metres, pairs with ``d >= dist_th_tp`` never match).
      min_recall: lowest recall point of AMOTA/AMOTP.
      num_thresholds: number of recall points, ``linspace(min_recall, 1, num_thresholds)``.
      max_boxes_per_sample: more predicted boxes in one sample is an input error (as the devkit).
      metric_worst: value of unreachable recall points (-1: the devkit's count-dependent fallback).
      fix_interpolation: use the correct interpolation weights instead of the devkit 1.2.0 quirk.
      allow_missing_samples: treat GT samples absent from ``results`` as samples without predictions
        (the devkit refuses such submissions; so does this code unless this is set).
    """

    class_names: tuple[str, ...] = tuple(sorted(NUSCENES_CLASSES))
    class_range: Mapping[str, float] = dataclasses.field(default_factory=lambda: dict(NUSCENES_CLASS_RANGE))
    dist_th_tp: float = DIST_TH_TP
    min_recall: float = MIN_RECALL
    num_thresholds: int = NUM_THRESHOLDS
    max_boxes_per_sample: int = MAX_BOXES_PER_SAMPLE
    metric_worst: Mapping[str, float] = dataclasses.field(default_factory=lambda: dict(METRIC_WORST))
    fix_interpolation: bool = False
    allow_missing_samples: bool = False


@dataclasses.dataclass
class BoxArrays:
    """Flat boxes of all scenes (GT or predictions), in the devkit's per-frame list order.

    Attributes (n boxes):
      scene: [n] int64 scene index.
      frame: [n] int64 frame position in the scene.
      rank: [n] int64 position inside the frame's list (after interpolation, across classes).
      xy: [n, 2] float64 global BEV centre.
      cls: [n] int64 class index into ``config.class_names``.
      track: [n] int64 track index (scene, tracking_id), shared across classes like the devkit.
      score: [n] float64 (GT: -1).
      num_tracks: number of distinct tracks.
    """

    scene: np.ndarray
    frame: np.ndarray
    rank: np.ndarray
    xy: np.ndarray
    cls: np.ndarray
    track: np.ndarray
    score: np.ndarray
    num_tracks: int


def keep_mask(boxes: dict[str, np.ndarray], config: TrackingMetricsConfig) -> np.ndarray:
    """The devkit's filter_eval_boxes: in class range and not num_pts == 0.

    Args:
      boxes: parsed boxes (xy [n,2], ego [n,2], cls [n], num_pts [n]).
      config: metric configuration.

    Returns:
      [n] bool.
    """
    ranges = np.array([float(config.class_range[c]) for c in config.class_names])
    ego_translation = boxes["xy"] - boxes["ego"]
    # Same arithmetic as EvalBox.ego_dist: sqrt(sum(t[:2] ** 2)).
    ego_dist = np.sqrt(ego_translation[:, 0] ** 2 + ego_translation[:, 1] ** 2)
    return (ego_dist < ranges[boxes["cls"]]) & (boxes["num_pts"] != EMPTY_NUM_PTS)


def track_index(scene: np.ndarray, ids: list[str]) -> tuple[np.ndarray, int]:
    """Integer track index of (scene, tracking_id) pairs, numbered by first appearance.

    Returns:
      ([n] int64, number of tracks).
    """
    if not ids:
        return np.zeros(0, dtype=np.int64), 0
    _, id_code = np.unique(np.array(ids), return_inverse=True)
    key = scene * (int(id_code.max()) + 1) + id_code.reshape(-1)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    # Renumber by first appearance (stable, readable ids; not needed for correctness).
    rename = np.empty(len(first), dtype=np.int64)
    rename[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rename[inverse.reshape(-1)], len(first)


def _chronological(scene: np.ndarray, frame: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Permutation putting boxes in the devkit's iteration order (scene, frame, list position)."""
    return np.lexsort((rank, frame, scene))


def _track_mean_scores(
    track: np.ndarray, score: np.ndarray, order: np.ndarray, num_tracks: int
) -> np.ndarray:
    """Per-track mean score, bit-identical to ``np.mean`` of each track's scores in devkit order.

    Rows of a C-contiguous [tracks, L] matrix are reduced with the same pairwise summation as a 1-D
    ``np.mean``, so tracks are grouped by length and each group reduced at once.

    Returns:
      [num_tracks] float64 (NaN for tracks without boxes).
    """
    tr = track[order]
    sc = score[order]
    by_track = np.argsort(tr, kind="stable")
    tr, sc = tr[by_track], sc[by_track]
    counts = np.bincount(tr, minlength=num_tracks)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    means = np.full(num_tracks, np.nan)
    for length in np.unique(counts[counts > 0]):
        tracks_l = np.nonzero(counts == length)[0]
        block = sc[starts[tracks_l][:, None] + np.arange(length)[None, :]]
        means[tracks_l] = np.mean(np.ascontiguousarray(block), axis=1)
    return means


def interpolate_tracks(
    boxes: dict[str, np.ndarray], track: np.ndarray, timestamps: list[np.ndarray], fix: bool
) -> dict[str, np.ndarray]:
    """Fill gaps inside tracks as the devkit's ``interpolate_tracks`` and append the boxes.

    Args:
      boxes: filtered boxes: scene, frame, rank [n] int64, xy [n,2], cls [n], score [n].
      track: [n] track index.
      timestamps: per scene [T_s] int64 microseconds.
      fix: correct interpolation weights instead of the devkit 1.2.0 inverted ones.

    Returns:
      dict with the same keys plus ``track``; rows in devkit order, ``rank`` renumbered per frame.
    """
    order = _chronological(boxes["scene"], boxes["frame"], boxes["rank"])
    b = {k: v[order] for k, v in boxes.items()}
    tr = track[order]
    n = len(tr)
    # First-appearance order of each track: the iteration order of the devkit's tracks_by_id.
    first_seen = np.full(int(tr.max()) + 1 if n else 0, n, dtype=np.int64)
    np.minimum.at(first_seen, tr, np.arange(n))
    by_track = np.lexsort((b["frame"], tr))
    left, right = by_track[:-1], by_track[1:]
    gap = (tr[left] == tr[right]) & (b["frame"][right] - b["frame"][left] > 1)
    left, right = left[gap], right[gap]
    missing = b["frame"][right] - b["frame"][left] - 1
    pair = np.repeat(np.arange(len(left)), missing)
    step = np.arange(len(pair)) - np.repeat(np.cumsum(missing) - missing, missing) + 1
    li, ri = left[pair], right[pair]
    fill_frame = b["frame"][li] + step
    scene = b["scene"][li]
    # [S, T_max] timestamp table (padding never indexed: filled frames lie inside their scene).
    t_max = max((len(t) for t in timestamps), default=0)
    table = np.zeros((len(timestamps), t_max), dtype=np.int64)
    for s_index, t in enumerate(timestamps):
        table[s_index, : len(t)] = t
    t_fill = table[scene, fill_frame]
    t_left = table[scene, b["frame"][li]]
    t_right = table[scene, b["frame"][ri]]
    span = (t_right - t_left).astype(np.float64)
    # The devkit's weight of the RIGHT box is (t_right - t) / span, i.e. the left box's true weight.
    ratio = (t_right - t_fill).astype(np.float64) / span
    if fix:
        # Swap the weights (1 - devkit weight = (t - t_left) / span).
        ratio = 1.0 - ratio
    w = ratio[:, None]
    filled = {
        "scene": scene,
        "frame": fill_frame,
        "xy": (1.0 - w) * b["xy"][li] + w * b["xy"][ri],
        "cls": b["cls"][ri],
        "score": (1.0 - ratio) * b["score"][li] + ratio * b["score"][ri],
    }
    out = {k: np.concatenate([b[k], filled[k]]) for k in filled}
    out["track"] = np.concatenate([tr, tr[li]])
    # Interpolated boxes go after a frame's own boxes, ordered by their track's first appearance.
    is_fill = np.concatenate([np.zeros(n, dtype=np.int64), np.ones(len(li), dtype=np.int64)])
    within = np.concatenate([np.arange(n), first_seen[tr[li]]])
    final = np.lexsort((within, is_fill, out["frame"], out["scene"]))
    out = {k: v[final] for k, v in out.items()}
    out["rank"] = rank_in_frame(out["scene"], out["frame"])
    return out


def rank_in_frame(scene: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Position of each box within its (scene, frame) run; rows must be sorted by (scene, frame)."""
    n = len(scene)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    new_run = np.ones(n, dtype=bool)
    new_run[1:] = (scene[1:] != scene[:-1]) | (frame[1:] != frame[:-1])
    run_start = np.maximum.accumulate(np.where(new_run, np.arange(n), 0))
    return np.arange(n) - run_start


def create_tracks(
    parsed: dict[str, np.ndarray], timestamps: list[np.ndarray], config: TrackingMetricsConfig, gt: bool
) -> BoxArrays:
    """Filter, average track scores (predictions) and interpolate, as the devkit.

    Args:
      parsed: output of ``parse_gt`` / ``parse_predictions``.
      timestamps: per scene [T_s] int64.
      config: metric configuration.
      gt: True for GT (no score averaging).

    Returns:
      BoxArrays in devkit order.
    """
    keep = keep_mask(parsed, config)
    boxes = {k: parsed[k][keep] for k in ("scene", "frame", "rank", "xy", "cls")}
    track, num_tracks = parsed["track"][keep], parsed["num_tracks"]
    n = len(track)
    boxes["score"] = np.full(n, GT_SCORE) if gt else parsed["score"][keep]
    if not gt and n:
        order = _chronological(boxes["scene"], boxes["frame"], boxes["rank"])
        boxes["score"] = _track_mean_scores(track, boxes["score"], order, num_tracks)[track]
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return BoxArrays(empty, empty, empty, np.zeros((0, 2)), empty, empty, np.zeros(0), 0)
    out = interpolate_tracks(boxes, track, timestamps, config.fix_interpolation)
    return BoxArrays(out["scene"], out["frame"], out["rank"], out["xy"], out["cls"], out["track"],
                     out["score"], num_tracks)
