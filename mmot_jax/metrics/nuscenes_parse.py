"""Parsing and validation of the nuScenes tracking inputs (submission dict, project GT JSON).

Every malformed input raises ``mmot_jax.errors.InputError`` naming the box (``results[token][i]`` or
``scenes[scene][i]``) and the field. Validation is vectorised where the JSON allows it (one NumPy
conversion per field, a per-box loop only to name the offender).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from mmot_jax.errors import InputError
from mmot_jax.metrics.nuscenes_prep import NO_NUM_PTS, TrackingMetricsConfig, rank_in_frame, track_index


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
    rank[order] = rank_in_frame(scene[order], frame[order])
    track, num_tracks = track_index(scene, ids)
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


def predictions_from_arrays(
    frames: FrameIndex,
    scene: np.ndarray,
    frame: np.ndarray,
    xy: np.ndarray,
    cls: np.ndarray,
    track_id: np.ndarray,
    score: np.ndarray,
    config: TrackingMetricsConfig,
) -> dict[str, np.ndarray]:
    """Predictions given as flat arrays (e.g. straight from the tracker), skipping the JSON round trip.

    Rows are taken in the given order as each sample's box list (which only matters for ties).

    Args:
      frames: the GT's FrameIndex.
      scene: [n] int scene index into ``frames.scene_tokens``.
      frame: [n] int frame position in the scene (timestamp order).
      xy: [n, 2] float global BEV box centre (origin added back).
      cls: [n] int class index into ``config.class_names``.
      track_id: [n] int tracking id (unique per scene and class in each frame).
      score: [n] float tracking score.
      config: metric configuration.

    Returns:
      dict as ``parse_predictions``.

    Raises:
      InputError: wrong shapes, out-of-range indices, non-finite values, too many boxes in a sample,
        duplicate ids.
    """
    scene, frame, cls = (np.asarray(a, dtype=np.int64).reshape(-1) for a in (scene, frame, cls))
    track_id = np.asarray(track_id, dtype=np.int64).reshape(-1)
    xy = np.asarray(xy, dtype=np.float64)
    score = np.asarray(score, dtype=np.float64).reshape(-1)
    n = len(scene)
    if xy.shape != (n, 2) or not all(len(a) == n for a in (frame, cls, track_id, score)):
        raise InputError(f"predictions arrays: inconsistent shapes (n={n}, xy {xy.shape})")
    if not (np.isfinite(xy).all() and np.isfinite(score).all()):
        raise InputError("predictions arrays: xy and score must be finite")
    if n and (cls.min() < 0 or cls.max() >= len(config.class_names)):
        raise InputError("predictions arrays: class index out of range")
    lengths = np.array([len(t) for t in frames.timestamps], dtype=np.int64)
    if n and (scene.min() < 0 or scene.max() >= len(lengths) or frame.min() < 0
              or np.any(frame >= lengths[np.clip(scene, 0, len(lengths) - 1)])):
        raise InputError("predictions arrays: scene / frame index out of range")
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    # FrameIndex rows are in scene order then timestamp order, as built by index_frames.
    sample = offsets[scene] + frame
    per_sample = np.bincount(sample, minlength=len(frames.sample_index))
    if n and per_sample.max() > config.max_boxes_per_sample:
        raise InputError(f"predictions arrays: a sample has {per_sample.max()} boxes; at most "
                         f"{config.max_boxes_per_sample} are allowed")
    order = np.lexsort((np.arange(n), frame, scene))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = rank_in_frame(scene[order], frame[order])
    ids = [str(i) for i in track_id.tolist()]
    track, num_tracks = track_index(scene, ids)

    def describe(i: int) -> str:
        return f"predictions arrays row {i}"

    _check_unique_ids(track, cls, frame, ids, len(config.class_names), describe)
    return {"scene": scene, "frame": frame, "rank": rank, "cls": cls,
            "num_pts": np.full(n, NO_NUM_PTS, dtype=np.int64), "xy": xy, "ego": frames.sample_ego_arr[sample],
            "ids": ids, "track": track, "num_tracks": num_tracks, "score": score}
