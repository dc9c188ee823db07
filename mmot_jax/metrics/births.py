"""Which unmatched detections start a track: the births census behind Track Initialization (G4).

Every active detection that no existing track took in its frame is one birth decision. Each is put in
one category by the GT object it is associated to (its closest same-class GT box in its frame, within
``match_radius``; the association of :mod:`mmot_jax.nn.pairs`):

- ``duplicate``: that object is held by a live track, i.e. a track that existed before the frame,
  survived it, and whose last matched (or birth) detection was associated to the same object. A track
  born from it is a duplicate of a tracked object (false positives, and identity switches later).
- ``free``: the object is held by no live track: a birth here starts the object's track.
- ``no_gt``: no GT box of the class within the radius (clutter, ghosts).

Per category: ``unmatched`` decisions, ``born`` (a track started from the detection), ``born_reported``
(a track started and reported in at least one frame of its life: what reaches the metric) and
``share`` = born / unmatched. ``duplicate_share`` is the headline number: the share of unmatched
duplicates that start a track. Computed on the host from the tracker's outputs (``track_id`` and
``det_index``), independent of how the tracker decided.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mmot_jax.types import NO_DET, NO_ID, Detections, SceneGT, TrackOutputs

CATEGORIES = ("duplicate", "free", "no_gt")


def _associate(xy: np.ndarray, label: np.ndarray, gt: SceneGT, t: int, radius: float) -> list:
    """GT identity (or None) of each detection of frame t: its closest same-class GT box within radius."""
    if t >= gt.box.shape[0] or gt.box.shape[1] == 0:
        return [None] * len(xy)
    gxy, gid, glab, gval = gt.box[t, :, :2], gt.track_id[t], gt.label[t], gt.valid[t]
    out = []
    for p, c in zip(xy, label, strict=True):
        d = np.hypot(gxy[:, 0] - p[0], gxy[:, 1] - p[1])
        d = np.where(gval & (glab == c), d, np.inf)
        k = int(np.argmin(d))
        out.append(int(gid[k]) if d[k] < radius else None)
    return out


def birth_census(
    outputs: TrackOutputs,
    dets: Detections,
    gts: Sequence[SceneGT],
    min_score: float,
    match_radius: float = 2.0,
) -> dict:
    """Count the birth decisions of a tracked batch by category (see the module docstring).

    Args:
      outputs: TrackOutputs [S, T, M, ...] of the batch (NumPy or jax arrays).
      dets: the tracked Detections [S, T, N, ...].
      gts: S SceneGT in the same tracking frame as ``dets``.
      min_score: the run's detection-score floor (a detection below it is never active).
      match_radius: metres, the GT association radius.
    Returns:
      {category: {"unmatched", "born", "born_reported", "share"}} for ``CATEGORIES``, and
      "duplicate_share" (= duplicate.share; NaN when there is no unmatched duplicate).
    """
    track_id = np.asarray(outputs.track_id)
    det_index = np.asarray(outputs.det_index)
    reported = np.asarray(outputs.reported)
    box, label = np.asarray(dets.box), np.asarray(dets.label)
    active = np.asarray(dets.valid) & (np.asarray(dets.score) >= min_score)
    frame_valid = np.asarray(dets.frame_valid)
    counts = {c: {"unmatched": 0, "born": 0, "born_reported": 0} for c in CATEGORIES}
    for s, gt in enumerate(gts):
        ever_reported = set(track_id[s][reported[s]].tolist())
        holds: dict[int, int | None] = {}  # live track id -> the GT object it holds
        for t in range(track_id.shape[1]):
            if not frame_valid[s, t]:
                continue
            assoc = _associate(box[s, t, :, :2], label[s, t], gt, t, match_radius)
            now: dict[int, int | None] = {}
            matched, born = set(), {}
            for m in np.flatnonzero(track_id[s, t] != NO_ID):
                i, d = int(track_id[s, t, m]), int(det_index[s, t, m])
                if i in holds:  # an existing track: matched this frame, or coasting
                    if d != NO_DET:
                        matched.add(d)
                    now[i] = assoc[d] if d != NO_DET else holds[i]
                else:  # born this frame from detection d
                    born[d] = i
                    now[i] = assoc[d]
            held = {now[i] for i in now if i in holds} - {None}
            for d in np.flatnonzero(active[s, t]):
                d = int(d)
                if d in matched:
                    continue
                cat = "no_gt" if assoc[d] is None else "duplicate" if assoc[d] in held else "free"
                counts[cat]["unmatched"] += 1
                if d in born:
                    counts[cat]["born"] += 1
                    counts[cat]["born_reported"] += born[d] in ever_reported
            holds = now
    for c in counts.values():
        c["share"] = c["born"] / c["unmatched"] if c["unmatched"] else float("nan")
    return {**counts, "duplicate_share": counts["duplicate"]["share"]}
