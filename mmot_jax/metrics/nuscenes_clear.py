"""CLEAR-MOT event accumulation of motmetrics 1.4.0 (as used by nuscenes-devkit), vectorised.

The devkit runs ``MOTAccumulator.update`` frame by frame, once per class and score threshold. Here all
classes, all scenes and all K thresholds of a class advance together, one frame position at a time,
with array operations. The per-frame semantics are motmetrics':

1. carry forward: a GT object keeps the prediction track it was last matched to if that track is in
   the frame and the pair is within ``dist_th`` (rows visited in frame-list order; a prediction taken
   by an earlier row is not available to a later one);
2. the remaining pairs within ``dist_th`` are assigned by ``scipy.optimize.linear_sum_assignment`` on
   motmetrics' cost matrix (invalid pairs replaced by its large constant). A pair that is isolated
   (its row and column have no other remaining valid pair) is matched by every optimal assignment, so
   it needs no solver call; the solver runs only on (class, scene) frames with a non-trivial
   component, on exactly the devkit's matrix, so tie-breaking is scipy's own;
3. a match is a SWITCH when the object was matched before to another track, else a MATCH; unmatched
   objects are MISSes and unmatched present predictions FPs.

Frames with neither GT nor a present prediction of a class are skipped (no frame id), like the devkit.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment

from mmot_jax.metrics.nuscenes_prep import BoxArrays

NO_MATCH = -1  # prev_track of an object never matched


@dataclasses.dataclass
class ClearEvents:
    """Accumulated events per threshold k and class c.

    Attributes:
      matches, switches, false_positives, misses, frames: [K, C] int64 counts.
      dist_sum: [K, C] float64 sum of match/switch distances.
      gt_tracked: [K, n_gt] bool, GT box matched (MATCH or SWITCH).
      gt_frame_id: [K, n_gt] int64 motmetrics frame id of the GT box's frame (per class and scene).
      pred_match: [K, n_pred] bool, prediction box in a MATCH event (not SWITCH).
    """

    matches: np.ndarray
    switches: np.ndarray
    false_positives: np.ndarray
    misses: np.ndarray
    frames: np.ndarray
    dist_sum: np.ndarray
    gt_tracked: np.ndarray
    gt_frame_id: np.ndarray
    pred_match: np.ndarray


def class_tracks(boxes: BoxArrays) -> tuple[np.ndarray, int]:
    """Per-class track index: one (scene, tracking_id, class) key per id, as a class evaluation sees it.

    Returns:
      ([n] int64, number of keys).
    """
    if len(boxes.track) == 0:
        return np.zeros(0, dtype=np.int64), 0
    key = boxes.track * (int(boxes.cls.max()) + 1) + boxes.cls
    uniq, inverse = np.unique(key, return_inverse=True)
    return inverse.astype(np.int64), len(uniq)


def pair_distances(
    gt: BoxArrays, pred: BoxArrays, num_classes: int, dist_th: float
) -> tuple[np.ndarray, ...]:
    """All same-class, same-frame (GT, prediction) pairs closer than ``dist_th``.

    The distance follows sklearn's ``euclidean_distances`` (float64 expansion
    ``sqrt(max(|g|^2 - 2 g.p + |p|^2, 0))``), which the devkit uses, so threshold decisions agree to
    the last bit as far as possible.

    Returns:
      (gt_index [E], pred_index [E], dist [E]) sorted by frame.
    """
    num_frames = int(max(gt.frame.max(initial=-1), pred.frame.max(initial=-1))) + 1
    def group(b: BoxArrays) -> np.ndarray:
        return (b.scene * num_frames + b.frame) * num_classes + b.cls

    g_key, p_key = group(gt), group(pred)
    p_order = np.argsort(p_key, kind="stable")
    p_sorted = p_key[p_order]
    start = np.searchsorted(p_sorted, g_key, side="left")
    count = np.searchsorted(p_sorted, g_key, side="right") - start
    gi = np.repeat(np.arange(len(g_key)), count)
    offset = np.arange(len(gi)) - np.repeat(np.cumsum(count) - count, count)
    pi = p_order[np.repeat(start, count) + offset]
    g, p = gt.xy[gi], pred.xy[pi]
    gg = g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1]
    pp = p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1]
    d2 = -2.0 * (g[:, 0] * p[:, 0] + g[:, 1] * p[:, 1]) + gg + pp
    dist = np.sqrt(np.maximum(d2, 0.0))
    valid = dist < dist_th
    gi, pi, dist = gi[valid], pi[valid], dist[valid]
    by_frame = np.argsort(gt.frame[gi], kind="stable")
    return gi[by_frame], pi[by_frame], dist[by_frame]


def expensive_edges(costs: np.ndarray) -> np.ndarray:
    """motmetrics' ``add_expensive_edges``: NaN -> a constant no optimal assignment prefers.

    Args:
      costs: [R, Q] with NaN for forbidden pairs.

    Returns:
      [R, Q] finite costs.
    """
    valid = np.isfinite(costs)
    if valid.all():
        return costs.copy()
    if not valid.any():
        return np.zeros_like(costs)
    r = min(costs.shape)
    c = np.abs(costs[valid]).max() + 1
    return np.where(valid, costs, 2 * r * c + 1)


def _solve_group(
    dist: np.ndarray, rows: np.ndarray, cols: np.ndarray, n_rows: int, n_cols: int
) -> np.ndarray:
    """Hungarian step of one (class, scene, frame): which of the given pairs are assigned.

    Args:
      dist: [e] distances of the remaining valid pairs.
      rows, cols: [e] their row / column positions in the devkit's matrix.
      n_rows, n_cols: matrix shape (all GT of the class in the frame, all present predictions).

    Returns:
      [e] bool.
    """
    costs = np.full((n_rows, n_cols), np.nan)
    costs[rows, cols] = dist
    r, c = linear_sum_assignment(expensive_edges(costs))
    chosen = np.zeros((n_rows, n_cols), dtype=bool)
    keep = np.isfinite(costs[r, c])
    chosen[r[keep], c[keep]] = True
    return chosen[rows, cols]


def accumulate(
    gt: BoxArrays, pred: BoxArrays, thresholds: np.ndarray, dist_th: float
) -> ClearEvents:
    """motmetrics events of every class at every score threshold.

    Args:
      gt: GT boxes after the devkit's pre-processing.
      pred: prediction boxes after pre-processing (scores = track means).
      thresholds: [C, K] a prediction of class c is present at k if score >= thresholds[c, k]
        (-inf: all, +inf: none).
      dist_th: match distance threshold (pairs with d >= dist_th never match).

    Returns:
      ClearEvents.
    """
    num_classes, k_count = thresholds.shape
    n_gt, n_pred = len(gt.cls), len(pred.cls)
    num_scenes = int(max(gt.scene.max(initial=-1), pred.scene.max(initial=-1))) + 1
    num_frames = int(max(gt.frame.max(initial=-1), pred.frame.max(initial=-1))) + 1
    gt_obj, n_obj = class_tracks(gt)
    pred_trk, _ = class_tracks(pred)
    eg_all, ep_all, ed_all = pair_distances(gt, pred, num_classes, dist_th)
    edge_frame = gt.frame[eg_all]

    shape = (k_count, num_classes)
    ev = ClearEvents(
        matches=np.zeros(shape, np.int64), switches=np.zeros(shape, np.int64),
        false_positives=np.zeros(shape, np.int64), misses=np.zeros(shape, np.int64),
        frames=np.zeros(shape, np.int64), dist_sum=np.zeros(shape),
        gt_tracked=np.zeros((k_count, n_gt), bool), gt_frame_id=np.zeros((k_count, n_gt), np.int64),
        pred_match=np.zeros((k_count, n_pred), bool),
    )
    prev_track = np.full((k_count, n_obj), NO_MATCH, dtype=np.int64)
    frame_counter = np.zeros((k_count, num_scenes * num_classes), dtype=np.int64)
    gt_by_frame = np.argsort(gt.frame, kind="stable")
    pred_by_frame = np.argsort(pred.frame, kind="stable")
    gt_bounds = np.searchsorted(gt.frame[gt_by_frame], np.arange(num_frames + 1))
    pred_bounds = np.searchsorted(pred.frame[pred_by_frame], np.arange(num_frames + 1))
    edge_bounds = np.searchsorted(edge_frame, np.arange(num_frames + 1))
    local_g = np.zeros(n_gt, dtype=np.int64)
    local_p = np.zeros(n_pred, dtype=np.int64)

    for f in range(num_frames):
        gi = gt_by_frame[gt_bounds[f]:gt_bounds[f + 1]]
        pi = pred_by_frame[pred_bounds[f]:pred_bounds[f + 1]]
        esl = slice(edge_bounds[f], edge_bounds[f + 1])
        n_g, n_p = len(gi), len(pi)
        local_g[gi] = np.arange(n_g)
        local_p[pi] = np.arange(n_p)
        eg, ep, ed = local_g[eg_all[esl]], local_p[ep_all[esl]], ed_all[esl]
        n_e = len(eg)
        g_sc = gt.scene[gi] * num_classes + gt.cls[gi]
        p_sc = pred.scene[pi] * num_classes + pred.cls[pi]
        g_cls, p_cls = gt.cls[gi], pred.cls[pi]
        present = pred.score[pi][None, :] >= thresholds[p_cls].T  # [K, n_p]

        # 1. Carry forward last frame's pairs; the first row (frame-list order) wins a shared track.
        e_obj = gt_obj[gi][eg]
        e_trk = pred_trk[pi][ep]
        e_rank = gt.rank[gi][eg]
        e_prev = prev_track[:, e_obj]  # [K, E]
        carry = present[:, ep] & (e_prev == e_trk[None, :])
        min_rank = np.full((k_count, n_p), np.iinfo(np.int64).max)
        ck, ce = np.nonzero(carry)
        np.minimum.at(min_rank, (ck, ep[ce]), e_rank[ce])
        carry &= e_rank[None, :] == min_rank[:, ep]
        row_taken = np.zeros((k_count, n_g), bool)
        col_taken = np.zeros((k_count, n_p), bool)
        ck, ce = np.nonzero(carry)
        row_taken[ck, eg[ce]] = True
        col_taken[ck, ep[ce]] = True

        # 2. Hungarian on the rest: isolated pairs directly, other components through scipy.
        rest = present[:, ep] & ~row_taken[:, eg] & ~col_taken[:, ep]
        rk, re = np.nonzero(rest)
        deg_row = np.bincount(rk * n_g + eg[re], minlength=k_count * n_g).reshape(k_count, n_g)
        deg_col = np.bincount(rk * n_p + ep[re], minlength=k_count * n_p).reshape(k_count, n_p)
        assigned = rest & (deg_row[:, eg] == 1) & (deg_col[:, ep] == 1)
        hard = rest & ~assigned
        if hard.any():
            _solve_hard(hard, rest, assigned, eg, ep, ed, g_sc, p_sc, gt.rank[gi], pred.rank[pi], present)

        # 3. Events.
        matched = carry | assigned
        switch = assigned & (e_prev != NO_MATCH) & (e_prev != e_trk[None, :])
        match = matched & ~switch
        mk, me = np.nonzero(assigned)
        prev_track[mk, e_obj[me]] = e_trk[me]
        row_matched = np.zeros((k_count, n_g), bool)
        col_matched = np.zeros((k_count, n_p), bool)
        mk, me = np.nonzero(matched)
        row_matched[mk, eg[me]] = True
        col_matched[mk, ep[me]] = True
        e_cls = g_cls[eg] if n_e else np.zeros(0, np.int64)
        ev.matches += _per_class(match, e_cls, num_classes)
        ev.switches += _per_class(switch, e_cls, num_classes)
        ev.dist_sum += _per_class(matched * ed[None, :], e_cls, num_classes)
        ev.misses += _per_class(~row_matched, g_cls, num_classes)
        ev.false_positives += _per_class(present & ~col_matched, p_cls, num_classes)
        ev.gt_tracked[:, gi] = row_matched
        ev.pred_match[:, pi] = _any_match(match, ep, n_p)

        # A (class, scene) frame is counted when it has GT or a present prediction.
        active = np.zeros((k_count, num_scenes * num_classes), bool)
        active[:, g_sc] = True
        pk, pp = np.nonzero(present)
        active[pk, p_sc[pp]] = True
        ev.gt_frame_id[:, gi] = frame_counter[:, g_sc]
        frame_counter += active
        ev.frames += active.reshape(k_count, num_scenes, num_classes).sum(axis=1)
    return ev


def _per_class(values: np.ndarray, cls: np.ndarray, num_classes: int) -> np.ndarray:
    """[K, n] values summed per class of each column -> [K, C]."""
    onehot = np.zeros((len(cls), num_classes))
    onehot[np.arange(len(cls)), cls] = 1.0
    out = values.astype(np.float64) @ onehot
    return out if values.dtype == np.float64 else np.rint(out).astype(np.int64)


def _any_match(match: np.ndarray, ep: np.ndarray, n_p: int) -> np.ndarray:
    """[K, n_p] bool: the prediction is in a MATCH (not SWITCH) pair."""
    out = np.zeros((match.shape[0], n_p), bool)
    mk, me = np.nonzero(match)
    out[mk, ep[me]] = True
    return out


def _solve_hard(
    hard: np.ndarray, rest: np.ndarray, assigned: np.ndarray, eg: np.ndarray, ep: np.ndarray,
    ed: np.ndarray, g_sc: np.ndarray, p_sc: np.ndarray, g_rank: np.ndarray, p_rank: np.ndarray,
    present: np.ndarray,
) -> None:
    """Run scipy on every (k, class-scene) frame with a non-trivial component; updates ``assigned``.

    Args:
      hard: [K, E] remaining pairs in components with more than one pair.
      rest: [K, E] all remaining valid pairs.
      assigned: [K, E] isolated pairs (set in place to the solver's answer for the solved groups).
      eg, ep, ed: [E] local row, column and distance of each pair.
      g_sc, p_sc: [n_g], [n_p] class-scene key of GT rows / prediction columns.
      g_rank, p_rank: frame-list positions (devkit row / column order).
      present: [K, n_p] predictions above the threshold.
    """
    e_sc = g_sc[eg]
    hk, he = np.nonzero(hard)
    for k, sc in sorted(set(zip(hk.tolist(), e_sc[he].tolist(), strict=False))):
        rows = np.nonzero(g_sc == sc)[0]
        rows = rows[np.argsort(g_rank[rows], kind="stable")]
        cols = np.nonzero((p_sc == sc) & present[k])[0]
        cols = cols[np.argsort(p_rank[cols], kind="stable")]
        row_pos = np.empty(len(g_sc), np.int64)
        row_pos[rows] = np.arange(len(rows))
        col_pos = np.empty(len(p_sc), np.int64)
        col_pos[cols] = np.arange(len(cols))
        edges = np.nonzero(rest[k] & (e_sc == sc))[0]
        assigned[k, edges] = _solve_group(
            ed[edges], row_pos[eg[edges]], col_pos[ep[edges]], len(rows), len(cols)
        )


def object_metrics(gt: BoxArrays, ev: ClearEvents, num_classes: int, sample_period: float,
                   tracked_ratio: float, lost_ratio: float) -> dict[str, np.ndarray]:
    """Per-object metrics of the devkit (MT, ML, FRAG, TID, LGD), per threshold and class.

    Args:
      gt: GT boxes.
      ev: accumulated events.
      num_classes: C.
      sample_period: seconds per frame id (the devkit's 0.5).
      tracked_ratio, lost_ratio: motmetrics' mostly-tracked (>=) and mostly-lost (<) ratios.

    Returns:
      dict of [K, C] float64: mt, ml, frag, tid, lgd (NaN for TID/LGD without tracked objects).
    """
    k_count = ev.gt_tracked.shape[0]
    obj, n_obj = class_tracks(gt)
    shape = (k_count, num_classes)
    if n_obj == 0:
        nan = np.full(shape, np.nan)
        zero = np.zeros(shape)
        return {"mt": zero, "ml": zero.copy(), "frag": zero.copy(), "tid": nan, "lgd": nan.copy()}
    order = np.lexsort((gt.frame, obj))
    o = obj[order]
    tracked = ev.gt_tracked[:, order]
    fid = ev.gt_frame_id[:, order]
    n = len(o)
    new_obj = np.ones(n, bool)
    new_obj[1:] = o[1:] != o[:-1]
    starts = np.flatnonzero(new_obj)
    ends = np.r_[starts[1:], n] - 1
    seg = np.cumsum(new_obj) - 1
    obj_cls = gt.cls[order][starts]
    counts = np.diff(np.r_[starts, n])
    onehot = np.zeros((len(starts), num_classes))
    onehot[np.arange(len(starts)), obj_cls] = 1.0

    n_tracked = np.add.reduceat(tracked.astype(np.int64), starts, axis=1)  # [K, O]
    ratio = n_tracked / counts[None, :]
    mt = (ratio >= tracked_ratio) @ onehot
    ml = (ratio < lost_ratio) @ onehot

    # FRAG: tracked -> missed transitions strictly before the object's last tracked event.
    pos = np.arange(n)
    last_tracked_pos = np.maximum.reduceat(np.where(tracked, pos[None, :], -1), starts, axis=1)
    miss = ~tracked
    prev_miss = np.ones_like(miss)
    prev_miss[:, 1:] = miss[:, :-1]
    frag_ev = miss & ~prev_miss & ~new_obj[None, :] & (pos[None, :] < last_tracked_pos[:, seg])
    frag = np.add.reduceat(frag_ev.astype(np.int64), starts, axis=1) @ onehot

    # TID and LGD count motmetrics frame ids (frames with boxes of the class).
    big = np.iinfo(np.int64).max
    is_tracked_obj = n_tracked > 0
    first_fid = fid[:, starts]
    last_fid = fid[:, ends]
    first_tracked = np.minimum.reduceat(np.where(tracked, fid, big), starts, axis=1)
    last_tracked = np.maximum.reduceat(np.where(tracked, fid, -1), starts, axis=1)
    tid_obj = np.where(is_tracked_obj, first_tracked - first_fid, 0) * sample_period
    gap = np.maximum(first_tracked - first_fid, last_fid - last_tracked)
    tk, ti = np.nonzero(tracked)
    inner = (tk[1:] == tk[:-1]) & (seg[ti[1:]] == seg[ti[:-1]])
    inner_gap = fid[tk[1:], ti[1:]] - fid[tk[:-1], ti[:-1]] - 1
    np.maximum.at(gap, (tk[1:][inner], seg[ti[1:]][inner]), inner_gap[inner])
    lgd_obj = np.where(is_tracked_obj, gap, 0) * sample_period
    n_tracked_objs = is_tracked_obj @ onehot
    with np.errstate(invalid="ignore", divide="ignore"):
        tid = np.where(n_tracked_objs > 0, (tid_obj @ onehot) / n_tracked_objs, np.nan)
        lgd = np.where(n_tracked_objs > 0, (lgd_obj @ onehot) / n_tracked_objs, np.nan)
    return {"mt": mt, "ml": ml, "frag": frag, "tid": tid, "lgd": lgd}
