"""nuScenes formats: detection results and the project's GT JSON in, tracking submission out.

Inputs (both plain JSON):
- detection results (the nuScenes detection submission): ``{"meta": {...}, "results": {sample_token:
  [box, ...]}}``, box = {sample_token, translation [x, y, z], size [w, l, h], rotation [qw, qx, qy, qz],
  velocity [vx, vy], detection_name, detection_score, attribute_name}.
- the project's GT JSON (written by ``data/world.py`` for synthetic worlds and by
  ``data/nuscenes_export.py`` for a real nuScenes install): ``{"scenes": {scene_token: [box, ...]},
  "frames": {scene_token: [{"sample_token", "timestamp" (us), "frame_index"}, ...]}, "ego_poses":
  {sample_token: [x, y, z]}}``, box = {sample_token, timestamp, frame_index, translation, size,
  rotation, velocity, tracking_id, tracking_name, num_pts (optional)}. Scene and frame order come
  from "frames".

Conventions:
- box (x, y, z, yaw, l, w, h): translation minus the scene origin, yaw = rotation about z (the devkit's
  ``quaternion_yaw``), size reordered from [w, l, h].
- origin = the mean ego position of the scene's frames: boxes then lie within a few hundred metres
  of 0, where float32 keeps sub-millimetre precision (global nuScenes coordinates reach ~2 km).
- dx, dy = velocity x frame interval, with dt_t = ts_t - ts_{t-1} and, for the first frame, the next
  interval (``NOMINAL_FRAME_INTERVAL_S`` for a single-frame scene). A NaN velocity (the devkit allows
  it) becomes 0 and is counted.
- Counted, reported skips (``meta.extra["counts"]``, summed by ``load_report``): detections of the
  devkit's detection classes that are not in ``classes`` (barrier, traffic_cone, construction_vehicle
  by default), GT boxes of tracking classes outside ``classes``, NaN velocities, samples with no
  entry in the results (empty frames; the devkit itself requires every sample, so this is reported),
  rows dropped by ``overflow="drop"``. Everything else that is wrong is an ``InputError`` naming the
  file and the token. An empty scene (no frames) is an error.
"""

from __future__ import annotations

import json
import operator
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mmot_jax.classes import NUSCENES_CLASSES
from mmot_jax.data.batch import FrameDets, FrameGT, pad_gt, pad_scenes, resolve_capacity, top_rows
from mmot_jax.errors import InputError
from mmot_jax.io import atomic_write_text
from mmot_jax.types import Detections, SceneGT, SceneMeta

NOMINAL_FRAME_INTERVAL_S = 0.5  # nuScenes keyframes are annotated at 2 Hz
US_PER_S = 1e6
QUAT_NORM_TOL = 1e-2  # |‖q‖ - 1| above this is a broken quaternion, not rounding in the file
FLOAT32_MAX = float(np.finfo(np.float32).max)  # detections are tracked in float32
DEVKIT_MAX_BOXES_PER_SAMPLE = 500  # TrackingConfig.max_boxes_per_sample of tracking_nips_2019
# nuscenes-devkit eval/detection/constants.py DETECTION_NAMES (a superset of the tracking classes).
DETECTION_NAMES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
SUBMISSION_META_KEYS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")
NO_NUM_PTS = -1  # GT box without a num_pts field (the devkit's default)
NO_SOURCE = -1  # padding slot in ``det_source_index``
# Submission boxes (not scores) are rounded to 1e-6, below float32 resolution at nuScenes coordinates:
# the JSON gets half as long and twice as fast to write as with 17-digit reprs of upcast float32s.
JSON_DECIMALS = 6

Json = dict[str, Any]


# ---------------------------------------------------------------------------------------------
# Files


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    """json object hook: a repeated key (e.g. a sample token listed twice) would silently drop data."""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise _DuplicateKey(dup)
    return obj


