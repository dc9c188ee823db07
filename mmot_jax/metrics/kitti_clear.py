"""Vectorised core of the AB3DMOT / KITTI 3D-MOT evaluation: matching and CLEAR MOT bookkeeping.

Input is flat per-box arrays for one class over all sequences (``KittiEvalInputs``); frames are
identified by a global frame key (sequence offset + frame).  The protocol (AB3DMOT
``scripts/KITTI/evaluate.py``, itself the KITTI tracking devkit adapted to 3D IoU):

* per frame, Hungarian matching of GT and tracker boxes on cost 1 - IoU3D, pairs with
  1 - IoU > 1 - threshold disallowed.  The optimum (most allowed pairs, then least cost) splits over
  the connected components of the allowed-pair graph, so single-pair components are matched
  directly and only the contested components go through ``scipy.optimize.linear_sum_assignment``;
* GT boxes that are truncated, heavily occluded or of the neighbour class are ignored: neither TP
  nor FN (their matches still count in TP and MOTP, as in the devkit);
* unmatched tracker boxes of the neighbour class, 2D height <= 25 px, or more than half inside a
  DontCare region are ignored unless that box was matched in any earlier pass (the devkit keeps a
  ``valid`` flag on the box objects across the score-threshold passes; reproduced here);
* ID switches and fragmentations are counted on the GT trajectories with the devkit's rules;
* scores: each track's score is the mean of its boxes' scores; recall-sampled score thresholds come
  from the sorted scores of the matched boxes of a first pass with every track (41 sample points,
  the first dropped), sMOTA/MOTA/MOTP averaged over 40; MOTA, MOTP, IDS, FRAG, FP, FN reported at
  the threshold with the best MOTA;
* the devkit writes each track's mean score back into its boxes and re-averages at every pass, so
  the score of the track that defines a threshold drifts by rounding and that track may be dropped
  at its own threshold.  This changes the official numbers (e.g. Car val IoU 0.25: FN 801 instead of
  751) and is reproduced exactly (``_PassState``).

Letters: G GT boxes, K tracker boxes, E allowed pairs, J GT trajectories.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

# The devkit's recall sampling: 41 points from 0 to 1, the first (recall 0) dropped.
NUM_SAMPLE_POINTS = 41
# Cost of a disallowed pair in the devkit's assignment (any value >> the number of boxes works).
DISALLOWED_COST = 1e9
# The first pass keeps every track: the devkit's default score threshold.
ALL_TRACKS_THRESHOLD = -10000.0
# Mostly-tracked / mostly-lost tracking ratios of the devkit.
MOSTLY_TRACKED_RATIO = 0.8
MOSTLY_LOST_RATIO = 0.2
NO_MATCH = -1


@dataclasses.dataclass(frozen=True)
class KittiEvalInputs:
    """Flat per-box arrays of one class (all sequences), ready for the metric passes.

    GT side (G rows, sorted by trajectory then frame):
      gt_traj: [G] int trajectory index in [0, J) (unique per sequence and GT track id).
      gt_ignored: [G] bool ignored GT (truncated, occluded, neighbour class).
    Tracker side (K rows):
      trk_track: [K] int global track index in [0, T) (unique per sequence and track id).
      trk_ignorable: [K] bool ignored when unmatched (neighbour class, small, inside DontCare).
    Tracks (T):
      track_mean: [T] float mean score, summed in frame order as the devkit does.
      track_count: [T] int boxes of the track (all rows, also frames past the evaluated slots).
    Allowed pairs (E, IoU >= threshold, same frame):
      pair_gt: [E] int GT row; pair_trk: [E] int tracker row; pair_iou: [E] float 3D IoU.
    """

    gt_traj: np.ndarray
    gt_ignored: np.ndarray
    trk_track: np.ndarray
    trk_ignorable: np.ndarray
    track_mean: np.ndarray
    track_count: np.ndarray
    pair_gt: np.ndarray
    pair_trk: np.ndarray
    pair_iou: np.ndarray


@dataclasses.dataclass
class _Components:
    """Connected components of the allowed-pair graph: singles matched directly, the rest solved."""

    single_pairs: np.ndarray  # [E1] pair indices of one-pair components
    contested: list[np.ndarray]  # pair indices of each component with >= 2 pairs
    cache: dict = dataclasses.field(default_factory=dict)


def _components(inputs: KittiEvalInputs) -> _Components:
    """Split the allowed pairs into connected components (a GT or tracker box per node)."""
    num_gt = inputs.gt_traj.shape[0]
    num_trk = inputs.trk_track.shape[0]
    num_pairs = inputs.pair_gt.shape[0]
    if num_pairs == 0:
        return _Components(np.zeros(0, np.int64), [])
    nodes = num_gt + num_trk
    graph = coo_matrix(
        (np.ones(num_pairs), (inputs.pair_gt, num_gt + inputs.pair_trk)), shape=(nodes, nodes)
    )
    _, label = connected_components(graph, directed=False)
    comp = label[inputs.pair_gt]  # [E]
    order = np.argsort(comp, kind="stable")
    sizes = np.bincount(comp)
    single = sizes[comp] == 1
    contested_sorted = order[~single[order]]
    bounds = np.flatnonzero(np.diff(comp[contested_sorted])) + 1
    groups = np.split(contested_sorted, bounds) if contested_sorted.size else []
    return _Components(np.flatnonzero(single), groups)


def _solve_contested(pairs: np.ndarray, inputs: KittiEvalInputs) -> np.ndarray:
    """Hungarian matching of one contested component -> the matched pair indices."""
    gt_ids, gt_local = np.unique(inputs.pair_gt[pairs], return_inverse=True)
    trk_ids, trk_local = np.unique(inputs.pair_trk[pairs], return_inverse=True)
    cost = np.full((gt_ids.size, trk_ids.size), DISALLOWED_COST)
    cost[gt_local, trk_local] = 1.0 - inputs.pair_iou[pairs]
    rows, cols = linear_sum_assignment(cost)
    chosen = cost[rows, cols] < DISALLOWED_COST
    lookup = {(g, t): p for g, t, p in zip(gt_local, trk_local, pairs, strict=True)}
    return np.asarray([lookup[(r, c)] for r, c in zip(rows[chosen], cols[chosen], strict=True)], np.int64)


def _match(comps: _Components, inputs: KittiEvalInputs, alive_pair: np.ndarray) -> np.ndarray:
    """Matched pair indices for the tracks alive in this pass (alive_pair: [E] bool)."""
    matched = [comps.single_pairs[alive_pair[comps.single_pairs]]]
    for index, pairs in enumerate(comps.contested):
        live = pairs[alive_pair[pairs]]
        if live.size == 0:
            continue
        key = (index, live.tobytes())
        if key not in comps.cache:
            comps.cache[key] = _solve_contested(live, inputs)
        matched.append(comps.cache[key])
    return np.concatenate(matched) if matched else np.zeros(0, np.int64)


def _trajectory_counts(inputs: KittiEvalInputs, gt_match_track: np.ndarray) -> dict[str, int]:
    """ID switches, fragmentations and MT/ML over the GT trajectories (devkit rules, vectorised).

    Args:
      gt_match_track: [G] global track index matched to each GT row, NO_MATCH otherwise; rows are
        sorted by trajectory then frame.
    """
    num = gt_match_track.shape[0]
    if num == 0:
        return {"IDS": 0, "FRAG": 0, "MT": 0, "ML": 0, "num_trajectories": 0}
    g = gt_match_track
    ign = inputs.gt_ignored
    traj = inputs.gt_traj
    first = np.ones(num, bool)
    first[1:] = traj[1:] != traj[:-1]
    last = np.ones(num, bool)
    last[:-1] = traj[1:] != traj[:-1]
    index = np.arange(num)
    # The devkit's running "last_id": set to g at the first row of a trajectory, reset to -1 at an
    # ignored row, set to g at a tracked row, unchanged at an untracked row.
    setter = first | ign | (g != NO_MATCH)
    value = np.where(first, g, np.where(ign, NO_MATCH, g))
    latest = np.maximum.accumulate(np.where(setter, index, -1))
    last_after = value[latest]
    last_before = np.full(num, NO_MATCH)
    last_before[1:] = last_after[:-1]
    g_prev = np.full(num, NO_MATCH)
    g_prev[1:] = g[:-1]
    g_next = np.full(num, NO_MATCH)
    g_next[:-1] = g[1:]
    inner = ~first & ~ign  # rows the devkit's per-trajectory loop examines
    ids = inner & (last_before != g) & (last_before != NO_MATCH) & (g != NO_MATCH) & (g_prev != NO_MATCH)
    frag_inner = (
        inner & ~last & (g_prev != g) & (last_before != NO_MATCH) & (g != NO_MATCH) & (g_next != NO_MATCH)
    )
    # The devkit checks the last row after its loop, with last_id already updated to that row.
    frag_last = last & ~first & ~ign & (g_prev != g) & (last_after != NO_MATCH) & (g != NO_MATCH)
    num_traj = int(traj.max()) + 1
    all_ignored = np.bincount(traj, weights=~ign, minlength=num_traj) == 0
    lengths = np.bincount(traj, minlength=num_traj)
    counted = np.where(first, g >= 0, inner & (g != NO_MATCH))
    tracked = np.bincount(traj, weights=counted, minlength=num_traj)
    never = np.bincount(traj, weights=g != NO_MATCH, minlength=num_traj) == 0
    considered = lengths - np.bincount(traj, weights=ign, minlength=num_traj)
    ratio = tracked / np.maximum(considered, 1)
    live = ~all_ignored
    mostly_tracked = live & ~never & (ratio > MOSTLY_TRACKED_RATIO)
    mostly_lost = live & (never | (ratio < MOSTLY_LOST_RATIO))
    return {
        "IDS": int(ids.sum()),
        "FRAG": int(frag_inner.sum() + frag_last.sum()),
        "MT": int(mostly_tracked.sum()),
        "ML": int(mostly_lost.sum()),
        "num_trajectories": int(live.sum()),
    }


@dataclasses.dataclass
class _PassState:
    """What persists across the devkit's passes on its (mutable) box objects.

    The devkit re-averages every track's box scores at the start of each pass and writes the mean
    back into the boxes: after the first pass that is the mean of n copies of the previous mean, so
    rounding drifts a score by a few ulps per pass.  Since the thresholds are themselves track
    scores, that drift decides whether the track whose score *is* the threshold survives; it is
    reproduced exactly for the tracks within ``_DRIFT_SENSITIVE_REL`` of the threshold (the others
    cannot flip: the drift over all passes is below 1e-10 relative).

    valid: [K] bool, boxes matched in any pass so far (never ignored afterwards).
    passes: re-averagings applied so far (0 in the first pass).
    drifted: track -> (passes applied, score) memo of the exactly re-averaged tracks.
    """

    valid: np.ndarray
    passes: int = -1
    drifted: dict = dataclasses.field(default_factory=dict)


# Tracks whose first-pass score is this close (relative) to a threshold get the exact drift.
_DRIFT_SENSITIVE_REL = 1e-6


def _reaverage(score: float, count: int) -> float:
    """fl(score + score + ... (count times, left to right)) / count: the devkit's Python mean."""
    total = 0.0
    for _ in range(count):
        total += score
    return total / float(count)


