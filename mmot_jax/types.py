"""Shared pytree types: the contract between data loaders, the tracker and the writers.

All arrays are padded to static sizes and carry a boolean ``valid`` mask (True = real).
Functions are written for ONE scene; a batch of scenes adds a leading axis S (``jax.vmap``).

Letters: T frames, N detections per frame, M track capacity, C classes.
State order (11): x, y, z, yaw, l, w, h, dx, dy, dz, dyaw.
Observation order (9): x, y, z, yaw, l, w, h, dx, dy   (dx, dy = detector velocity * frame interval).
Box order (7): x, y, z, yaw, l, w, h  (centre of the box, tracking frame, per-scene origin subtracted).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import pytree

STATE_DIM = 11
OBS_DIM = 9
BOX_DIM = 7

NO_ID = -1  # track_id of an empty slot
NO_DET = -1  # det_index of a track that matched no detection this frame


@pytree.dataclass
class Detections:
    """Padded detections of one scene.

    ``vel`` holds dx, dy already multiplied by the frame interval (metres per frame).
    Datasets without detector velocity (KITTI PointRCNN) put zeros there and switch the two
    velocity rows off through ``TrackerParams.obs_mask``.
    """

    box: jax.Array  # [T, N, 7] float32
    vel: jax.Array  # [T, N, 2] float32, metres per frame
    score: jax.Array  # [T, N] float32
    label: jax.Array  # [T, N] int32 class index into the dataset's class list
    valid: jax.Array  # [T, N] bool
    frame_valid: jax.Array  # [T] bool; False for padding frames after the scene's end

    @property
    def num_frames(self) -> int:
        return self.box.shape[-3]

    @property
    def capacity(self) -> int:
        return self.box.shape[-2]


@pytree.dataclass
class TrackerParams:
    """Numeric tracker parameters: traced leaves, so one compiled tracker can vmap over a grid.

    Covariances are full matrices per class (presets are diagonal).
    """

    P0: jax.Array  # [C, 11, 11] initial state covariance
    Q: jax.Array  # [C, 11, 11] process noise
    R: jax.Array  # [C, 9, 9] observation noise
    obs_mask: jax.Array  # [9] float32 1 = observed, 0 = row switched off (e.g. no detector velocity)
    threshold: jax.Array  # [] match threshold: Mahalanobis T (11), or cost gate of the chosen distance
    centre_gate: jax.Array  # [C] per-class centre-distance gates (CenterPoint-style), metres
    max_age: jax.Array  # [] int32 delete after this many consecutive misses
    min_hits: jax.Array  # [] int32 hits before a track is reported
    min_score: jax.Array  # [] detections below this score are ignored (0 keeps all; traced for sweeps)


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Structural (static) tracker settings: changing one recompiles."""

    capacity: int = 128  # M, static track-table size
    num_classes: int = 7  # C
    distance: str = "mahalanobis"  # mahalanobis | centre | iou | giou
    matcher: str = "greedy"  # greedy | hungarian
    # full: [11, 11] state covariances; axes: their axis-block entries only (mmot_jax.kalman_axes), the
    # same floats for P0 / Q / R zero off the axis blocks (every preset and estimate): tracker_config
    # picks it for such covariances, and the tracker refuses concrete params that do not qualify
    covariance: str = "full"

    def __post_init__(self) -> None:
        if self.covariance not in COVARIANCE_FORMS:
            raise ValueError(
                f"TrackerConfig.covariance must be one of {COVARIANCE_FORMS}, got {self.covariance!r}")


COVARIANCE_FORMS = ("full", "axes")


def class_table(table: dict | float | None, classes: tuple[str, ...], default: float) -> np.ndarray:
    """Per-class values from a ``{class: value}`` table (case-insensitive; a ``default`` key, else
    ``default``), a single number for every class, or None (``default`` everywhere). Returns [C]."""
    if table is None:
        return np.full(len(classes), float(default))
    if isinstance(table, int | float):
        return np.full(len(classes), float(table))
    lower = {str(k).lower(): float(v) for k, v in table.items()}
    fallback = lower.get("default", float(default))
    return np.array([lower.get(c.lower(), fallback) for c in classes])


def tracker_params(cov, tracker) -> TrackerParams:
    """TrackerParams (float32 jnp leaves) from per-class covariances and the tracker settings.

    Args:
      cov: :class:`mmot_jax.covariance.Covariances` in the dataset's class order (P0, Q [C, 11, 11],
        R [C, 9, 9], obs_mask [9], classes).
      tracker: :class:`mmot_jax.settings.TrackerSettings` (threshold, centre_gate, max_age, min_hits,
        min_score).
    """
    gates = class_table(tracker.centre_gate, tuple(cov.classes), np.inf)
    # an absent gate means "no gate": the largest float32 keeps the comparison cost < gate meaningful
    gates = np.where(np.isfinite(gates), gates, np.finfo(np.float32).max)
    min_score = -np.inf if tracker.min_score is None else tracker.min_score
    f32 = jnp.float32
    return TrackerParams(
        P0=jnp.asarray(cov.P0, f32),
        Q=jnp.asarray(cov.Q, f32),
        R=jnp.asarray(cov.R, f32),
        obs_mask=jnp.asarray(cov.obs_mask, f32),
        threshold=jnp.asarray(tracker.threshold, f32),
        centre_gate=jnp.asarray(gates, f32),
        max_age=jnp.asarray(tracker.max_age, jnp.int32),
        min_hits=jnp.asarray(tracker.min_hits, jnp.int32),
        min_score=jnp.asarray(min_score, f32),
    )