def _load_json(path: str | os.PathLike, check_duplicates: bool = True) -> Any:
    """Parse a JSON file; malformed text and (optionally) repeated object keys are ``InputError``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path) as f:
            return json.load(f, object_pairs_hook=_unique_keys if check_duplicates else None)
    except _DuplicateKey as err:
        raise InputError(f"{path}: duplicate key {err.args[0]!r} in a JSON object") from None
    except json.JSONDecodeError as err:
        msg = f"{path}: malformed JSON at line {err.lineno}, column {err.colno}: {err.msg}"
        raise InputError(msg) from None
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not a UTF-8 text file ({err.reason})") from None


def _require(obj: Any, keys: Sequence[str], kind: type | tuple, where: str) -> None:
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    for key in keys:
        if key not in obj:
            raise InputError(f"{where}: missing key {key!r}")
        if not isinstance(obj[key], kind):
            raise InputError(f"{where}: {key!r} must be a JSON object, got {type(obj[key]).__name__}")


def load_detection_results(path: str | os.PathLike, check_duplicates: bool = True) -> Json:
    """Read a nuScenes detection-results JSON.

    Args:
      path: the file.
      check_duplicates: reject repeated keys (a sample token listed twice), which ``json`` would
        otherwise resolve silently by keeping the last; costs ~1.5x parse time.

    Returns:
      The parsed dict ({"meta": {...}, "results": {sample_token: [box]}}; "meta" defaults to {}).
      The file name is kept under "_source" for error messages.
    """
    data = _load_json(path, check_duplicates)
    _require(data, ["results"], dict, str(path))
    if "meta" in data and not isinstance(data["meta"], dict):
        raise InputError(f"{path}: 'meta' must be a JSON object")
    return {"meta": data.get("meta", {}), "results": data["results"], "_source": str(path)}


def load_gt(path: str | os.PathLike, check_duplicates: bool = True) -> Json:
    """Read the project's GT JSON ({"scenes", "frames", "ego_poses"}).

    Args:
      path: the file.
      check_duplicates: reject repeated object keys (scene or sample tokens), see
        ``load_detection_results``.

    Returns:
      The parsed dict, with "_source" = the file name.
    """
    data = _load_json(path, check_duplicates)
    _require(data, ["scenes", "frames", "ego_poses"], dict, str(path))
    return {**data, "_source": str(path)}


# ---------------------------------------------------------------------------------------------
# Rotations


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw of quaternions [qw, qx, qy, qz]: the heading of the rotated x axis (devkit ``quaternion_yaw``).

    Args:
      q: [..., 4] quaternions (normalised here).

    Returns:
      [...] yaw in [-pi, pi].
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def yaw_quaternion(yaw: np.ndarray) -> np.ndarray:
    """Quaternions [qw, qx, qy, qz] of rotations about z. Shape [...] -> [..., 4]."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Frames


def _parse_frames(gt: Json, src: str) -> tuple[list[tuple[str, list[str], list[int]]], dict[str, tuple]]:
    """Scenes in "frames" order with their sample tokens and timestamps; sample -> (scene, frame)."""
    scenes, where_is = [], {}
    for scene, frames in gt["frames"].items():
        where = f"{src}: frames[{scene!r}]"
        if not isinstance(frames, list):
            raise InputError(f"{where}: expected a list of frames")
        if not frames:
            raise InputError(f"{where}: scene has no frames (empty scenes are not allowed)")
        tokens, stamps = [], []
        for i, fr in enumerate(frames):
            at = f"{where}[{i}]"
            _require(fr, [], dict, at)
            try:
                tok, ts, idx = fr["sample_token"], fr["timestamp"], fr["frame_index"]
            except KeyError as err:
                raise InputError(f"{at}: missing key {err}") from None
            if not isinstance(tok, str) or not tok:
                raise InputError(f"{at}: sample_token must be a non-empty string")
            at = f"{at} (sample {tok})"
            if not isinstance(ts, int) or isinstance(ts, bool):
                raise InputError(f"{at}: timestamp must be an integer (us), got {ts!r}")
            if idx != i:
                raise InputError(f"{at}: frame_index {idx!r}, expected {i} (0..T-1 in order)")
            if stamps and ts <= stamps[-1]:
                raise InputError(
                    f"{at}: timestamp {ts} not after the previous frame's {stamps[-1]} "
                    "(frames must be sorted by strictly increasing timestamp)"
                )
            if tok in where_is:
                raise InputError(f"{at}: duplicate sample token (also in scene {where_is[tok][0]})")
            where_is[tok] = (scene, i, len(scenes))
            tokens.append(tok)
            stamps.append(ts)
        scenes.append((scene, tokens, stamps))
    return scenes, where_is


