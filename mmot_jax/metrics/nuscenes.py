"""nuScenes tracking metrics equal to nuscenes-devkit 1.2.0 ``TrackingEval`` (config tracking_nips_2019).

``evaluate(pred, gt)`` takes a tracking submission dict and the project's GT JSON dict and returns the
devkit's per-class and overall AMOTA, AMOTP, RECALL, MOTAR, GT, MOTA, MOTP, MT, ML, FAF, TP, FP, FN,
IDS, FRAG, TID, LGD. Entry points: ``evaluate`` (dicts), ``evaluate_files`` (JSON paths),
``prepare_gt`` + ``evaluate`` / ``evaluate_arrays`` (sweeps: GT parsed once, predictions as arrays).
The pipeline is the devkit's (``nuscenes_parse``: input validation; ``nuscenes_prep``: configuration
and pre-processing; ``nuscenes_clear``: the motmetrics events), vectorised over classes, scenes and
thresholds:

1. one accumulation with every prediction gives the scores of the MATCH events, from which each class's
   40 score thresholds are interpolated at recalls ``linspace(min_recall, 1, 40)`` (unreachable recalls
   are NaN thresholds);
2. one accumulation runs all distinct thresholds of all classes at once;
3. per threshold: MOTAR (clipped at 0), MOTA (clipped at 0), MOTP, FAF, recall, counts, MT/ML, FRAG,
   TID, LGD; AMOTA / AMOTP average MOTAR / MOTP over the 40 points (unreachable -> worst value); the
   other metrics are taken at the best-MOTA point (first of equal values, i.e. highest recall);
4. overall = NaN-mean over classes, except MT, ML, TP, FP, FN, IDS, FRAG (NaN-sum).

A class without GT gets NaN everywhere; a class with GT but no matched prediction gets the devkit's
worst values (FP, IDS, FRAG NaN). Not replicated: bike-rack filtering (needs the map annotations).
Bad input raises ``mmot_jax.errors.InputError`` (see ``nuscenes_parse.parse_predictions``); where the
devkit silently accepts undefined input (one tracking_id twice with one class in one sample) this
code raises instead. A submission without any box is evaluated (worst values) where the devkit
crashes in ``filter_eval_boxes``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from collections.abc import Mapping

import numpy as np

from mmot_jax.errors import InputError
from mmot_jax.metrics.nuscenes_clear import ClearEvents, accumulate, object_metrics
from mmot_jax.metrics.nuscenes_parse import (
    FrameIndex,
    index_frames,
    parse_gt,
    parse_predictions,
    predictions_from_arrays,
)
from mmot_jax.metrics.nuscenes_prep import (
    MOSTLY_LOST_RATIO,
    MOSTLY_TRACKED_RATIO,
    SAMPLE_PERIOD_S,
    BoxArrays,
    TrackingMetricsConfig,
    create_tracks,
)

__all__ = [
    "METRIC_NAMES", "MetricsTable", "PreparedGT", "TrackingMetricsConfig", "evaluate", "evaluate_arrays",
    "evaluate_boxes", "evaluate_files", "prepare_gt",
]

# The devkit's TRACKING_METRICS order.
METRIC_NAMES: tuple[str, ...] = (
    "amota", "amotp", "recall", "motar", "gt", "mota", "motp", "mt", "ml", "faf",
    "tp", "fp", "fn", "ids", "frag", "tid", "lgd",
)
# Metrics summed (not averaged) over classes in the overall row.
SUMMED_METRICS = frozenset({"mt", "ml", "tp", "fp", "fn", "ids", "frag"})
# Per-threshold metrics (everything except the two averages).
THRESHOLD_METRICS: tuple[str, ...] = tuple(m for m in METRIC_NAMES if m not in ("amota", "amotp"))
AVERAGED = {"amota": "motar", "amotp": "motp"}
FAF_SCALE = 100.0  # the devkit's FAF is false alarms per frame times 100
NO_WORST = -1.0  # metric_worst value meaning "count-dependent fallback"


@dataclasses.dataclass
class MetricsTable:
    """Tracking metrics, as the devkit's metrics_summary.json / metrics_details.json.

    Attributes:
      overall: metric name -> value (NaN where undefined).
      per_class: class -> metric name -> value.
      details: class -> {"confidence", "recall_hypo", per-threshold metric} -> [num_thresholds] list.
    """

    overall: dict[str, float]
    per_class: dict[str, dict[str, float]]
    details: dict[str, dict[str, list[float]]] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        """{"overall": {...}, "per_class": {class: {...}}} with NaN as None (JSON null)."""

        def clean(d: Mapping[str, float]) -> dict:
            return {k: (None if not np.isfinite(v) else float(v)) for k, v in d.items()}

        return {"overall": clean(self.overall), "per_class": {c: clean(m) for c, m in self.per_class.items()}}

    def to_text(self) -> str:
        """A per-class table plus the overall row, formatted like the devkit's printout."""
        columns = "".join(m.upper().rjust(TEXT_COL_WIDTH) for m in METRIC_NAMES)
        header = "class".ljust(TEXT_NAME_WIDTH) + columns
        lines = [header]
        for name, row in [*self.per_class.items(), ("overall", self.overall)]:
            cells = "".join(_format_metric(m, row[m]).rjust(TEXT_COL_WIDTH) for m in METRIC_NAMES)
            lines.append(name[:TEXT_NAME_WIDTH - 1].ljust(TEXT_NAME_WIDTH) + cells)
        return "\n".join(lines)