def _track_scores(inputs: KittiEvalInputs, state: _PassState, threshold: float) -> np.ndarray:
    """[T] the track scores the devkit compares with ``threshold`` in the current pass."""
    score = inputs.track_mean.copy()
    if state.passes == 0:
        return score
    near = np.abs(score - threshold) <= _DRIFT_SENSITIVE_REL * max(1.0, abs(threshold))
    for track in np.flatnonzero(near).tolist():
        done, value = state.drifted.get(track, (0, float(inputs.track_mean[track])))
        for _ in range(state.passes - done):
            value = _reaverage(value, int(inputs.track_count[track]))
        state.drifted[track] = (state.passes, value)
        score[track] = value
    return score


def _one_pass(
    inputs: KittiEvalInputs, comps: _Components, state: _PassState, threshold: float
) -> dict[str, float]:
    """Counts of one pass with the tracks whose mean score is >= ``threshold``."""
    state.passes += 1
    trk_score = _track_scores(inputs, state, threshold)[inputs.trk_track]
    alive_trk = trk_score >= threshold
    matched = _match(comps, inputs, alive_trk[inputs.pair_trk])
    num_gt_rows = inputs.gt_traj.shape[0]
    gt_match_track = np.full(num_gt_rows, NO_MATCH, np.int64)
    gt_match_track[inputs.pair_gt[matched]] = inputs.trk_track[inputs.pair_trk[matched]]
    trk_matched = np.zeros(inputs.trk_track.shape[0], bool)
    trk_matched[inputs.pair_trk[matched]] = True
    state.valid |= trk_matched
    tp = int(matched.size)  # includes matches of ignored GT, as the devkit's TP
    gt_unmatched = gt_match_track == NO_MATCH
    fn = int(np.sum(gt_unmatched & ~inputs.gt_ignored))
    n_gt = int(np.sum(~inputs.gt_ignored))
    ignored_trk = alive_trk & ~trk_matched & inputs.trk_ignorable & ~state.valid
    fp = int(np.sum(alive_trk & ~trk_matched) - np.sum(ignored_trk))
    counts = _trajectory_counts(inputs, gt_match_track)
    total_iou = float(np.sum(1.0 - (1.0 - inputs.pair_iou[matched])))
    return {
        "TP": tp,
        "FP": fp,
        "FN": fn,
        "nGT": n_gt,
        "total_iou": total_iou,
        "matched_scores": trk_score[inputs.pair_trk[matched]],
        **counts,
    }


