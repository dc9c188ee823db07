"""Scenes of unequal length packed end to end into lanes, each scene tracked from a fresh table.

A padded batch runs every scene for the longest scene's T frames: on KITTI val (11 sequences of 78 to
1,059 frames) 66 % of the scanned frames are padding. Packed, the scenes are laid end to end into a few
lanes of ``T_lane = max(length)`` frames (first-fit decreasing): val needs 4 lanes, 4,236 scanned frames
instead of 11,649. A ``reset`` flag on a scene's first lane frame restarts the tracker from an empty
table (new ids from 0, frame count 0), so every scene's outputs are those of the padded run
(tests/test_lanes.py); :func:`unpack` puts them back in the [S, T, ...] layout, padding frames
reporting nothing.

Lanes are laid out time-major, [T_lane, K, ...]: the layout of the lane program's single scan
(:func:`mmot_jax.tracker.track_lanes`), so the compiled program transposes nothing; the host writes
and reads that layout directly with the same fancy indexing.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mmot_jax.types import NO_DET, NO_ID, Detections, TrackOutputs


@dataclasses.dataclass(frozen=True)
class LanePlan:
    """Where each scene runs: lane [S], offset [S] (its first lane frame), length [S] frames;
    ``num_lanes`` K lanes of ``lane_frames`` frames; ``num_frames`` T of the padded layout."""

    lane: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    num_lanes: int
    lane_frames: int
    num_frames: int

    @property
    def saves_frames(self) -> bool:
        """Fewer frames scanned than the padded layout's S x T."""
        return self.num_lanes * self.lane_frames < self.length.size * self.num_frames


def plan(frame_valid: np.ndarray) -> LanePlan | None:
    """First-fit-decreasing packing of the scenes of ``frame_valid`` [S, T] into lanes of the longest
    scene's length; None when a scene's valid frames are not a prefix (nothing to pack by)."""
    frame_valid = np.asarray(frame_valid, bool)
    num_scenes, num_frames = frame_valid.shape
    length = frame_valid.sum(axis=1)
    if num_scenes == 0 or not np.array_equal(frame_valid, np.arange(num_frames) < length[:, None]):
        return None
    lane_frames = max(int(length.max()), 1)
    lane, offset = np.zeros(num_scenes, np.int64), np.zeros(num_scenes, np.int64)
    used: list[int] = []
    for s in np.argsort(-length, kind="stable"):
        k = next((k for k, u in enumerate(used) if u + length[s] <= lane_frames), len(used))
        if k == len(used):
            used.append(0)
        lane[s], offset[s] = k, used[k]
        used[k] += int(length[s])
    return LanePlan(lane, offset, length, len(used), lane_frames, num_frames)


def _lane_index(p: LanePlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(scene, frame, lane frame) of every valid scene frame, flat."""
    scene = np.repeat(np.arange(p.length.size), p.length)
    frame = np.arange(scene.size) - np.repeat(np.cumsum(p.length) - p.length, p.length)
    return scene, frame, p.offset[scene] + frame


def pack(dets: Detections, p: LanePlan) -> tuple[Detections, np.ndarray]:
    """(Detections [T_lane, K, ...] of the lanes, time-major; reset [T_lane, K] bool: a scene starts
    there).

    Lane frames after the last scene are padding (``frame_valid`` False, no valid detection)."""
    scene, frame, lane_frame = _lane_index(p)
    lane = p.lane[scene]

    def lay(x):
        x = np.asarray(x)
        out = np.zeros((p.lane_frames, p.num_lanes, *x.shape[2:]), x.dtype)
        out[lane_frame, lane] = x[scene, frame]
        return out

    reset = np.zeros((p.lane_frames, p.num_lanes), bool)
    reset[p.offset, p.lane] = True
    return Detections(*(lay(getattr(dets, f.name)) for f in dataclasses.fields(Detections))), reset


_PADDING = {"track_id": NO_ID, "det_index": NO_DET}  # every other field: 0 / False


def unpack(out: TrackOutputs, p: LanePlan) -> TrackOutputs:
    """Time-major lane outputs [T_lane, K, ...] -> the padded layout [S, T, ...] (padding frames report
    nothing)."""
    scene, frame, lane_frame = _lane_index(p)
    lane = p.lane[scene]

    def unlay(name, x):
        if x is None:  # an optional field the tracker did not fill
            return None
        x = np.asarray(x)
        res = np.full((p.length.size, p.num_frames, *x.shape[2:]), _PADDING.get(name, 0), x.dtype)
        res[scene, frame] = x[lane_frame, lane]
        return res

    return TrackOutputs(*(unlay(f.name, getattr(out, f.name)) for f in dataclasses.fields(TrackOutputs)))