TEXT_NAME_WIDTH = 11
TEXT_COL_WIDTH = 8
# The devkit's print formats (tracking/utils.py metric_name_to_print_format).
PRINT_FORMATS = {**{m: "{:.3f}" for m in ("amota", "amotp", "motar", "recall", "mota", "motp")},
                 "tid": "{:.2f}", "lgd": "{:.2f}", "faf": "{:.1f}"}


def _format_metric(name: str, value: float) -> str:
    if not np.isfinite(value):
        return "nan"
    return PRINT_FORMATS.get(name, "{:.0f}").format(value)


def compute_thresholds(
    scores: np.ndarray, gt_count: int, config: TrackingMetricsConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Score thresholds at the recall points, as ``TrackingEvaluation.compute_thresholds``.

    Args:
      scores: [m] scores of the predictions in MATCH events with all predictions kept.
      gt_count: number of GT boxes of the class.
      config: metric configuration.

    Returns:
      (thresholds [num_thresholds], recalls [num_thresholds]) in the devkit's (reversed) order,
      NaN thresholds for recalls that are not reached.
    """
    n = config.num_thresholds
    rec_interp = np.linspace(config.min_recall, 1, n).round(12)
    if len(scores) == 0:
        return np.full(n, np.nan), np.full(n, np.nan)
    scores = np.sort(scores)[::-1]
    rec = np.arange(1, len(scores) + 1) / gt_count
    thresholds = np.interp(rec_interp, rec, scores, right=0)
    thresholds[rec_interp > rec.max()] = np.nan
    return thresholds[::-1].copy(), rec_interp[::-1].copy()


def _threshold_table(per_class: list[np.ndarray]) -> np.ndarray:
    """Distinct achieved thresholds of every class -> [C, K] (+inf padding: no prediction present)."""
    k_count = max([len(u) for u in per_class] + [1])
    table = np.full((len(per_class), k_count), np.inf)
    for c, u in enumerate(per_class):
        table[c, : len(u)] = u
    return table


def _threshold_values(
    ev: ClearEvents, objects: dict[str, np.ndarray], gt_count: np.ndarray
) -> dict[str, np.ndarray]:
    """Per-threshold metrics of the devkit (motmetrics + its custom metrics), each [K, C] float64."""
    tp = ev.matches.astype(np.float64)
    ids = ev.switches.astype(np.float64)
    fp = ev.false_positives.astype(np.float64)
    fn = ev.misses.astype(np.float64)
    num_objects = np.broadcast_to(gt_count.astype(np.float64), tp.shape)
    detections = tp + ids
    with np.errstate(invalid="ignore", divide="ignore"):
        recall_tp = tp / num_objects
        nominator = (fn + ids + fp) - (1 - recall_tp) * num_objects
        denominator = recall_tp * num_objects
        motar = np.where(denominator == 0, np.nan, np.maximum(0, 1 - nominator / denominator))
        mota = np.maximum(0, 1.0 - (fn + ids + fp) / num_objects)
        motp = np.where(detections == 0, np.nan, ev.dist_sum / detections)
        faf = fp / ev.frames * FAF_SCALE
        recall = detections / num_objects
    return {
        "recall": recall, "motar": motar, "gt": num_objects.copy(), "mota": mota, "motp": motp,
        "mt": objects["mt"], "ml": objects["ml"], "faf": faf, "tp": tp, "fp": fp, "fn": fn, "ids": ids,
        "frag": objects["frag"], "tid": objects["tid"], "lgd": objects["lgd"],
    }


def _worst_values(config: TrackingMetricsConfig, gt_count: int, gt_tracks: int) -> dict[str, float]:
    """The devkit's fallback when no recall point is reached (no MATCH at all)."""
    out = {}
    for name in THRESHOLD_METRICS:
        worst = float(config.metric_worst[name])
        if worst == NO_WORST:
            worst = {"ml": float(gt_tracks), "gt": float(gt_count), "fn": float(gt_count)}.get(name, np.nan)
        out[name] = worst
    return out


def _class_summary(curves: dict[str, np.ndarray], config: TrackingMetricsConfig) -> dict[str, float]:
    """Best-MOTA point and AMOTA/AMOTP of one class from its [num_thresholds] curves."""
    out = {name: np.nan for name in METRIC_NAMES}
    mota = curves["mota"]
    if not np.all(np.isnan(mota)):
        best = int(np.nanargmax(mota))
        for name in THRESHOLD_METRICS:
            out[name] = float(curves[name][best])
    for name, source in AVERAGED.items():
        values = np.array(curves[source], dtype=np.float64)
        if not np.all(np.isnan(values)):
            values[np.isnan(values)] = config.metric_worst[name]
            out[name] = float(np.mean(values))
    return out


def _overall(per_class: dict[str, dict[str, float]]) -> dict[str, float]:
    out = {}
    for name in METRIC_NAMES:
        data = np.array([m[name] for m in per_class.values()], dtype=np.float64)
        if name in SUMMED_METRICS:
            out[name] = float(np.nansum(data))
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", category=RuntimeWarning)
                out[name] = float(np.nanmean(data)) if len(data) else np.nan
    return out


def evaluate_boxes(gt: BoxArrays, pred: BoxArrays, config: TrackingMetricsConfig) -> MetricsTable:
    """Metrics from pre-processed boxes (``nuscenes_prep.create_tracks`` outputs).

    Args:
      gt: GT BoxArrays.
      pred: prediction BoxArrays (scores already track means).
      config: metric configuration.

    Returns:
      MetricsTable.
    """
    classes = config.class_names
    num_classes = len(classes)
    n = config.num_thresholds
    gt_count = np.bincount(gt.cls, minlength=num_classes)
    # 1. Scores of MATCH events with every prediction kept -> thresholds per class.
    ev_all = accumulate(gt, pred, np.full((num_classes, 1), -np.inf), config.dist_th_tp)
    matched = ev_all.pred_match[0]
    thresholds, recalls, distinct = [], [], []
    for c in range(num_classes):
        scores = pred.score[matched & (pred.cls == c)] if gt_count[c] else np.zeros(0)
        thr, rec = compute_thresholds(scores, int(gt_count[c]), config)
        thresholds.append(thr)
        recalls.append(rec)
        distinct.append(np.unique(thr[~np.isnan(thr)]))
    # 2. All distinct thresholds of all classes in one pass.
    table = _threshold_table(distinct)
    ev = accumulate(gt, pred, table, config.dist_th_tp)
    objects = object_metrics(gt, ev, num_classes, SAMPLE_PERIOD_S, MOSTLY_TRACKED_RATIO, MOSTLY_LOST_RATIO)
    values = _threshold_values(ev, objects, gt_count)
    gt_tracks = _gt_tracks_per_class(gt, num_classes)
    per_class, details = {}, {}
    for c, name in enumerate(classes):
        if gt_count[c] == 0:
            per_class[name] = {m: np.nan for m in METRIC_NAMES}
            details[name] = {}
            continue
        thr = thresholds[c]
        curves: dict[str, np.ndarray] = {}
        if len(distinct[c]) == 0:
            worst = _worst_values(config, int(gt_count[c]), int(gt_tracks[c]))
            curves = {m: np.full(n, worst[m]) for m in THRESHOLD_METRICS}
        else:
            # Each distinct threshold's values, repeated for equal thresholds, after the NaN points.
            reps = np.array([np.sum(thr == t) for t in distinct[c]])
            n_nan = int(np.isnan(thr).sum())
            for m in THRESHOLD_METRICS:
                v = np.repeat(values[m][: len(distinct[c]), c], reps)
                curves[m] = np.concatenate([np.full(n_nan, np.nan), v])
        per_class[name] = _class_summary(curves, config)
        details[name] = {"confidence": thr.tolist(), "recall_hypo": recalls[c].tolist(),
                         **{m: curves[m].tolist() for m in THRESHOLD_METRICS}}
    return MetricsTable(overall=_overall(per_class), per_class=per_class, details=details)


def recall_points(table: MetricsTable) -> dict:
    """How AMOTA splits into reach and quality: per class (and summed / pooled over the classes), the
    recall points reached (a finite MOTAR), their number, and the mean MOTAR over the reached ones.

    AMOTA of a class is ``reached / points * mean_motar``: a recall point that the lowest-score tracks
    no longer reach costs ``mean_motar / points`` of that class's AMOTA however good the rest is.

    Returns:
      {"per_class": {class: {"reached", "points", "mean_motar"}}, "overall": {"reached", "points",
      "mean_motar"}} (classes without GT left out; mean_motar None when nothing is reached).
    """
    per_class, reached, points, motar_sum = {}, 0, 0, 0.0
    for name, d in table.details.items():
        if "motar" not in d:
            continue
        m = np.asarray(d["motar"], np.float64)
        ok = np.isfinite(m)
        per_class[name] = {"reached": int(ok.sum()), "points": int(m.size),
                           "mean_motar": float(m[ok].mean()) if ok.any() else None}
        reached += int(ok.sum())
        points += int(m.size)
        motar_sum += float(m[ok].sum())
    overall = {"reached": reached, "points": points, "mean_motar": motar_sum / reached if reached else None}
    return {"per_class": per_class, "overall": overall}


def _gt_tracks_per_class(gt: BoxArrays, num_classes: int) -> np.ndarray:
    """[C] number of distinct GT track ids per class (the devkit's ML fallback)."""
    if len(gt.cls) == 0:
        return np.zeros(num_classes, np.int64)
    keys = np.unique(gt.track * num_classes + gt.cls)
    return np.bincount(keys % num_classes, minlength=num_classes)


@dataclasses.dataclass
class PreparedGT:
    """GT parsed and pre-processed once, for evaluating many submissions (sweeps).

    Attributes:
      frames: sample bookkeeping of the GT JSON.
      boxes: GT boxes after filtering and interpolation.
      config: the configuration they were prepared with.
    """

    frames: FrameIndex
    boxes: BoxArrays
    config: TrackingMetricsConfig


def prepare_gt(gt: Mapping, config: TrackingMetricsConfig | None = None) -> PreparedGT:
    """Parse and pre-process the GT JSON dict once (see ``evaluate``).

    Raises:
      InputError: malformed GT.
    """
    config = config or TrackingMetricsConfig()
    frames = index_frames(gt)
    boxes = create_tracks(parse_gt(gt, frames, config), frames.timestamps, config, gt=True)
    return PreparedGT(frames, boxes, config)


def evaluate(
    pred: Mapping, gt: Mapping | PreparedGT, config: TrackingMetricsConfig | None = None
) -> MetricsTable:
    """nuScenes tracking metrics of a submission, equal to nuscenes-devkit 1.2.0.

    Args:
      pred: tracking submission {"meta", "results": {sample_token: [box, ...]}}; box = {sample_token,
        translation [3], size [3] (w, l, h), rotation [4] (qw, qx, qy, qz), velocity [2], tracking_id,
        tracking_name, tracking_score}.
      gt: the project's GT JSON {"scenes": {scene: [box]}, "frames": {scene: [{sample_token, timestamp,
        frame_index}]}, "ego_poses": {sample_token: [x, y, z]}}; GT box as above without the score,
        plus optional num_pts. Or a ``PreparedGT`` from ``prepare_gt`` (parsed once for sweeps).
      config: TrackingMetricsConfig (default: tracking_nips_2019 with the devkit 1.2.0 quirks).

    Returns:
      MetricsTable (``.overall``, ``.per_class``, ``.details``, ``.to_json()``).

    Raises:
      InputError: malformed input (see ``nuscenes_parse.parse_predictions``).
    """
    if isinstance(gt, PreparedGT):
        if config is not None and config != gt.config:
            raise ValueError("evaluate: config differs from the one the PreparedGT was made with")
        prepared = gt
    else:
        prepared = prepare_gt(gt, config)
    config, frames = prepared.config, prepared.frames
    pred_boxes = create_tracks(parse_predictions(pred, frames, config), frames.timestamps, config, gt=False)
    return evaluate_boxes(prepared.boxes, pred_boxes, config)


def read_json(path: str | os.PathLike, what: str) -> dict:
    """A JSON object file (a submission or the GT), with errors that name ``what`` and the path."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} {path}: file not found")
    try:
        with open(path) as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{what} {path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise InputError(f"{what} {path}: expected a JSON object at the top level")
    return data


def evaluate_files(
    results_path: str | os.PathLike, gt_path: str | os.PathLike, config: TrackingMetricsConfig | None = None
) -> MetricsTable:
    """``evaluate`` on a submission JSON file and a GT JSON file.

    Raises:
      FileNotFoundError: a path does not exist.
      InputError: invalid JSON or content; the message names the file.
    """
    pred = read_json(results_path, "results")
    gt = read_json(gt_path, "GT")
    try:
        return evaluate(pred, gt, config)
    except InputError as err:
        raise InputError(f"{results_path} / {gt_path}: {err}") from None


def evaluate_arrays(
    gt: PreparedGT,
    scene: np.ndarray,
    frame: np.ndarray,
    xy: np.ndarray,
    cls: np.ndarray,
    track_id: np.ndarray,
    score: np.ndarray,
) -> MetricsTable:
    """``evaluate`` on predictions given as flat arrays (sweeps: no submission dict, GT parsed once).

    Args:
      gt: ``prepare_gt`` output.
      scene: [n] scene index into ``gt.frames.scene_tokens``; frame: [n] frame position (time order).
      xy: [n, 2] global BEV centres; cls: [n] class index into ``gt.config.class_names``.
      track_id: [n] int ids (unique per scene and class within a frame); score: [n] scores.

    Returns:
      MetricsTable, identical to ``evaluate`` on the equivalent submission.
    """
    parsed = predictions_from_arrays(gt.frames, scene, frame, xy, cls, track_id, score, gt.config)
    pred_boxes = create_tracks(parsed, gt.frames.timestamps, gt.config, gt=False)
    return evaluate_boxes(gt.boxes, pred_boxes, gt.config)