def frame_intervals(timestamps: Sequence[int]) -> np.ndarray:
    """Frame intervals in seconds: dt_t = ts_t - ts_{t-1}; the first frame takes the next interval.

    Args:
      timestamps: [T] microseconds, strictly increasing.

    Returns:
      [T] float64 seconds (``NOMINAL_FRAME_INTERVAL_S`` for a single frame).
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.shape[0] < 2:
        return np.full(ts.shape[0], NOMINAL_FRAME_INTERVAL_S)
    dt = np.diff(ts) / US_PER_S
    return np.concatenate([dt[:1], dt])


def _ego_poses(gt: Json, tokens: list[str], src: str) -> np.ndarray:
    poses = gt["ego_poses"]
    out = np.zeros((len(tokens), 3))
    for t, tok in enumerate(tokens):
        if tok not in poses:
            raise InputError(f"{src}: ego_poses has no entry for sample {tok}")
        try:
            out[t] = np.asarray(poses[tok], dtype=np.float64)
        except (ValueError, TypeError):
            raise InputError(f"{src}: ego_poses[{tok!r}] must be [x, y, z]") from None
        if not np.isfinite(out[t]).all():
            raise InputError(f"{src}: ego_poses[{tok!r}] is not finite")
    return out


# ---------------------------------------------------------------------------------------------
# Boxes


_BOX_KEYS = ("translation", "size", "rotation", "velocity")


def _box_arrays(boxes: list[Any], tokens: list[str], extra_keys: Sequence[str], where: str) -> dict:
    """Vectorise a list of box dicts and validate every numeric field.

    Args:
      boxes: [n] box dicts; tokens: [n] sample token of each (for messages); extra_keys: other keys
      required (class name, score or id); where: file name for messages.

    Returns:
      {"translation" [n, 3], "size" [n, 3], "rotation" [n, 4] normalised, "velocity" [n, 2] (NaN kept),
       key: [n] list for each extra key}.
    """
    keys = (*_BOX_KEYS, *extra_keys)
    getter = operator.itemgetter(*keys)  # one C-level lookup per box: the loader's hot loop
    try:
        columns = list(zip(*[getter(b) for b in boxes], strict=True)) or [[] for _ in keys]
    except (KeyError, TypeError):
        _explain_bad_box(boxes, tokens, keys, where)
        raise
    cols = {k: list(c) for k, c in zip(keys, columns, strict=True)}
    out: dict[str, Any] = {k: cols[k] for k in extra_keys}
    for key, width in zip(_BOX_KEYS, (3, 3, 4, 2), strict=True):
        out[key] = _numeric(cols[key], width, key, tokens, where)
    finite = {k: np.isfinite(out[k]).all(axis=1) for k in ("translation", "size", "rotation")}
    for key, ok in finite.items():
        if not ok.all():
            i = int(np.argmin(ok))
            raise InputError(f"{where}: sample {tokens[i]}: {key} {cols[key][i]} is not finite")
    bad = (out["size"] <= 0).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{where}: sample {tokens[i]}: size {cols['size'][i]} must be positive")
    for key in ("translation", "size", "velocity"):  # tracked in float32: a larger value becomes inf
        with np.errstate(invalid="ignore"):
            bad = (np.abs(out[key]) > FLOAT32_MAX).any(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{where}: sample {tokens[i]}: {key} {cols[key][i]} overflows float32")
    norm = np.linalg.norm(out["rotation"], axis=1)
    bad = np.abs(norm - 1) > QUAT_NORM_TOL
    if bad.any():
        i = int(np.argmax(bad))
        rot = cols["rotation"][i]
        raise InputError(f"{where}: sample {tokens[i]}: rotation {rot} is not a unit quaternion")
    out["rotation"] = out["rotation"] / norm[:, None]
    bad = np.isinf(out["velocity"]).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{where}: sample {tokens[i]}: velocity {cols['velocity'][i]} is infinite")
    return out


def _explain_bad_box(boxes: list[Any], tokens: list[str], keys: Sequence[str], where: str) -> None:
    """Slow path of ``_box_arrays``: name the first box that is not an object or lacks a key."""
    for i, b in enumerate(boxes):
        if not isinstance(b, dict):
            raise InputError(f"{where}: sample {tokens[i]}: box is not a JSON object")
        for key in keys:
            if key not in b:
                raise InputError(f"{where}: sample {tokens[i]}: box missing key {key!r}")


def _numeric(values: list, width: int, key: str, tokens: list[str], where: str) -> np.ndarray:
    """[n] lists of numbers (JSON null -> NaN) -> [n, width] float64, naming the first bad box."""
    try:
        arr = np.array(values, dtype=np.float64).reshape(len(values), width)
        if arr.shape == (len(values), width):
            return arr
    except (ValueError, TypeError):
        pass
    for i, v in enumerate(values):
        ok = isinstance(v, list) and len(v) == width
        ok = ok and all(x is None or (isinstance(x, int | float) and not isinstance(x, bool)) for x in v)
        if not ok:
            msg = f"{where}: sample {tokens[i]}: {key} must be a list of {width} numbers, got {v!r}"
            raise InputError(msg)
    raise InputError(f"{where}: {key}: cannot convert to numbers")


def _local_box(arr: dict, origin: np.ndarray) -> np.ndarray:
    """[n, 7] tracking boxes from validated arrays (origin subtracted in float64, then float32)."""
    xyz = arr["translation"] - origin
    yaw = quaternion_yaw(arr["rotation"])
    w, ln, h = arr["size"].T
    return np.column_stack([xyz, yaw, ln, w, h]).astype(np.float32)


def _velocity(arr: dict, dt: np.ndarray) -> tuple[np.ndarray, int]:
    """[n, 2] metres per frame (NaN -> 0) and the number of boxes whose velocity was NaN."""
    vel = arr["velocity"]
    nan = np.isnan(vel).any(axis=1)
    return np.where(nan[:, None], 0.0, vel * dt[:, None]).astype(np.float32), int(nan.sum())


# ---------------------------------------------------------------------------------------------
# Scenes


def scenes_from_json(
    det_results: Json | str | os.PathLike,
    gt: Json | str | os.PathLike,
    classes: tuple[str, ...] = NUSCENES_CLASSES,
    capacity: int | None = None,
    overflow: str = "raise",
    unknown_samples: str = "error",
) -> tuple[Detections, list[SceneMeta], list[SceneGT]]:
    """Detections and GT of every scene in the GT JSON, padded into one batch.

    Args:
      det_results: detection-results dict (``load_detection_results``) or its path.
      gt: GT dict (``load_gt``) or its path.
      classes: class list that ``label`` indexes (default: the 7 tracking classes).
      capacity: static N (None = max detections per frame rounded up to a multiple of 8).
      overflow: "raise" or "drop" (keep the highest scores per frame; counted).
      unknown_samples: detections for a sample token that is in no GT frame: "error" or "skip" (counted).

    Returns:
      (dets [S, T, N] NumPy ``Detections``, metas, gts [T_s, G]). ``meta.extra``: "ego_poses" [T_s, 3]
      global (origin NOT subtracted), "frame_interval_s" [T_s], "gt_track_ids" (int id -> GT string id),
      "gt_num_pts" [T_s, G] (``NO_NUM_PTS`` where absent), "det_source_index" [T_s, N] (index of each
      slot in results[sample_token], ``NO_SOURCE`` for padding), "det_meta" (the results' meta),
      "counts" (this scene's skips) and "batch_counts" (shared: unknown samples skipped).
    """
    if unknown_samples not in ("error", "skip"):
        raise ValueError(f"unknown_samples must be 'error' or 'skip', got {unknown_samples!r}")
    if not isinstance(det_results, dict):
        det_results = load_detection_results(det_results)
    if not isinstance(gt, dict):
        gt = load_gt(gt)
    det_src = det_results.get("_source", "detection results")
    gt_src = gt.get("_source", "GT")
    _require(det_results, ["results"], dict, det_src)
    _require(gt, ["scenes", "frames", "ego_poses"], dict, gt_src)
    scenes, where_is = _parse_frames(gt, gt_src)
    results = det_results["results"]

    batch_counts = {"unknown_samples": 0, "unknown_sample_boxes": 0}
    for tok, boxes in results.items():
        if tok not in where_is:
            if unknown_samples == "error":
                raise InputError(f"{det_src}: results has sample {tok}, which is in no scene of {gt_src}")
            batch_counts["unknown_samples"] += 1
            batch_counts["unknown_sample_boxes"] += len(boxes) if isinstance(boxes, list) else 0
    for scene in gt["scenes"]:
        if scene not in gt["frames"]:
            raise InputError(f"{gt_src}: scenes[{scene!r}] has no entry in 'frames'")

    parsed = [
        _scene_dets(results, name, tokens, stamps, _ego_poses(gt, tokens, gt_src), classes, det_src)
        for name, tokens, stamps in scenes
    ]
    counts = [[len(f["score"]) for f in p["frames"]] for p in parsed]
    n_cap = resolve_capacity(counts, capacity, overflow, f"{det_src}: detections")
    frames_all, metas, gt_frames = [], [], []
    for (name, tokens, stamps), p in zip(scenes, parsed, strict=True):
        source_index = np.full((len(tokens), n_cap), NO_SOURCE, np.int64)
        dropped = np.zeros(len(tokens), np.int64)
        frames = []
        for t, f in enumerate(p["frames"]):
            keep = top_rows(f["score"], n_cap)
            dropped[t] = f["score"].shape[0] - keep.shape[0]
            source_index[t, : keep.shape[0]] = f["source"][keep]
            frames.append(FrameDets(box=f["box"][keep], vel=f["vel"][keep], score=f["score"][keep],
                                    label=f["label"][keep]))
        frames_all.append(frames)
        p["counts"]["dropped"] = int(dropped.sum())
        g_frames, g_extra, g_counts = _scene_gt(
            gt, name, tokens, where_is, p["origin"], p["dt"], classes, gt_src
        )
        p["counts"].update(g_counts)
        gt_frames.append(g_frames)
        metas.append(
            SceneMeta(
                name=name,
                frame_tokens=list(tokens),
                timestamps=list(stamps),
                origin=tuple(float(v) for v in p["origin"]),
                classes=tuple(classes),
                extra={
                    "ego_poses": p["ego"],
                    "frame_interval_s": p["dt"],
                    "det_source_index": source_index,
                    "det_meta": det_results.get("meta", {}),
                    "counts": p["counts"],
                    "batch_counts": batch_counts,
                    **g_extra,
                },
            )
        )
    gts = pad_gt(gt_frames)
    for meta, g in zip(metas, gts, strict=True):
        num_pts = np.full(g.valid.shape, NO_NUM_PTS, np.int64)
        for t, pts in enumerate(meta.extra.pop("_num_pts")):
            num_pts[t, : len(pts)] = pts
        meta.extra["gt_num_pts"] = num_pts
    return pad_scenes(frames_all, capacity=n_cap), metas, gts


def _scene_dets(
    results: Json, scene: str, tokens: list[str], stamps: list[int], ego: np.ndarray,
    classes: tuple[str, ...], src: str,
) -> dict:
    """Per-frame detection arrays of one scene (unpadded) and its counts."""
    origin = ego.mean(axis=0)
    dt = frame_intervals(stamps)
    counts = {"frames": len(tokens), "missing_samples": 0, "nan_velocity_det": 0, "skipped_class": {}}
    class_of = {c: i for i, c in enumerate(classes)}
    frames = []
    for t, tok in enumerate(tokens):
        boxes = results.get(tok)
        if boxes is None:
            counts["missing_samples"] += 1
            boxes = []
        if not isinstance(boxes, list):
            raise InputError(f"{src}: results[{tok!r}] must be a list of boxes")
        where = f"{src} (scene {scene})"
        box_tokens = [tok] * len(boxes)
        arr = _box_arrays(boxes, box_tokens, ("sample_token", "detection_name", "detection_score"), where)
        keep = []
        for i, (b_tok, name) in enumerate(zip(arr["sample_token"], arr["detection_name"], strict=True)):
            if b_tok != tok:
                raise InputError(f"{where}: results[{tok!r}][{i}] has sample_token {b_tok!r}")
            if name in class_of:
                keep.append(i)
            elif name in DETECTION_NAMES:
                counts["skipped_class"][name] = counts["skipped_class"].get(name, 0) + 1
            else:
                raise InputError(
                    f"{where}: sample {tok}: unknown detection_name {name!r}; expected one of "
                    f"{sorted(set(classes) | set(DETECTION_NAMES))}"
                )
        score = _numeric([[s] for s in arr["detection_score"]], 1, "detection_score", box_tokens, where)
        if not (np.isfinite(score) & (np.abs(score) <= FLOAT32_MAX)).all():
            raise InputError(f"{where}: sample {tok}: detection_score is not finite in float32")
        keep = np.asarray(keep, dtype=np.int64)
        sub = {k: arr[k][keep] for k in _BOX_KEYS}
        vel, nan = _velocity(sub, np.full(keep.shape[0], dt[t]))
        counts["nan_velocity_det"] += nan
        frames.append({
            "box": _local_box(sub, origin).reshape(-1, 7),
            "vel": vel.reshape(-1, 2),
            "score": score[keep, 0].astype(np.float32),
            "label": np.array([class_of[arr["detection_name"][i]] for i in keep], np.int32),
            "source": keep,
        })
    return {"frames": frames, "origin": origin, "dt": dt, "ego": ego, "counts": counts}


def _scene_gt(
    gt: Json, scene: str, tokens: list[str], where_is: dict, origin: np.ndarray, dt: np.ndarray,
    classes: tuple[str, ...], src: str,
) -> tuple[list[FrameGT], dict, dict]:
    """Per-frame GT of one scene, its extra metadata, and its counts (NaN velocities, skipped classes)."""
    boxes = gt["scenes"].get(scene, [])
    where = f"{src} (scene {scene})"
    if not isinstance(boxes, list):
        raise InputError(f"{where}: scenes[{scene!r}] must be a list of boxes")
    tok_of = [b.get("sample_token", "?") if isinstance(b, dict) else "?" for b in boxes]
    arr = _box_arrays(boxes, tok_of, ("sample_token", "tracking_id", "tracking_name"), where)
    frame_of = np.zeros(len(boxes), np.int64)
    class_of = {c: i for i, c in enumerate(classes)}
    keep, skipped = [], {}
    for i, (tok, b) in enumerate(zip(arr["sample_token"], boxes, strict=True)):
        loc = where_is.get(tok)
        if loc is None or loc[0] != scene:
            raise InputError(f"{where}: box {i} has sample_token {tok!r}, which is not a frame of this scene")
        frame_of[i] = loc[1]
        if "frame_index" in b and b["frame_index"] != loc[1]:
            raise InputError(f"{where}: sample {tok}: frame_index {b['frame_index']!r}, frames say {loc[1]}")
        name = arr["tracking_name"][i]
        if name in class_of:
            keep.append(i)
        elif name in NUSCENES_CLASSES:  # a tracking class the caller did not ask for
            skipped[name] = skipped.get(name, 0) + 1
        else:
            raise InputError(
                f"{where}: sample {tok}: unknown tracking_name {name!r}; expected one of {list(classes)}"
            )
    keep = np.asarray(keep, dtype=np.int64)
    arr = {k: arr[k][keep] for k in _BOX_KEYS}
    frame_of = frame_of[keep]
    names = [boxes[i]["tracking_name"] for i in keep]
    box = _local_box(arr, origin).reshape(-1, 7)
    vel, nan = _velocity(arr, dt[frame_of])
    vel = vel.reshape(-1, 2)
    id_of: dict[str, int] = {}
    ids = np.array([id_of.setdefault(str(boxes[i]["tracking_id"]), len(id_of)) for i in keep], np.int64)
    label = np.array([class_of[n] for n in names], np.int32)
    num_pts = np.array([boxes[i].get("num_pts", NO_NUM_PTS) for i in keep], np.int64)
    frames, pts = [], []
    for t in range(len(tokens)):
        idx = np.flatnonzero(frame_of == t)
        if np.unique(ids[idx]).size != idx.size:
            raise InputError(f"{where}: sample {tokens[t]}: duplicate tracking_id in one frame")
        frames.append(FrameGT(box=box[idx], vel=vel[idx], track_id=ids[idx], label=label[idx]))
        pts.append(num_pts[idx])
    counts = {"nan_velocity_gt": nan, "skipped_gt_class": skipped}
    return frames, {"gt_track_ids": list(id_of), "_num_pts": pts}, counts


def load_report(metas: Sequence[SceneMeta]) -> dict:
    """Sum the counted skips of ``scenes_from_json`` over scenes (for the run summary).

    Args:
      metas: the metas it returned.

    Returns:
      {"scenes", "frames", "missing_samples", "nan_velocity_det", "nan_velocity_gt", "dropped",
       "skipped_class": {name: n} (detections), "skipped_gt_class": {name: n} (GT of tracking classes
       outside ``classes``), "unknown_samples", "unknown_sample_boxes"}.
    """
    out: dict[str, Any] = {"scenes": len(metas), "skipped_class": {}, "skipped_gt_class": {}}
    for meta in metas:
        for key, val in meta.extra["counts"].items():
            if isinstance(val, dict):  # per-class counts
                for name, n in val.items():
                    out[key][name] = out[key].get(name, 0) + n
            else:
                out[key] = out.get(key, 0) + val
    if metas:
        out.update(metas[0].extra["batch_counts"])
    return out


# ---------------------------------------------------------------------------------------------
# Writer


def _check_output_shape(reported: np.ndarray, metas: Sequence[SceneMeta]) -> None:
    """Outputs must cover every scene and every frame of it (a short T axis would lose frames)."""
    if reported.shape[0] != len(metas):
        raise ValueError(f"outputs hold {reported.shape[0]} scenes but {len(metas)} metas were given")
    longest = max((m.num_frames for m in metas), default=0)
    if reported.shape[1] < longest:
        raise ValueError(f"outputs hold {reported.shape[1]} frames but a scene has {longest}")


def write_submission(
    path: str | os.PathLike,
    outputs: Any,
    metas: Sequence[SceneMeta],
    meta_header: Mapping[str, Any] | None = None,
    max_boxes_per_sample: int | None = DEVKIT_MAX_BOXES_PER_SAMPLE,
) -> dict:
    """Write the nuScenes tracking submission JSON that the devkit loads.

    Every sample token of every scene appears (an empty list when no box is reported); only
    ``reported`` boxes are written, with translation + origin, size [w, l, h], the z-rotation
    quaternion of yaw, velocity (dx, dy) / dt, tracking_id as a string (unique within a scene),
    tracking_name = classes[label] and tracking_score = score.

    Args:
      path: output file (written atomically).
      outputs: ``TrackOutputs`` with NumPy-convertible leaves [S, T, M, ...].
      metas: S ``SceneMeta`` from ``scenes_from_json``.
      meta_header: the submission's "meta" (None = the detection file's meta). Missing keys of
        ``SUBMISSION_META_KEYS`` are filled with False and listed in the returned "meta_filled".
      max_boxes_per_sample: the devkit rejects samples with more boxes (500); the highest-scoring are
        kept and the rest counted in "dropped_over_limit". None = no limit.

    Returns:
      {"samples", "boxes", "dropped_over_limit", "meta_filled"}.
    """
    reported = np.asarray(outputs.reported)
    _check_output_shape(reported, metas)
    box = np.asarray(outputs.box, np.float64)
    vel = np.asarray(outputs.vel, np.float64)
    ids, score, label = np.asarray(outputs.track_id), np.asarray(outputs.score), np.asarray(outputs.label)
    header = dict(metas[0].extra.get("det_meta", {}) if meta_header is None and metas else meta_header or {})
    filled = [k for k in SUBMISSION_META_KEYS if k not in header]
    header.update({k: False for k in filled})
    results: dict[str, list] = {}
    written = over = 0
    for s, meta in enumerate(metas):
        dt = np.asarray(meta.extra.get("frame_interval_s", frame_intervals(meta.timestamps)))
        origin = np.asarray(meta.origin, np.float64)
        for t, tok in enumerate(meta.frame_tokens):
            m = np.flatnonzero(reported[s, t])
            if max_boxes_per_sample is not None and m.size > max_boxes_per_sample:
                over += m.size - max_boxes_per_sample
                m = m[top_rows(score[s, t, m], max_boxes_per_sample)]
            rows = box[s, t, m]
            v = vel[s, t, m] / dt[t]
            if not (np.isfinite(rows).all() and np.isfinite(v).all() and np.isfinite(score[s, t, m]).all()):
                raise ValueError(f"scene {meta.name} sample {tok}: non-finite reported box")
            if (ids[s, t, m] < 0).any():
                raise ValueError(f"scene {meta.name} sample {tok}: reported box without a track id")
            if ((label[s, t, m] < 0) | (label[s, t, m] >= len(meta.classes))).any():
                raise ValueError(f"scene {meta.name} sample {tok}: label outside classes {meta.classes}")
            trans = np.round(rows[:, :3] + origin, JSON_DECIMALS).tolist()
            size = np.round(rows[:, [5, 4, 6]], JSON_DECIMALS).tolist()
            quat = np.round(yaw_quaternion(rows[:, 3]), JSON_DECIMALS).tolist()
            v = np.round(v, JSON_DECIMALS).tolist()
            tid = [str(int(i)) for i in ids[s, t, m]]
            name = [meta.classes[int(c)] for c in label[s, t, m]]
            conf = score[s, t, m].astype(np.float64).tolist()  # exact: score ties decide thresholds
            results[tok] = [
                {
                    "sample_token": tok,
                    "translation": trans[i],
                    "size": size[i],
                    "rotation": quat[i],
                    "velocity": v[i],
                    "tracking_id": tid[i],
                    "tracking_name": name[i],
                    "tracking_score": conf[i],
                }
                for i in range(m.size)
            ]
            written += m.size
    # Every number was checked finite above, so plain json.dumps (strict) is enough and much faster
    # than walking 10^5 boxes through a generic sanitiser.
    atomic_write_text(path, json.dumps({"meta": header, "results": results}, allow_nan=False))
    return {"samples": len(results), "boxes": written, "dropped_over_limit": over, "meta_filled": filled}

