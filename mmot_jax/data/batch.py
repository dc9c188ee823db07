"""Padding variable-length per-frame arrays into static-shape batches, and splitting them back.

Host side, NumPy only: the leaves of the returned ``Detections`` are NumPy arrays; cast them with
``jax.tree_util.tree_map(jnp.asarray, dets)`` at the call site.

Capacity: by default N is the largest per-frame count over the whole batch rounded up to a multiple of
``CAPACITY_MULTIPLE`` (so nearby batch sizes share one compiled tracker). A caller that fixes the
capacity chooses what happens to a frame with more rows: ``overflow="raise"`` (an ``InputError``) or
``overflow="drop"`` (keep the highest-scoring rows, and the number dropped per frame is returned).
Nothing is ever dropped silently.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from mmot_jax.errors import InputError
from mmot_jax.types import BOX_DIM, NO_ID, Detections, SceneGT

CAPACITY_MULTIPLE = 8  # static sizes are rounded up to this, so slightly different batches reuse one jit
MIN_CAPACITY = CAPACITY_MULTIPLE  # a batch of empty frames still gets a non-zero slot axis
VEL_DIM = 2

Overflow = Literal["raise", "drop"]


@dataclasses.dataclass(frozen=True)
class FrameDets:
    """Unpadded detections of one frame (n rows)."""

    box: np.ndarray  # [n, 7] x, y, z, yaw, l, w, h (tracking frame, origin subtracted)
    vel: np.ndarray  # [n, 2] dx, dy in metres per frame
    score: np.ndarray  # [n]
    label: np.ndarray  # [n] int class index

    def __len__(self) -> int:
        return int(self.score.shape[0])


@dataclasses.dataclass(frozen=True)
class FrameGT:
    """Unpadded ground truth of one frame (g rows)."""

    box: np.ndarray  # [g, 7]
    vel: np.ndarray  # [g, 2] metres per frame (0 where unknown)
    track_id: np.ndarray  # [g] int
    label: np.ndarray  # [g] int class index

    def __len__(self) -> int:
        return int(self.track_id.shape[0])


def empty_frame_dets() -> FrameDets:
    """A frame without detections (shapes [0, 7], [0, 2], [0], [0])."""
    return FrameDets(
        box=np.zeros((0, BOX_DIM), np.float32),
        vel=np.zeros((0, VEL_DIM), np.float32),
        score=np.zeros((0,), np.float32),
        label=np.zeros((0,), np.int32),
    )


def round_capacity(count: int, multiple: int = CAPACITY_MULTIPLE) -> int:
    """Smallest multiple of ``multiple`` that is >= max(count, 1) (at least ``multiple``)."""
    return max(MIN_CAPACITY, -(-int(count) // multiple) * multiple)


def _check_frame(rows: Any, fields: dict[str, int], where: str) -> int:
    """Check the leading dims agree and the trailing dims are as expected; return the row count."""
    n = None
    for name, width in fields.items():
        arr = np.asarray(getattr(rows, name))
        want_ndim = 1 if width == 0 else 2
        if arr.ndim != want_ndim or (width and arr.shape[1] != width):
            expected = f"[n, {width}]" if width else "[n]"
            raise InputError(f"{where}: field {name!r} has shape {arr.shape}, expected {expected}")
        if n is None:
            n = arr.shape[0]
        elif arr.shape[0] != n:
            raise InputError(f"{where}: field {name!r} has {arr.shape[0]} rows, expected {n}")
    return int(n or 0)


def resolve_capacity(
    counts: list[list[int]], capacity: int | None, overflow: Overflow, what: str
) -> int:
    """Static slot count for per-frame row counts.

    Args:
      counts: [S][T] row counts.
      capacity: the caller's capacity, or None for the rounded maximum.
      overflow: "raise" (an over-full frame is an ``InputError``) or "drop" (allowed; rows are dropped
        and counted by the caller).
      what: name used in the error message.

    Returns:
      The static slot count.
    """
    if overflow not in ("raise", "drop"):
        raise ValueError(f"overflow must be 'raise' or 'drop', got {overflow!r}")
    largest = max((c for scene in counts for c in scene), default=0)
    if capacity is None:
        return round_capacity(largest)
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if largest > capacity and overflow == "raise":
        s, t = next((s, t) for s, scene in enumerate(counts) for t, c in enumerate(scene) if c == largest)
        raise InputError(
            f"{what}: scene {s} frame {t} has {largest} rows but the capacity is {capacity} "
            "(raise the capacity, or pass overflow='drop' to keep the highest-scoring rows "
            "and count the rest)"
        )
    return int(capacity)


def top_rows(score: np.ndarray, capacity: int) -> np.ndarray:
    """Rows kept when a frame overflows: the ``capacity`` highest scores, in their original order.

    Args:
      score: [n] scores.
      capacity: slots available.

    Returns:
      [min(n, capacity)] int indices, increasing (ties keep the earlier row).
    """
    if score.shape[0] <= capacity:
        return np.arange(score.shape[0])
    order = np.argsort(-score, kind="stable")[:capacity]
    return np.sort(order)


def pad_scenes_counted(
    scenes: Sequence[Sequence[FrameDets]],
    capacity: int | None = None,
    overflow: Overflow = "raise",
    num_frames: int | None = None,
) -> tuple[Detections, np.ndarray]:
    """Pad per-scene, per-frame detections into one batch, and count what did not fit.

    Args:
      scenes: S scenes, each a sequence of T_s ``FrameDets`` (frame order).
      capacity: static N; None = max count over the batch rounded up to ``CAPACITY_MULTIPLE``.
      overflow: what to do with a frame holding more than ``capacity`` rows: "raise" or "drop"
        (keep the highest-scoring ``capacity`` rows in their original order).
      num_frames: static T; None = the longest scene. Shorter scenes get padding frames
        (``frame_valid`` False).

    Returns:
      (dets, dropped): ``Detections`` with NumPy leaves [S, T, N, ...]; ``dropped`` [S, T] int64
      rows dropped per frame (all zero unless overflow="drop" and a frame overflowed).
    """
    fields = {"box": BOX_DIM, "vel": VEL_DIM, "score": 0, "label": 0}
    counts = [
        [_check_frame(f, fields, f"scene {s} frame {t}") for t, f in enumerate(scene)]
        for s, scene in enumerate(scenes)
    ]
    n_cap = resolve_capacity(counts, capacity, overflow, "detections")
    longest = max((len(scene) for scene in scenes), default=0)
    t_cap = longest if num_frames is None else int(num_frames)
    if t_cap < longest:
        raise ValueError(f"num_frames={num_frames} is shorter than the longest scene ({longest} frames)")
    n_scenes = len(scenes)
    box = np.zeros((n_scenes, t_cap, n_cap, BOX_DIM), np.float32)
    vel = np.zeros((n_scenes, t_cap, n_cap, VEL_DIM), np.float32)
    score = np.zeros((n_scenes, t_cap, n_cap), np.float32)
    label = np.zeros((n_scenes, t_cap, n_cap), np.int32)
    valid = np.zeros((n_scenes, t_cap, n_cap), bool)
    frame_valid = np.zeros((n_scenes, t_cap), bool)
    dropped = np.zeros((n_scenes, t_cap), np.int64)
    for s, scene in enumerate(scenes):
        frame_valid[s, : len(scene)] = True
        for t, f in enumerate(scene):
            f_score = np.asarray(f.score)
            keep = top_rows(f_score, n_cap)
            n = keep.shape[0]
            dropped[s, t] = f_score.shape[0] - n
            box[s, t, :n] = np.asarray(f.box)[keep]
            vel[s, t, :n] = np.asarray(f.vel)[keep]
            score[s, t, :n] = f_score[keep]
            label[s, t, :n] = np.asarray(f.label)[keep]
            valid[s, t, :n] = True
    dets = Detections(box=box, vel=vel, score=score, label=label, valid=valid, frame_valid=frame_valid)
    return dets, dropped


def pad_scenes(
    scenes: Sequence[Sequence[FrameDets]], capacity: int | None = None, num_frames: int | None = None
) -> Detections:
    """Pad per-scene, per-frame detections into one batch; an over-full frame is an ``InputError``.

    Args:
      scenes: S scenes, each a sequence of T_s ``FrameDets``.
      capacity: static N (None = max count rounded up to ``CAPACITY_MULTIPLE``).
      num_frames: static T (None = the longest scene).

    Returns:
      ``Detections`` with NumPy leaves [S, T, N, ...]. Use ``pad_scenes_counted`` to drop and count.
    """
    dets, _ = pad_scenes_counted(scenes, capacity=capacity, overflow="raise", num_frames=num_frames)
    return dets


def pad_gt(scenes: Sequence[Sequence[FrameGT]], capacity: int | None = None) -> list[SceneGT]:
    """Pad per-frame ground truth into one ``SceneGT`` per scene, with a common slot count G.

    GT is never dropped: a frame with more than ``capacity`` objects is an ``InputError``.

    Args:
      scenes: S scenes, each a sequence of T_s ``FrameGT``.
      capacity: static G (None = max count over all scenes rounded up to ``CAPACITY_MULTIPLE``).

    Returns:
      S ``SceneGT`` records, each [T_s, G, ...] (scene length kept: GT has no padding frames).
    """
    fields = {"box": BOX_DIM, "vel": VEL_DIM, "track_id": 0, "label": 0}
    counts = [
        [_check_frame(f, fields, f"GT scene {s} frame {t}") for t, f in enumerate(scene)]
        for s, scene in enumerate(scenes)
    ]
    g_cap = resolve_capacity(counts, capacity, "raise", "ground truth")
    out = []
    for scene in scenes:
        n_frames = len(scene)
        box = np.zeros((n_frames, g_cap, BOX_DIM), np.float32)
        vel = np.zeros((n_frames, g_cap, VEL_DIM), np.float32)
        track_id = np.full((n_frames, g_cap), NO_ID, np.int64)
        label = np.zeros((n_frames, g_cap), np.int32)
        valid = np.zeros((n_frames, g_cap), bool)
        for t, f in enumerate(scene):
            n = len(f)
            box[t, :n] = f.box
            vel[t, :n] = f.vel
            track_id[t, :n] = f.track_id
            label[t, :n] = f.label
            valid[t, :n] = True
        out.append(SceneGT(box=box, vel=vel, track_id=track_id, label=label, valid=valid))
    return out


def split_scenes(batch: Any, num_frames: Sequence[int] | None = None) -> list[Any]:
    """Split a batched dataclass (``Detections``, ``TrackOutputs``, ...) back into one per scene.

    Every leaf must have the layout [S, T, ...]; scene s keeps its first ``num_frames[s]`` frames.

    Args:
      batch: a dataclass whose array fields all have leading axes [S, T].
      num_frames: [S] scene lengths (None = keep all T frames, e.g. from ``frame_valid.sum(-1)``).

    Returns:
      S dataclasses of the same type with leaves [T_s, ...].
    """
    fields = [f.name for f in dataclasses.fields(batch)]
    leaves = {name: np.asarray(getattr(batch, name)) for name in fields}
    n_scenes = leaves[fields[0]].shape[0]
    if num_frames is None:
        num_frames = [leaves[fields[0]].shape[1]] * n_scenes
    if len(num_frames) != n_scenes:
        raise ValueError(f"num_frames has {len(num_frames)} entries for a batch of {n_scenes} scenes")
    return [
        dataclasses.replace(batch, **{name: leaves[name][s, : num_frames[s]] for name in fields})
        for s in range(n_scenes)
    ]


def stack_scenes(scenes: Sequence[Detections], capacity: int | None = None) -> Detections:
    """Stack per-scene ``Detections`` [T_s, N_s, ...] into one batch [S, T, N, ...] (padding both axes).

    Args:
      scenes: S single-scene ``Detections`` with NumPy (or array-like) leaves.
      capacity: static N (None = rounded max of the scenes' valid counts); a frame with more valid
        rows is an ``InputError``. Valid rows are compacted to the front of each frame, in order, and
        only the leading ``frame_valid`` frames of each scene are kept.

    Returns:
      ``Detections`` with NumPy leaves.
    """
    frames = []
    for d in scenes:
        n_frames = int(np.asarray(d.frame_valid).sum())
        valid = np.asarray(d.valid)
        per_frame = []
        for t in range(n_frames):
            keep = valid[t]
            per_frame.append(
                FrameDets(
                    box=np.asarray(d.box)[t][keep],
                    vel=np.asarray(d.vel)[t][keep],
                    score=np.asarray(d.score)[t][keep],
                    label=np.asarray(d.label)[t][keep],
                )
            )
        frames.append(per_frame)
    return pad_scenes(frames, capacity=capacity)
