"""Per-class Kalman covariances P0, Q, R: presets from config files and the PT-2020 estimation.

Estimation follows ProbabilisticTracking (Chiu et al. 2020, ``get_nuscenes_stats.py``) on a training
split, per class:

- R: variance of (detection - matched GT) over x, y, z, yaw, l, w, h; matching per frame and class by
  Hungarian assignment on the BEV centre distance, a pair accepted if closer than ``match_distance_m``
  (2 m). When the detector reports velocity, the two velocity rows are the variance of
  (detected velocity * dt - GT displacement over that frame).
- Q: variance of the GT second differences of x, y, z, yaw (same id over 3 consecutive frames), copied
  into the position and the velocity slots of the state; zero for l, w, h.
- P0: the first 7 entries equal R; the velocity block (dx, dy, dz, dyaw) is either
  ``p0_velocity="pt"``: the variance of the frame-to-frame change of the detection error of the same
  GT object (PT's method), or ``p0_velocity="gt_motion"``: the mean square of the GT per-frame motion
  (first differences) on the training split, i.e. the prior second moment of a new object's velocity.
  A new track starts with zero velocity, so its velocity error IS the object's velocity: the mean
  square is the matching uncertainty, whereas PT's value measures detector jitter and is far smaller
  for slowly varying errors. On KITTI the second detection of a moving car then falls outside the
  gate (shared/reference/README.md: Car sAMOTA 90.68 with "pt", 93.39 with "gt_motion").

Differences from the PT script, on purpose (documented because they change numbers):

- Heading residuals: PT subtracted raw angles (``det - gt`` with no wrapping), so a heading error that
  straddles the +-pi seam counts as ~2 pi. ``yaw_residual="raw"`` reproduces that; ``"wrap"`` wraps
  to [-pi, pi) (a flip by pi still counts as pi); ``"mod_pi"`` also reduces modulo pi to
  [-pi/2, pi/2], which is the residual the tracker's distance uses (its update flips the heading).
  GT heading differences (Q and the GT-motion prior) are always wrapped: a per-frame turn is small.
- Q: PT's statistics included zero placeholders for boxes without three consecutive frames; here only
  real triples enter the variance.

Every class gets finite, positive variances: a class with fewer than ``min_samples`` samples for a
statistic takes the statistic pooled over all classes (counted in ``Covariances.fallbacks``), and if
even the pool is too small, ``default_variance``.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mmot_jax.errors import InputError
from mmot_jax.geometry import wrap_angle_np
from mmot_jax.io import atomic_write_text
from mmot_jax.settings import EstimateCovariance
from mmot_jax.types import OBS_DIM, STATE_DIM, Detections, SceneGT

BOX_OBS = 7  # x, y, z, yaw, l, w, h
YAW = 3
MOTION = (0, 1, 2, 3)  # x, y, z, yaw: the entries with a velocity in the state
VEL_STATE = (7, 8, 9, 10)  # dx, dy, dz, dyaw
VEL_OBS = (7, 8)  # dx, dy observation rows


@dataclasses.dataclass(frozen=True)
class Covariances:
    """Per-class covariances in the dataset's class order (host NumPy, float64).

    Attributes:
      P0: [C, 11, 11] initial state covariance.
      Q: [C, 11, 11] process noise.
      R: [C, 9, 9] observation noise.
      obs_mask: [9] 1 = observed, 0 = row switched off.
      classes: the C class names.
      source: human-readable origin ("preset pt2020", "estimated on kitti train", a file path).
      counts: per class, the number of samples behind R, the velocity R rows, Q, and P0's velocity block.
      fallbacks: "class:statistic" entries of classes present in the split that fell back to the
        pooled/default value (too few samples).
      absent: classes with neither detections nor GT in the split (pooled/default values, no warning:
        they cannot occur when tracking the same dataset's other split either).
    """

    P0: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    obs_mask: np.ndarray
    classes: tuple[str, ...]
    source: str = ""
    counts: Mapping[str, Mapping[str, int]] = dataclasses.field(default_factory=dict)
    fallbacks: tuple[str, ...] = ()
    absent: tuple[str, ...] = ()


# ---------------------------------------------------------------------------------------------
# Presets and covariance files


def _lookup_class(table: Mapping[str, Any], aliases: Mapping[str, str], name: str, where: str) -> Any:
    """Case-insensitive class lookup with aliases (e.g. KITTI "Cyclist" -> nuScenes "bicycle")."""
    lower = {k.lower(): v for k, v in table.items()}
    key = name.lower()
    key = {k.lower(): v.lower() for k, v in aliases.items()}.get(key, key) if key not in lower else key
    if key not in lower:
        raise InputError(f"{where}: no covariances for class {name!r}; the file has {sorted(table)}")
    return lower[key]


def _diag_vector(values: Any, length: int, where: str) -> np.ndarray:
    """A list of variances -> float64 [length]; finite and non-negative, else InputError."""
    try:
        vec = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected a list of numbers, got {values!r}") from None
    if vec.shape != (length,):
        raise InputError(f"{where}: expected {length} variances, got shape {vec.shape}")
    if not np.all(np.isfinite(vec)) or np.any(vec < 0):
        raise InputError(f"{where}: variances must be finite and >= 0, got {vec.tolist()}")
    return vec


def preset(table: Mapping[str, Any], classes: Sequence[str], where: str = "covariance preset") -> Covariances:
    """Build per-class diagonal covariances from a preset (the layout of conf/covariance/pt2020.yaml).

    Layout: ``classes: {name: {P0: [11], Q: [11], R: [7 or 9]}}``, ``obs_mask: [9]``, optional
    ``class_aliases: {dataset name: preset name}`` and ``unobserved_variance`` (the R entry of a
    switched-off row when R has only 7 values: it never enters the filter, it only keeps R PSD).

    Args:
      table: a plain mapping in that layout (a covariance file's content, or
        ``mmot_jax.config.as_dict`` of a :class:`~mmot_jax.settings.PresetCovariance`).
      classes: the dataset's C class names, in label order.
      where: name used in error messages (file path or preset name).
    Returns:
      Covariances with P0 [C, 11, 11], Q [C, 11, 11], R [C, 9, 9], obs_mask [9].
    """
    per_class = table.get("classes")
    if not isinstance(per_class, Mapping) or not per_class:
        raise InputError(f"{where}: missing or empty 'classes' table")
    aliases = table.get("class_aliases") or {}
    obs_mask = _diag_vector(table.get("obs_mask", [1.0] * OBS_DIM), OBS_DIM, f"{where}: obs_mask")
    unobserved = float(table.get("unobserved_variance", 1.0))
    p0, q, r = [], [], []
    for name in classes:
        entry = _lookup_class(per_class, aliases, name, where)
        if not isinstance(entry, Mapping):
            raise InputError(f"{where}: classes.{name} must be a mapping with P0, Q, R")
        p0.append(_diag_vector(entry.get("P0"), STATE_DIM, f"{where}: {name}.P0"))
        q.append(_diag_vector(entry.get("Q"), STATE_DIM, f"{where}: {name}.Q"))
        r_list = list(entry.get("R") or [])
        if len(r_list) == BOX_OBS:
            r_list = r_list + [unobserved] * (OBS_DIM - BOX_OBS)
        r.append(_diag_vector(r_list, OBS_DIM, f"{where}: {name}.R"))
    r_arr = np.stack([np.diag(v) for v in r])
    observed = obs_mask > 0
    if np.any(np.diagonal(r_arr, axis1=1, axis2=2)[:, observed] <= 0):
        raise InputError(f"{where}: R must be positive on every observed row")
    return Covariances(
        P0=np.stack([np.diag(v) for v in p0]),
        Q=np.stack([np.diag(v) for v in q]),
        R=r_arr,
        obs_mask=obs_mask,
        classes=tuple(classes),
        source=str(table.get("name") or where),
    )


def load_file(path: str | Path, classes: Sequence[str]) -> Covariances:
    """Load a covariance file written by :func:`write_file` (or any file in the preset layout).

    Args:
      path: YAML file.
      classes: the dataset's class names in label order.
    Returns:
      Covariances; ``source`` is the path.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"covariance file not found: {path}")
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise InputError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(cfg, Mapping):
        raise InputError(f"{path}: expected a mapping at the top level")
    cov = preset(cfg, classes, where=str(path))
    return dataclasses.replace(cov, source=f"file {path}")


