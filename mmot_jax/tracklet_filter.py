"""Offline tracklet confidence filter: drop every track whose mean score is under a threshold.

AB3DMOT's KITTI results pass through this post-step (``scripts/post_processing/trk_conf_threshold.py``
in its repository, with per-category thresholds): for each track id, the mean of the scores written
with its boxes over the whole sequence; a track under the threshold is deleted from every frame. It
needs the finished sequence, so it runs on the tracker's outputs, never inside the online loop.

Host-side NumPy on :class:`mmot_jax.types.TrackOutputs` (``[S, T, M]`` or ``[T, M]`` leaves).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mmot_jax.types import TrackOutputs


def tracklet_means(track_id: np.ndarray, score: np.ndarray, reported: np.ndarray) -> dict[int, float]:
    """{track id: mean score over its reported frames} of ONE scene ([T, M] arrays)."""
    ids = track_id[reported]
    if ids.size == 0:
        return {}
    uniq, inv = np.unique(ids, return_inverse=True)
    sums = np.bincount(inv, weights=score[reported].astype(np.float64))
    return dict(zip(uniq.tolist(), (sums / np.bincount(inv)).tolist(), strict=True))


def filter_tracklets(outputs: TrackOutputs, min_mean_score: float | None) -> tuple[TrackOutputs, int]:
    """Unreport every track whose mean reported score is < ``min_mean_score`` (None or -inf: keep all).

    Args:
      outputs: tracker outputs, leaves [S, T, M] (a batch of scenes) or [T, M] (one scene).
      min_mean_score: the threshold, in the detector's score units.
    Returns:
      (outputs with ``reported`` cleared on the dropped tracks' frames, number of tracks dropped).
    """
    if min_mean_score is None or min_mean_score == -math.inf:
        return outputs, 0
    reported = np.array(outputs.reported, dtype=bool)  # a copy: the input stays as it was
    track_id, score = np.asarray(outputs.track_id), np.asarray(outputs.score)
    single = reported.ndim == 2
    if single:
        reported, track_id, score = reported[None], track_id[None], score[None]
    dropped = 0
    for s in range(reported.shape[0]):
        means = tracklet_means(track_id[s], score[s], reported[s])
        bad = [tid for tid, mean in means.items() if mean < min_mean_score]
        if bad:
            reported[s] &= ~np.isin(track_id[s], bad)
            dropped += len(bad)
    return dataclasses.replace(outputs, reported=reported[0] if single else reported), dropped