def _clear_scores(counts: dict, recall: float) -> dict[str, float]:
    """MOTA, sMOTA, MOTP (fractions) of one pass; recall = the sampled recall of its threshold."""
    n_gt = counts["nGT"]
    errors = counts["FN"] + counts["FP"] + counts["IDS"]
    if n_gt == 0:
        mota = smota = -np.inf
    else:
        mota = 1.0 - errors / n_gt
        smota = min(1.0, max(0.0, 1.0 - (errors - (1.0 - recall) * n_gt) / (recall * n_gt)))
    motp = counts["total_iou"] / counts["TP"] if counts["TP"] else 0.0
    return {"MOTA": mota, "sMOTA": smota, "MOTP": motp}


def recall_thresholds(scores: np.ndarray, num_gt: int) -> tuple[list[float], list[float]]:
    """Score thresholds at the sampled recall points (the devkit's ``getThresholds``).

    Walks the matched scores from high to low and takes a threshold whenever the recall of the
    next box would be farther from the current sample point than the recall of this box.

    Args:
      scores: [P] mean track scores of the boxes matched in the all-tracks pass.
      num_gt: TP + FN of that pass.
    Returns:
      (thresholds, recalls), the first (recall 0) point dropped.
    """
    ordered = np.sort(np.asarray(scores, np.float64))[::-1]
    step = 1.0 / (NUM_SAMPLE_POINTS - 1.0)
    thresholds, recalls = [], []
    current = 0.0
    last = len(ordered) - 1
    for i, score in enumerate(ordered.tolist()):
        left = (i + 1) / float(num_gt)
        right = (i + 2) / float(num_gt) if i < last else left
        if (right - current) < (current - left) and i < last:
            continue
        thresholds.append(score)
        recalls.append(current)
        current += step  # accumulated as the devkit does, rounding included
    return thresholds[1:], recalls[1:]