def write_file(
    path: str | Path, cov: Covariances, name: str, description: str, extra: Mapping | None = None
) -> None:
    """Write ``cov`` as a YAML covariance config in the layout of conf/covariance/pt2020.yaml.

    Only the diagonals are written (the estimation is diagonal, as in PT).

    Args:
      path: output YAML file (written atomically).
      cov: the covariances.
      name: value of the ``name`` key.
      description: free text (``description`` key).
      extra: more top-level keys (e.g. the estimation settings and sample counts).
    """
    table = {}
    for c, cls in enumerate(cov.classes):
        table[cls] = {
            "P0": [float(v) for v in np.diag(cov.P0[c])],
            "Q": [float(v) for v in np.diag(cov.Q[c])],
            "R": [float(v) for v in np.diag(cov.R[c])],
        }
    doc = {
        "source": "file",
        "name": name,
        "description": description,
        "obs_mask": [float(v) for v in cov.obs_mask],
        "classes": table,
    }
    if extra:
        doc.update(dict(extra))
    atomic_write_text(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=200))


# ---------------------------------------------------------------------------------------------
# Estimation (PT-2020 method) on the padded NumPy arrays of the loaders


def _yaw_residual(d: np.ndarray, mode: str) -> np.ndarray:
    """Heading residual det - gt under ``mode`` (see the module docstring)."""
    if mode == "raw":
        return d
    d = wrap_angle_np(d)
    if mode == "mod_pi":
        d = np.where(np.abs(d) > 0.5 * np.pi, wrap_angle_np(d + np.pi), d)
    return d


