"""The births census (mmot_jax.metrics.births) on a hand-built scene with hand-written tracker outputs,
and on the baseline tracker's own outputs of the same scene (which starts a track from every
unmatched detection)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import tracker
from mmot_jax.metrics import births
from mmot_jax.types import Detections, SceneGT, TrackerConfig, TrackerParams, TrackOutputs


def scene():
    """One class, GT objects A (0, 0), B (10, 0), C (20, 0, from t=1), D (50, 53, at t=2).

    t=0: a0 on A, f0 clutter at (50, 50).  t=1: a1 on A, d1 a duplicate of A 1 m aside, c1 on C.
    t=2: e2 a duplicate of A 1.5 m aside, b2 on B, c2 on C, g2 on D.
    """
    xy = {0: [(0, 0), (50, 50)], 1: [(0, 0), (1, 0), (20, 0)], 2: [(0, 1.5), (10, 0), (20, 0), (50, 53)]}
    t, n = 3, 4
    box = np.zeros((1, t, n, 7), np.float32)
    box[..., 4:7] = [1.0, 1.0, 1.5]
    valid = np.zeros((1, t, n), bool)
    for f, rows in xy.items():
        box[0, f, : len(rows), :2] = rows
        valid[0, f, : len(rows)] = True
    score = np.ones((1, t, n), np.float32)
    dets = Detections(box=box, vel=np.zeros((1, t, n, 2), np.float32), score=score,
                      label=np.zeros((1, t, n), np.int32), valid=valid, frame_valid=np.ones((1, t), bool))
    gbox = np.zeros((t, 4, 7))
    gbox[:, :, :2] = [(0, 0), (10, 0), (20, 0), (50, 53)]
    gt = SceneGT(box=gbox, vel=np.zeros((t, 4, 2)), track_id=np.broadcast_to([11, 12, 13, 14], (t, 4)),
                 label=np.zeros((t, 4), np.int32),
                 valid=np.array([[1, 1, 0, 0], [1, 1, 1, 0], [1, 1, 1, 1]], bool))
    return dets, gt


def outputs(track_id, det_index, reported) -> TrackOutputs:
    tid = np.array(track_id)[None]
    s, t, m = tid.shape
    return TrackOutputs(box=np.zeros((s, t, m, 7)), vel=np.zeros((s, t, m, 2)), track_id=tid,
                        score=np.zeros((s, t, m)), label=np.zeros((s, t, m), np.int32),
                        reported=np.array(reported, bool)[None], det_index=np.array(det_index)[None],
                        overflow=np.zeros((s, t), np.int32))


def test_census_of_hand_written_outputs():
    dets, gt = scene()
    # t=0: a0 -> id 0, f0 -> id 1.  t=1: a1 updates id 0, d1 refused, c1 -> id 2.
    # t=2: ids 0 and 1 coast, c2 updates id 2, e2 (duplicate of A) -> id 3, b2 and g2 refused.
    out = outputs(
        track_id=[[0, 1, -1, -1], [0, 1, 2, -1], [0, 1, 2, 3]],
        det_index=[[0, 1, -1, -1], [0, -1, 2, -1], [-1, -1, 2, 0]],
        reported=[[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 1, 1]],
    )
    got = births.birth_census(out, dets, [gt], min_score=0.0)
    # duplicates: d1 (refused), e2 (born, reported); free: a0, c1 (born, reported), b2, g2 (refused);
    # no_gt: f0 (born, never reported)
    assert got["duplicate"] == {"unmatched": 2, "born": 1, "born_reported": 1, "share": 0.5}
    assert got["free"] == {"unmatched": 4, "born": 2, "born_reported": 2, "share": 0.5}
    assert got["no_gt"] == {"unmatched": 1, "born": 1, "born_reported": 0, "share": 1.0}
    assert got["duplicate_share"] == 0.5
    # the score floor removes detections from the census (here: every detection of frame 2)
    low = with_score(dets, frame=2, value=0.05)
    got = births.birth_census(out, low, [gt], min_score=0.1)
    assert got["duplicate"]["unmatched"] == 1 and got["free"]["unmatched"] == 2


def with_score(dets, frame, value):
    score = np.array(dets.score)
    score[:, frame] = value
    return dets.replace(score=score)


def test_census_of_the_baseline_tracker():
    # The baseline starts a track from every unmatched active detection: every share is 1. With
    # T = 0.3 only exact re-detections match (a1, c2), so the duplicates are d1 and e2 (A's track
    # coasts at t=2 and still holds A); D at t=2 is free (the clutter track holds no object).
    dets, gt = scene()
    eye = lambda d, v: jnp.broadcast_to(jnp.eye(d) * v, (1, d, d))
    params = TrackerParams(P0=eye(11, 1.0), Q=eye(11, 0.1), R=eye(9, 0.1), obs_mask=jnp.ones(9),
                           threshold=jnp.float32(0.3), centre_gate=jnp.ones(1), max_age=jnp.int32(3),
                           min_hits=jnp.int32(1), min_score=jnp.float32(0.0))
    out = jax.device_get(tracker.track_batch(params, jax.tree.map(jnp.asarray, dets),
                                             TrackerConfig(capacity=8, num_classes=1)))
    got = births.birth_census(out, dets, [gt], min_score=0.0)
    assert {c: (got[c]["unmatched"], got[c]["born"]) for c in births.CATEGORIES} == {
        "duplicate": (2, 2), "free": (4, 4), "no_gt": (1, 1)}
    empty = births.birth_census(out, dets.replace(valid=np.zeros_like(dets.valid)), [gt], 0.0)
    assert math.isnan(empty["duplicate_share"])