def evaluate_class(inputs: KittiEvalInputs) -> dict[str, float]:
    """All metrics of one class at one IoU threshold (percentages in [0, 100], counts as ints).

    Returns:
      dict with sAMOTA, AMOTA, AMOTP, MOTA, MOTP, IDS, FRAG, FP, FN, TP, MT, ML (percent of the
      non-ignored GT trajectories), nGT, recall, precision, best_threshold, num_thresholds.
    """
    comps = _components(inputs)
    state = _PassState(valid=np.zeros(inputs.trk_track.shape[0], bool))
    first = _one_pass(inputs, comps, state, ALL_TRACKS_THRESHOLD)
    thresholds, recalls = recall_thresholds(first["matched_scores"], first["TP"] + first["FN"])
    sum_smota = sum_mota = sum_motp = 0.0
    best_mota, best_threshold = 0.0, ALL_TRACKS_THRESHOLD
    for threshold, recall in zip(thresholds, recalls, strict=True):
        scores = _clear_scores(_one_pass(inputs, comps, state, threshold), recall)
        sum_smota += scores["sMOTA"]
        sum_mota += scores["MOTA"]
        sum_motp += scores["MOTP"]
        if scores["MOTA"] > best_mota:
            best_mota, best_threshold = scores["MOTA"], threshold
    final = _one_pass(inputs, comps, state, best_threshold)
    best = _clear_scores(final, 1.0)
    denominator = NUM_SAMPLE_POINTS - 1
    percent = 100.0
    tp, fp, fn = final["TP"], final["FP"], final["FN"]
    num_traj = max(final["num_trajectories"], 1)
    return {
        "sAMOTA": percent * sum_smota / denominator,
        "AMOTA": percent * sum_mota / denominator,
        "AMOTP": percent * sum_motp / denominator,
        "MOTA": percent * best["MOTA"],
        "MOTP": percent * best["MOTP"],
        "IDS": final["IDS"],
        "FRAG": final["FRAG"],
        "FP": fp,
        "FN": fn,
        "TP": tp,
        "MT": percent * final["MT"] / num_traj,
        "ML": percent * final["ML"] / num_traj,
        "nGT": final["nGT"],
        "recall": percent * tp / (tp + fn) if tp + fn else 0.0,
        "precision": percent * tp / (tp + fp) if tp + fp else 0.0,
        "best_threshold": float(best_threshold),
        "num_thresholds": len(thresholds),
    }