def _match_frame(det_xy: np.ndarray, gt_xy: np.ndarray, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment on BEV centre distance, pairs kept if closer than ``max_dist``.

    Args:
      det_xy: [n, 2]; gt_xy: [g, 2].
    Returns:
      (det_idx [k], gt_idx [k]) accepted pairs.
    """
    # scipy.optimize costs ~1 s of import: only the estimation from a train split needs it
    from scipy.optimize import linear_sum_assignment

    dist = np.linalg.norm(det_xy[:, None, :] - gt_xy[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(dist)
    keep = dist[rows, cols] < max_dist
    return rows[keep], cols[keep]


def _gt_tables(gt: SceneGT, num_frames: int, cls: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense per-object GT table of one scene and class.

    Returns:
      (box [T, K, 7] with NaN where the object is absent, ids [K]).
    """
    valid = gt.valid[:num_frames] & (gt.label[:num_frames] == cls)
    ids = np.unique(gt.track_id[:num_frames][valid])
    table = np.full((num_frames, len(ids), BOX_OBS), np.nan)
    t_idx, g_idx = np.nonzero(valid)
    k_idx = np.searchsorted(ids, gt.track_id[:num_frames][t_idx, g_idx])
    table[t_idx, k_idx] = gt.box[t_idx, g_idx, :BOX_OBS]
    return table, ids


def _gt_motion(table: np.ndarray) -> np.ndarray:
    """First differences of x, y, z, yaw along T (heading wrapped): [T, K, 7] -> [T-1, K, 4]; NaN at gaps."""
    d = np.diff(table[..., list(MOTION)], axis=0)
    d[..., YAW] = wrap_angle_np(d[..., YAW])
    return d


def _displacement(table: np.ndarray) -> np.ndarray:
    """GT x, y displacement over the frame ending at t (backward), forward where t-1 is absent.

    Returns:
      [T, K, 2] metres per frame, NaN where neither neighbour exists.
    """
    xy = table[..., :2]
    back = np.full_like(xy, np.nan)
    back[1:] = xy[1:] - xy[:-1]
    fwd = np.full_like(xy, np.nan)
    fwd[:-1] = xy[1:] - xy[:-1]
    return np.where(np.isnan(back), fwd, back)


def _scene_samples(
    dets: Detections,
    s: int,
    gt: SceneGT,
    num_frames: int,
    cls: int,
    has_velocity: bool,
    yaw_residual: str,
    match_distance_m: float,
) -> dict[str, np.ndarray]:
    """All estimation samples of one scene and class.

    Returns:
      dict with "err" [k, 7], "vel_err" [k', 2], "err_change" [k'', 4], "accel" [a, 4], "motion" [m, 4].
    """
    table, ids = _gt_tables(gt, num_frames, cls)
    det_index = _associate(dets, s, table, cls, match_distance_m)
    num_obj = len(ids)
    err_table = np.full((num_frames, num_obj, BOX_OBS), np.nan)
    vel_err = []
    disp = _displacement(table) if has_velocity else None
    box, vel = np.asarray(dets.box[s]), np.asarray(dets.vel[s])
    for t in range(num_frames):
        k_sel = np.nonzero(det_index[t] >= 0)[0]
        if len(k_sel) == 0:
            continue
        k_sel = k_sel[np.argsort(det_index[t, k_sel])]  # detection order, as the Hungarian rows come
        d_sel = det_index[t, k_sel]
        err = box[t, d_sel, :BOX_OBS].astype(np.float64) - table[t, k_sel]
        err[:, YAW] = _yaw_residual(err[:, YAW], yaw_residual)
        err_table[t, k_sel] = err
        if has_velocity:
            ve = vel[t, d_sel].astype(np.float64) - disp[t, k_sel]
            vel_err.append(ve[~np.isnan(ve).any(axis=1)])
    matched = ~np.isnan(err_table[..., 0])
    change = (err_table[1:] - err_table[:-1])[..., list(MOTION)]
    motion = _gt_motion(table)
    # second differences = differences of the (heading-wrapped) first differences
    accel = np.diff(motion, axis=0)
    accel[..., YAW] = wrap_angle_np(accel[..., YAW])
    return {
        "err": err_table[matched],
        "vel_err": np.concatenate(vel_err) if vel_err else np.zeros((0, 2)),
        "err_change": change[~np.isnan(change).any(axis=-1)],
        "accel": accel[~np.isnan(accel).any(axis=-1)],
        "motion": motion[~np.isnan(motion).any(axis=-1)],
    }


def _stat(samples: np.ndarray, kind: str) -> np.ndarray:
    """Per-column variance ("var", ddof 0 as np.var in PT) or mean square ("ms")."""
    if kind == "ms":
        return np.mean(samples * samples, axis=0)
    return np.var(samples, axis=0)


def estimate(
    dets: Detections,
    gts: Sequence[SceneGT],
    metas: Sequence[Any],
    classes: Sequence[str],
    has_velocity: bool,
    settings: EstimateCovariance = EstimateCovariance(),
    source: str = "estimated",
) -> Covariances:
    """Estimate per-class P0, Q, R from detections and GT of a training split (PT-2020 method).

    Args:
      dets: padded detections of S scenes (NumPy leaves): box [S, T, N, 7], vel [S, T, N, 2],
        label [S, T, N], valid [S, T, N].
      gts: S SceneGT records (box [T, G, 7], track_id [T, G], label [T, G], valid [T, G]).
      metas: S SceneMeta records (``num_frames`` bounds the frames used).
      classes: the C class names that ``label`` indexes.
      has_velocity: whether the detector reports velocity (estimate the two velocity rows of R and
        observe them; otherwise ``obs_mask`` switches them off).
      settings: ``p0_velocity`` ("pt" | "gt_motion"), ``yaw_residual`` ("raw" | "wrap" | "mod_pi"; module
        docstring), ``match_distance_m`` (BEV centre distance below which a Hungarian pair counts as
        matched), ``min_samples`` (fewer -> the pooled, then ``default_variance``, fallback).
      source: text stored in ``Covariances.source``.
    Returns:
      Covariances (diagonal) with finite, non-negative entries; R positive on observed rows.
    """
    p0_velocity, yaw_residual = settings.p0_velocity, settings.yaw_residual
    match_distance_m, min_samples = settings.match_distance_m, settings.min_samples
    default_variance = settings.default_variance
    num_scenes = np.asarray(dets.box).shape[0]
    if len(gts) != num_scenes or len(metas) != num_scenes:
        raise InputError(f"estimate: {num_scenes} detection scenes but {len(gts)} GT / {len(metas)} metas")
    keys = ("err", "vel_err", "err_change", "accel", "motion")
    widths = {"err": BOX_OBS, "vel_err": 2, "err_change": 4, "accel": 4, "motion": 4}
    per_class = {c: {k: [] for k in keys} for c in range(len(classes))}
    for s in range(num_scenes):
        num_frames = min(int(metas[s].num_frames), np.asarray(dets.box).shape[1], gts[s].box.shape[0])
        for c in range(len(classes)):
            smp = _scene_samples(dets, s, gts[s], num_frames, c, has_velocity, yaw_residual, match_distance_m)
            for k in keys:
                per_class[c][k].append(smp[k])
    samples = {
        c: {k: np.concatenate(v[k]) if v[k] else np.zeros((0, widths[k])) for k in keys}
        for c, v in per_class.items()
    }
    pooled = {k: np.concatenate([samples[c][k] for c in samples]) for k in keys}
    p0_key, p0_kind = ("motion", "ms") if p0_velocity == "gt_motion" else ("err_change", "var")
    needed = [("err", "var"), ("accel", "var"), (p0_key, p0_kind)] + (
        [("vel_err", "var")] if has_velocity else []
    )
    fallbacks: list[str] = []
    label_valid = [(np.asarray(dets.label)[np.asarray(dets.valid)])] + [g.label[g.valid] for g in gts]
    present = set(np.unique(np.concatenate([np.ravel(v) for v in label_valid])).tolist())
    absent = tuple(classes[c] for c in range(len(classes)) if c not in present)
    counts: dict[str, dict[str, int]] = {}

    def stat(c: int, key: str, kind: str) -> np.ndarray:
        if len(samples[c][key]) >= min_samples:
            return _stat(samples[c][key], kind)
        if classes[c] not in absent:
            fallbacks.append(f"{classes[c]}:{key}")
        if len(pooled[key]) >= min_samples:
            return _stat(pooled[key], kind)
        return np.full(widths[key], default_variance)

    P0 = np.zeros((len(classes), STATE_DIM, STATE_DIM))
    Q = np.zeros_like(P0)
    R = np.zeros((len(classes), OBS_DIM, OBS_DIM))
    for c in range(len(classes)):
        vals = {key: stat(c, key, kind) for key, kind in needed}
        counts[classes[c]] = {key: int(len(samples[c][key])) for key, _ in needed}
        r = np.full(OBS_DIM, default_variance)
        r[:BOX_OBS] = vals["err"]
        if has_velocity:
            r[list(VEL_OBS)] = vals["vel_err"]
        q = np.zeros(STATE_DIM)
        q[list(MOTION)] = vals["accel"]
        q[list(VEL_STATE)] = vals["accel"]
        # a zero variance on an observed row (e.g. a detector that copies GT heights) would make S
        # singular: floor it at a tiny fraction of the default
        r = np.maximum(r, default_variance * np.finfo(np.float32).eps)
        p0 = np.zeros(STATE_DIM)
        p0[:BOX_OBS] = r[:BOX_OBS]
        p0[list(VEL_STATE)] = vals[p0_key]
        R[c], Q[c], P0[c] = np.diag(r), np.diag(q), np.diag(p0)
    if fallbacks:
        warnings.warn(
            f"covariance estimation: {len(fallbacks)} statistics had < {min_samples} samples and used the "
            f"pooled/default value: {fallbacks}",
            stacklevel=2,
        )
    obs_mask = np.ones(OBS_DIM)
    if not has_velocity:
        obs_mask[list(VEL_OBS)] = 0.0
    return Covariances(
        P0=P0,
        Q=Q,
        R=R,
        obs_mask=obs_mask,
        classes=tuple(classes),
        source=source,
        counts=counts,
        fallbacks=tuple(fallbacks),
        absent=absent,
    )


# ---------------------------------------------------------------------------------------------
# GT association as detection indices (the learned covariances' training sequences)


def associated_detections(
    dets: Detections, s: int, gt: SceneGT, num_frames: int, cls: int, match_distance_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """The per-frame GT association of :func:`estimate` for one scene and class, as detection indices.

    Same matching as the estimation samples (:func:`_match_frame` on the BEV centres of the class's
    valid detections and present GT objects, pairs closer than ``match_distance_m``).

    Args:
      dets: padded detections (NumPy leaves [S, T, N, ...]).
      s: scene index.
      gt: the scene's SceneGT.
      num_frames: frames used.
      cls: class index.
      match_distance_m: acceptance distance of a Hungarian pair.
    Returns:
      (det_index [T, K] int64, the detection of frame t matched to GT object k or -1; ids [K] GT ids).
    """
    table, ids = _gt_tables(gt, num_frames, cls)
    return _associate(dets, s, table, cls, match_distance_m), ids


def _associate(dets: Detections, s: int, table: np.ndarray, cls: int, match_distance_m: float) -> np.ndarray:
    """:func:`associated_detections` on the scene's GT table [T, K, 7] (NaN: absent) -> det_index [T, K]."""
    num_frames = table.shape[0]
    det_index = np.full(table.shape[:2], -1, np.int64)
    box = np.asarray(dets.box[s])
    det_ok = np.asarray(dets.valid[s]) & (np.asarray(dets.label[s]) == cls)
    for t in range(num_frames):
        k_present = np.nonzero(~np.isnan(table[t, :, 0]))[0]
        d_idx = np.nonzero(det_ok[t])[0]
        if len(k_present) == 0 or len(d_idx) == 0:
            continue
        rows, cols = _match_frame(box[t, d_idx, :2], table[t, k_present, :2], match_distance_m)
        det_index[t, k_present[cols]] = d_idx[rows]
    return det_index
