"""Input parsing and the devkit's pre-processing for the nuScenes tracking metrics.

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
import math
from collections.abc import Mapping

import numpy as np

from mmot_jax.classes import NUSCENES_CLASS_RANGE, NUSCENES_CLASSES
from mmot_jax.errors import InputError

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
class FrameIndex:
    """Sample-token bookkeeping of the GT JSON.

    Attributes:
      scene_tokens: [S] scene tokens, in GT JSON order.
      sample_scene: sample token -> scene index.
      sample_frame: sample token -> frame position inside its scene (sorted by timestamp).
      timestamps: [S] arrays [T_s] of int64 microseconds.
      ego_xy: sample token -> (x, y) of the ego pose.
      sample_index: sample token -> row of the per-sample arrays below.
      sample_scene_arr, sample_frame_arr: [n_samples] int64; sample_ego_arr: [n_samples, 2] float64.
    """

    scene_tokens: list[str]
    sample_scene: dict[str, int]
    sample_frame: dict[str, int]
    timestamps: list[np.ndarray]
    ego_xy: dict[str, tuple[float, float]]
    sample_index: dict[str, int] = dataclasses.field(default_factory=dict)
    sample_scene_arr: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    sample_frame_arr: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    sample_ego_arr: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        self.sample_index = {t: i for i, t in enumerate(self.sample_scene)}
        self.sample_scene_arr = np.array(list(self.sample_scene.values()), dtype=np.int64)
        self.sample_frame_arr = np.array([self.sample_frame[t] for t in self.sample_scene], dtype=np.int64)
        ego = [self.ego_xy[t] for t in self.sample_scene]
        self.sample_ego_arr = np.array(ego, dtype=np.float64).reshape(-1, 2)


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


def _finite_vector(box: Mapping, field: str, length: int, where: str) -> list[float]:
    """The numeric list ``box[field]`` of ``length`` finite values, else InputError naming ``where``."""
    value = box.get(field)
    if not isinstance(value, list | tuple) or len(value) != length:
        raise InputError(f"{where}: field {field!r} must be a list of {length} numbers, got {value!r}")
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise InputError(f"{where}: field {field!r} must hold numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise InputError(f"{where}: field {field!r} must be finite, got {value!r}")
    return out


def index_frames(gt: Mapping) -> FrameIndex:
    """Parse the GT JSON's ``frames`` and ``ego_poses``.

    Args:
      gt: the project's GT JSON dict ({"scenes", "frames", "ego_poses"}).

    Returns:
      FrameIndex of every sample of every scene.
    """
    for key in ("scenes", "frames", "ego_poses"):
        if key not in gt:
            raise InputError(f"GT: missing top-level field {key!r}")
    scene_tokens = list(gt["frames"].keys())
    sample_scene: dict[str, int] = {}
    sample_frame: dict[str, int] = {}
    timestamps = []
    ego_xy: dict[str, tuple[float, float]] = {}
    for s, scene in enumerate(scene_tokens):
        # The devkit walks each scene's sample linked list, i.e. chronological order.
        frames = sorted(gt["frames"][scene], key=lambda fr: int(fr["timestamp"]))
        times = np.array([int(fr["timestamp"]) for fr in frames], dtype=np.int64)
        if len(times) and np.any(np.diff(times) == 0):
            # The devkit keys a scene's frames by timestamp: two samples would merge into one.
            raise InputError(f"GT frames[{scene!r}]: two samples share the timestamp "
                             f"{int(times[np.flatnonzero(np.diff(times) == 0)[0]])}")
        timestamps.append(times)
        for f, fr in enumerate(frames):
            token = fr["sample_token"]
            if token in sample_scene:
                raise InputError(f"GT frames: sample token {token!r} listed twice")
            sample_scene[token] = s
            sample_frame[token] = f
            pose = gt["ego_poses"].get(token)
            if pose is None:
                raise InputError(f"GT ego_poses: no ego pose for sample token {token!r}")
            pose = _finite_vector({"ego_pose": pose}, "ego_pose", 3, f"GT ego_poses[{token!r}]")
            ego_xy[token] = (pose[0], pose[1])
    unknown = set(gt["scenes"].keys()) - set(scene_tokens)
    if unknown:
        raise InputError(f"GT scenes: scene token {sorted(unknown)[0]!r} has no entry in 'frames'")
    return FrameIndex(scene_tokens, sample_scene, sample_frame, timestamps, ego_xy)


def _numeric(values: list, length: int, field: str, describe) -> np.ndarray:
    """Stack per-box numeric lists into [n, length] float64, or raise InputError naming the first bad box.

    Args:
      values: [n] per-box lists.
      length: expected list length.
      field: field name (for the message).
      describe: i -> human-readable location of box i.

    Returns:
      [n, length] float64, all finite.
    """
    if not values:
        return np.zeros((0, length))
    try:
        arr = np.asarray(values, dtype=np.float64)
        ok = arr.shape == (len(values), length)
    except (TypeError, ValueError):
        ok = False
    if ok and np.isfinite(arr).all():
        return arr.reshape(len(values), length)
    for i, v in enumerate(values):
        _finite_vector({field: v}, field, length, describe(i))
    raise InputError(f"field {field!r}: malformed values")  # unreachable: the loop names the box


def _classes(names: list, config: TrackingMetricsConfig, describe) -> np.ndarray:
    """[n] int64 class indices; InputError naming the first unknown tracking_name."""
    lookup = {c: i for i, c in enumerate(config.class_names)}
    try:
        cls = np.array([lookup.get(n, -1) for n in names], dtype=np.int64)
    except TypeError:  # an unhashable name
        cls = np.array([lookup.get(n, -1) if isinstance(n, str) else -1 for n in names], dtype=np.int64)
    bad = np.flatnonzero(cls < 0)
    if len(bad):
        raise InputError(f"{describe(int(bad[0]))}: unknown tracking_name {names[bad[0]]!r}; "
                         f"expected one of {list(config.class_names)}")
    return cls


def _check_unique_ids(
    track: np.ndarray, cls: np.ndarray, frame: np.ndarray, ids: list[str], num_classes: int, describe
) -> None:
    """InputError if one tracking_id appears twice with one class in one sample.

    The devkit accepts this silently, but motmetrics keys its matching state by id, so such a frame
    has no defined result. One id in two classes is fine (each class is evaluated on its own; like the
    devkit, score averaging and interpolation still group by id across classes).
    """
    key = (track * num_classes + cls) * (int(frame.max(initial=0)) + 1) + frame
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    dup = np.flatnonzero(counts > 1)
    if len(dup):
        i = int(np.flatnonzero(key == key[first[dup[0]]])[1])
        raise InputError(f"{describe(i)}: tracking_id {ids[i]!r} appears twice with one class in this "
                         "sample (ids must be unique per scene and class)")


def parse_gt(gt: Mapping, frames: FrameIndex, config: TrackingMetricsConfig) -> dict[str, np.ndarray]:
    """Flatten and validate the GT boxes (before filtering).

    Args:
      gt: the GT JSON dict.
      frames: its FrameIndex.
      config: metric configuration (class list).

    Returns:
      dict of [n] arrays: scene, frame, rank, cls, num_pts, ego [n,2], xy [n,2], and ``ids`` (list
      of tracking_id strings).
    """
    tokens, translations, names, ids, num_pts = [], [], [], [], []
    scene_names, counts = [], []
    for scene, boxes in gt["scenes"].items():
        if not isinstance(boxes, list):
            raise InputError(f"GT scenes[{scene!r}] must be a list of boxes")
        scene_names.append(scene)
        counts.append(len(boxes))
        for i, box in enumerate(boxes):
            if type(box) is not dict and not isinstance(box, Mapping):
                raise InputError(f"GT scenes[{scene!r}][{i}]: a box must be a dict")
            tokens.append(box.get("sample_token"))
            translations.append(box.get("translation"))
            names.append(box.get("tracking_name"))
            ids.append(str(box.get("tracking_id")))
            pts = box.get("num_pts", NO_NUM_PTS)
            num_pts.append(NO_NUM_PTS if pts is None else pts)
    describe = _describer("GT scenes", scene_names, counts)
    scene_index = {t: i for i, t in enumerate(frames.scene_tokens)}
    scene = np.repeat(np.array([scene_index[s] for s in scene_names], dtype=np.int64), counts)
    sample = np.array([frames.sample_index.get(t, -1) for t in tokens], dtype=np.int64)
    bad = np.flatnonzero((sample < 0) | (frames.sample_scene_arr[sample] != scene))
    if len(bad):
        raise InputError(
            f"{describe(int(bad[0]))}: sample token {tokens[bad[0]]!r} is not a frame of this scene"
        )
    return _flat(sample, translations, names, ids, num_pts, frames, config, describe)


def _describer(prefix: str, keys: list[str], counts: list[int]):
    """i -> "prefix[key][j]" for the i-th box of lists of the given lengths (error messages)."""
    ends = np.cumsum(counts)

    def describe(i: int) -> str:
        k = int(np.searchsorted(ends, i, side="right"))
        return f"{prefix}[{keys[k]!r}][{i - (ends[k] - counts[k])}]"

    return describe


def _flat(sample, translations, names, ids, num_pts, frames, config, describe) -> dict[str, np.ndarray]:
    """Common array building of GT and predictions (rank = position in the sample's list).

    Args:
      sample: [n] row of each box's sample in the FrameIndex arrays; the other arguments are [n]
        per-box lists; describe: i -> location of box i.
    """
    xy = _numeric(translations, 3, "translation", describe)[:, :2]
    bad = [i for i, v in enumerate(num_pts) if type(v) is not int]
    if bad:
        raise InputError(f"{describe(bad[0])}: field 'num_pts' must be an integer, got {num_pts[bad[0]]!r}")
    pts = np.array(num_pts, dtype=np.int64)
    scene = frames.sample_scene_arr[sample]
    frame = frames.sample_frame_arr[sample]
    order = np.lexsort((np.arange(len(sample)), frame, scene))
    rank = np.empty(len(sample), dtype=np.int64)
    rank[order] = _rank_in_frame(scene[order], frame[order])
    track, num_tracks = _track_index(scene, ids)
    cls = _classes(names, config, describe)
    _check_unique_ids(track, cls, frame, ids, len(config.class_names), describe)
    return {"scene": scene, "frame": frame, "rank": rank, "cls": cls,
            "num_pts": pts, "xy": xy, "ego": frames.sample_ego_arr[sample], "ids": ids, "track": track,
            "num_tracks": num_tracks}


def parse_predictions(
    pred: Mapping, frames: FrameIndex, config: TrackingMetricsConfig
) -> dict[str, np.ndarray]:
    """Validate and flatten a tracking submission (before filtering).

    Args:
      pred: {"meta", "results": {sample_token: [box, ...]}}.
      frames: the GT's FrameIndex.
      config: metric configuration.

    Returns:
      dict of [n] arrays as ``parse_gt`` plus ``score`` [n] float64.

    Raises:
      InputError: unknown or (unless ``config.allow_missing_samples``) missing sample tokens, more than
        ``max_boxes_per_sample`` boxes in a sample, a box whose sample_token differs from its key,
        unknown class, non-finite or non-numeric score / translation / size / rotation, a malformed
        velocity, a missing tracking_id, or one tracking_id twice in one sample.
    """
    results = pred.get("results") if isinstance(pred, Mapping) else None
    if not isinstance(results, Mapping):
        raise InputError("predictions: missing or invalid top-level field 'results' "
                         "(a dict sample_token -> list of boxes)")
    for token in results:
        if token not in frames.sample_scene:
            raise InputError(f"predictions: results has sample token {token!r} which is not in the GT")
    if not config.allow_missing_samples:
        for token in frames.sample_scene:
            if token not in results:
                raise InputError(
                    f"predictions: results lacks GT sample token {token!r} (every sample must be listed, "
                    "possibly with an empty list, as the devkit requires)"
                )
    translations, sizes, rotations, velocities = [], [], [], []
    names, ids, num_pts, scores, token_list, counts = [], [], [], [], [], []
    for token, boxes in results.items():
        if not isinstance(boxes, list):
            raise InputError(f"predictions: results[{token!r}] must be a list of boxes")
        if len(boxes) > config.max_boxes_per_sample:
            raise InputError(
                f"predictions: results[{token!r}] has {len(boxes)} boxes; at most "
                f"{config.max_boxes_per_sample} per sample are allowed"
            )
        token_list.append(token)
        counts.append(len(boxes))
        for r, box in enumerate(boxes):
            if type(box) is not dict and not isinstance(box, Mapping):
                raise InputError(f"predictions results[{token!r}][{r}]: a box must be a dict")
            if box.get("sample_token") != token:
                raise InputError(f"predictions results[{token!r}][{r}]: sample_token "
                                 f"{box.get('sample_token')!r} differs from its key")
            if "tracking_id" not in box:
                raise InputError(f"predictions results[{token!r}][{r}]: missing field 'tracking_id'")
            score = box.get("tracking_score")
            if type(score) is not float and (isinstance(score, bool) or not isinstance(score, int)):
                raise InputError(f"predictions results[{token!r}][{r}]: tracking_score must be a finite "
                                 f"number, got {score!r}")
            translations.append(box.get("translation"))
            sizes.append(box.get("size"))
            rotations.append(box.get("rotation"))
            velocities.append(box.get("velocity"))
            names.append(box.get("tracking_name"))
            ids.append(str(box["tracking_id"]))
            num_pts.append(box.get("num_pts", NO_NUM_PTS))
            scores.append(score)
    describe = _describer("predictions results", token_list, counts)
    score_arr = np.array(scores, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(score_arr))
    if len(bad):
        raise InputError(
            f"{describe(int(bad[0]))}: tracking_score must be a finite number, got {scores[bad[0]]!r}"
        )

    _numeric(sizes, 3, "size", describe)
    _numeric(rotations, 4, "rotation", describe)
    for i, v in enumerate(velocities):
        # The devkit allows NaN velocities (its database has some) but not a wrong length.
        if not isinstance(v, list | tuple) or len(v) != 2:
            raise InputError(f"{describe(i)}: field 'velocity' must be a list of 2 numbers, got {v!r}")
    sample = np.repeat(np.array([frames.sample_index[t] for t in token_list], dtype=np.int64), counts)
    out = _flat(sample, translations, names, ids, num_pts, frames, config, describe)
    out["score"] = score_arr
    return out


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


def _track_index(scene: np.ndarray, ids: list[str]) -> tuple[np.ndarray, int]:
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
    out["rank"] = _rank_in_frame(out["scene"], out["frame"])
    return out


def _rank_in_frame(scene: np.ndarray, frame: np.ndarray) -> np.ndarray:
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