def tracker_config(tracker, num_classes: int, dets: Detections | None = None, max_age: int | None = None,
                   min_score: float | None = None, cov=None) -> TrackerConfig:
    """The static TrackerConfig of :class:`mmot_jax.settings.TrackerSettings` for C classes.

    ``tracker.capacity`` None sizes the track table from the detections it will track
    (:func:`mmot_jax.lifecycle.sized_capacity`: no birth can overflow it).

    Args:
      tracker: TrackerSettings (capacity, distance, matcher, max_age, min_score).
      num_classes: C.
      dets: the padded Detections [S, T, N, ...] to be tracked (needed when the capacity is None).
      max_age: the largest max_age the table is stepped with (default ``tracker.max_age``; a sweep
        passes its grid's largest).
      min_score: the lowest score floor it is stepped with (default ``tracker.min_score``; None: every
        valid detection counts).
      cov: the Covariances it is stepped with: zero off the axis blocks (every preset and estimate),
        the table stores the axis-block form (``covariance="axes"``, :mod:`mmot_jax.kalman_axes`: the
        same outputs, a fraction of the work); None or any other: full matrices.
    """
    capacity = tracker.capacity
    if capacity is None:
        if dets is None:
            raise ValueError("tracker_config: tracker.capacity is None (sized from the data): pass dets")
        from mmot_jax import lifecycle  # lifecycle imports this module

        floor = tracker.min_score if min_score is None else min_score
        capacity = lifecycle.sized_capacity(lifecycle.active_detections(dets, floor), dets.frame_valid,
                                            tracker.max_age if max_age is None else max_age)
    from mmot_jax import kalman_axes  # kalman_axes imports this module

    axes = cov is not None and kalman_axes.axis_structured(cov.P0, cov.Q, cov.R)
    return TrackerConfig(capacity=int(capacity), num_classes=int(num_classes), distance=tracker.distance,
                         matcher=tracker.matcher, covariance="axes" if axes else "full")


@pytree.dataclass
class TrackOutputs:
    """Per-frame tracker outputs of one scene (the track table after each step)."""

    box: jax.Array  # [T, M, 7] posterior box, or the predicted box of a coasting track
    vel: jax.Array  # [T, M, 2] dx, dy per frame
    track_id: jax.Array  # [T, M] int32, NO_ID for empty slots; unique per scene, never reused
    score: jax.Array  # [T, M] score of the last matched detection
    label: jax.Array  # [T, M] int32
    reported: jax.Array  # [T, M] bool: the PT reporting rule holds (write this box)
    det_index: jax.Array  # [T, M] int32 detection matched this frame, NO_DET otherwise
    overflow: jax.Array  # [T] int32 new tracks that did not fit the capacity this frame
    # [T] int32 candidate pairs of the learned cost that did not fit its pair budget this frame
    # (mmot_jax.nn.pair_lists); None without a pair list (the baseline, the dense learned cost)
    pair_overflow: jax.Array | None = None


# ---------------------------------------------------------------------------------------------
# Host-side (NumPy) records: what loaders return besides the padded Detections.


@dataclasses.dataclass
class SceneMeta:
    """Host metadata of one scene, needed to write results back in the dataset's own format."""

    name: str  # scene token (nuScenes) or sequence id "0001" (KITTI)
    frame_tokens: list[str]  # [T_scene] sample tokens (nuScenes) or frame ids as strings (KITTI)
    timestamps: list[int]  # [T_scene] microseconds
    origin: tuple[float, float, float]  # subtracted from x, y, z before tracking; add back on output
    classes: tuple[str, ...]  # class list that ``label`` indexes
    extra: dict = dataclasses.field(default_factory=dict)  # dataset-specific (calib, ego poses, ...)

    @property
    def num_frames(self) -> int:
        return len(self.frame_tokens)


@dataclasses.dataclass
class SceneGT:
    """Padded ground truth of one scene (NumPy), in the same tracking frame as the detections."""

    box: np.ndarray  # [T, G, 7] float
    vel: np.ndarray  # [T, G, 2] metres per frame (0 where unknown)
    track_id: np.ndarray  # [T, G] int64 integer id, unique per object within the scene
    label: np.ndarray  # [T, G] int32 class index
    valid: np.ndarray  # [T, G] bool
