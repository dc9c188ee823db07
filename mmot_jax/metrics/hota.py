"""HOTA, CLEAR MOT and Identity metrics as TrackEval computes them, on a sparse similarity.

TrackEval (JonathonLuiten/TrackEval, ``trackeval/metrics/{hota,clear,identity}.py``) loops over
sequences and frames with one dense similarity matrix per frame.  Here every sequence and frame of
one class is one flat problem (``MatchInputs``): GT and tracker detections with globally unique ids
(sequences never share an id or a frame key) and the same-frame pairs of positive similarity.  The
per-frame Hungarian problems are solved together (``mmot_jax.metrics.assignment``), the
accumulations are bincounts, and the sums over sequences that TrackEval forms when it combines
sequences are taken directly (the same numbers, up to the order of floating-point additions).

Definitions kept from TrackEval:

* HOTA at each alpha in 0.05, 0.10, ..., 0.95: per frame, a Hungarian maximising
  ``global_alignment_score[gt_id, tracker_id] * similarity`` (the alignment score is the Jaccard index
  of the two ids' soft co-occurrence counts, each frame's similarity normalised by its row and column
  sums); a match counts at alpha if similarity >= alpha - eps.  DetA = TP / (TP + FN + FP), AssA the
  TP-weighted mean of each matched id pair's TPA / (TPA + FNA + FPA), HOTA = sqrt(DetA * AssA).
* CLEAR: pairs with similarity >= threshold - eps; per frame, a Hungarian that first keeps the
  pairs matched at the previous frame with both GT and tracker detections (bonus 1000), then
  maximises similarity.  An ID switch is a GT matched to another tracker id than at its last match
  (any number of frames before); a fragmentation starts where a GT is matched but was not at the
  previous such frame.  MT / PT / ML: matched ratio > 0.8 / >= 0.2 / below.
* Identity: pairs with similarity >= threshold (no eps); IDTP is the maximum-weight one-to-one
  assignment of GT ids to tracker ids, weighted by their number of such co-occurrences.

Every metric is a fraction in [0, 1] (TrackEval's convention); ``summary`` gives the percentages.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mmot_jax.errors import InputError
from mmot_jax.metrics.assignment import components, max_weight_matching, single_edges, solve_small

ALPHAS = np.arange(0.05, 0.99, 0.05)  # TrackEval's array_labels: 19 values 0.05 ... 0.95
EPS = np.finfo(float).eps  # TrackEval compares with this slack
CLEAR_THRESHOLD = 0.5  # TrackEval's default CLEAR / Identity similarity threshold
CONTINUITY_BONUS = 1000.0  # CLEAR's weight for keeping the previous frame's match
MOSTLY_TRACKED, MOSTLY_LOST = 0.8, 0.2  # matched-ratio bounds of MT (>) and PT (>=)
NO_ID = -1


@dataclasses.dataclass(frozen=True)
class MatchInputs:
    """One class's preprocessed detections over one or more sequences.

    gt_frame: [G] int frame key (distinct for frames of distinct sequences); gt_id: [G] int in
    0..num_gt_ids-1, unique within a frame.  trk_frame: [K], trk_id: [K] the same for tracker
    detections.  pair_gt, pair_trk: [P] indices into the G and K detections of the same frame, each
    pair once; pair_sim: [P] similarity in (0, 1] (pairs of similarity 0 are left out).
    num_frames: frames of all sequences (CLEAR's CLR_Frames).
    """

    gt_frame: np.ndarray
    gt_id: np.ndarray
    trk_frame: np.ndarray
    trk_id: np.ndarray
    pair_gt: np.ndarray
    pair_trk: np.ndarray
    pair_sim: np.ndarray
    num_gt_ids: int
    num_trk_ids: int
    seq_bounds: np.ndarray

    @property
    def num_gt(self) -> int:
        return int(self.gt_id.size)

    @property
    def num_trk(self) -> int:
        return int(self.trk_id.size)


def _id_pairs(data: MatchInputs, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gt id, tracker id) combination of each pair: unique combos' ids [U], [U] and inverse [len(pairs)]."""
    key = data.gt_id[data.pair_gt[pairs]] * max(data.num_trk_ids, 1) + data.trk_id[data.pair_trk[pairs]]
    uniq, inverse = np.unique(key, return_inverse=True)
    return uniq // max(data.num_trk_ids, 1), uniq % max(data.num_trk_ids, 1), inverse


def hota(data: MatchInputs) -> dict[str, np.ndarray | float]:
    """TrackEval's HOTA family.

    Args:
      data: the preprocessed detections (``MatchInputs``).
    Returns:
      {"HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA", "OWTA": [19] fractions,
      "HOTA_TP", "HOTA_FN", "HOTA_FP": [19] counts (float, as TrackEval), "HOTA(0)", "LocA(0)",
      "HOTALocA(0)": float}, one value per alpha in ``ALPHAS``.
    """
    num_a = ALPHAS.size
    sim = data.pair_sim
    pg, pt = data.pair_gt, data.pair_trk
    gt_count = np.bincount(data.gt_id, minlength=data.num_gt_ids).astype(float)
    trk_count = np.bincount(data.trk_id, minlength=data.num_trk_ids).astype(float)
    # Soft co-occurrence of id pairs: each frame's similarity over its row sum + column sum - itself.
    row_sum = np.bincount(pg, weights=sim, minlength=data.num_gt)
    col_sum = np.bincount(pt, weights=sim, minlength=data.num_trk)
    denom = row_sum[pg] + col_sum[pt] - sim
    sim_iou = np.where(denom > EPS, sim / np.where(denom > EPS, denom, 1.0), 0.0)
    combo_gt, combo_trk, combo = _id_pairs(data, np.arange(sim.size))
    potential = np.bincount(combo, weights=sim_iou, minlength=combo_gt.size)
    alignment = potential / (gt_count[combo_gt] + trk_count[combo_trk] - potential)
    score = alignment[combo] * sim
    edges = np.flatnonzero(score > 0)
    matched = edges[max_weight_matching(pg[edges], pt[edges], score[edges], data.num_gt, data.num_trk)]
    # Matches at every alpha: [19, M].
    m_sim = sim[matched]
    at_alpha = m_sim[None, :] >= ALPHAS[:, None] - EPS
    tp = at_alpha.sum(axis=1).astype(float)
    loc_sum = (at_alpha * m_sim[None, :]).sum(axis=1)
    num_u = combo_gt.size
    flat = (np.arange(num_a)[:, None] * num_u + combo[matched][None, :])[at_alpha]
    matches = np.bincount(flat, minlength=num_a * num_u).reshape(num_a, num_u)
    g, t = gt_count[combo_gt][None, :], trk_count[combo_trk][None, :]
    safe_tp = np.maximum(1.0, tp)
    res: dict[str, np.ndarray | float] = {
        "HOTA_TP": tp,
        "HOTA_FN": data.num_gt - tp,
        "HOTA_FP": data.num_trk - tp,
        "AssA": (matches * matches / np.maximum(1.0, g + t - matches)).sum(axis=1) / safe_tp,
        "AssRe": (matches * matches / np.maximum(1.0, g)).sum(axis=1) / safe_tp,
        "AssPr": (matches * matches / np.maximum(1.0, t)).sum(axis=1) / safe_tp,
        "LocA": np.maximum(1e-10, loc_sum) / np.maximum(1e-10, tp),
    }
    return _hota_final(res)


def _hota_final(res: dict) -> dict:
    tp, fn, fp = res["HOTA_TP"], res["HOTA_FN"], res["HOTA_FP"]
    res["DetRe"] = tp / np.maximum(1.0, tp + fn)
    res["DetPr"] = tp / np.maximum(1.0, tp + fp)
    res["DetA"] = tp / np.maximum(1.0, tp + fn + fp)
    res["HOTA"] = np.sqrt(res["DetA"] * res["AssA"])
    res["OWTA"] = np.sqrt(res["DetRe"] * res["AssA"])
    res["HOTA(0)"] = float(res["HOTA"][0])
    res["LocA(0)"] = float(res["LocA"][0])
    res["HOTALocA(0)"] = res["HOTA(0)"] * res["LocA(0)"]
    return res


def _check_threshold(threshold: float) -> float:
    if not 0.0 < threshold <= 1.0:
        raise InputError(f"similarity threshold {threshold}: expected a value in (0, 1]")
    return float(threshold)


def _active_frames(data: MatchInputs) -> np.ndarray:
    """Sorted keys of the frames with both GT and tracker detections (CLEAR's "timesteps")."""
    return np.intersect1d(data.gt_frame, data.trk_frame)


def clear_matches(data: MatchInputs, threshold: float = CLEAR_THRESHOLD) -> np.ndarray:
    """CLEAR's matched pairs: indices into the pairs of ``data`` (sorted).

    Single-edge components are matched directly; the others, in frame order, each with the bonus of
    its GT detections' matches at the previous frame with both GT and tracker detections.
    """
    threshold = _check_threshold(threshold)
    edges = np.flatnonzero(data.pair_sim >= threshold - EPS)
    pg, pt, sim = data.pair_gt[edges], data.pair_trk[edges], data.pair_sim[edges]
    if edges.size == 0:
        return edges
    # Previous GT detection of the same id, at the previous frame with both kinds of detection.
    active = _active_frames(data)
    gt_rank = np.searchsorted(active, data.gt_frame)  # rank among the active frames
    in_active = np.isin(data.gt_frame, active)
    order = np.lexsort((gt_rank, data.gt_id))
    order = order[in_active[order]]
    prev_gt = np.full(data.num_gt, NO_ID)
    ids, ranks = data.gt_id[order], gt_rank[order]
    follows = (ids[1:] == ids[:-1]) & (ranks[1:] == ranks[:-1] + 1)
    prev_gt[order[1:][follows]] = order[:-1][follows]

    matched = np.zeros(edges.size, bool)
    matched_trk_id = np.full(data.num_gt, NO_ID)  # tracker id matched to each GT detection
    single = single_edges(pg, pt, data.num_gt, data.num_trk)
    matched[single] = True
    matched_trk_id[pg[single]] = data.trk_id[pt[single]]
    rest = np.flatnonzero(~single)
    if rest.size:
        comps = components(pg[rest], pt[rest], data.num_gt, data.num_trk)
        first_edge = rest[comps.order[comps.start[:-1]]]
        by_frame = np.argsort(data.gt_frame[pg[first_edge]], kind="stable")
        # Sequential (a frame's bonus depends on the previous frame's matches) and tiny problems:
        # a loop over Python lists, per edge in component order.
        e_sorted = rest[comps.order]
        edge, gt = e_sorted.tolist(), pg[e_sorted].tolist()
        prev, tid = prev_gt[pg[e_sorted]].tolist(), data.trk_id[pt[e_sorted]].tolist()
        weight = sim[e_sorted].tolist()
        local_row, local_col = comps.local_row.tolist(), comps.local_col.tolist()
        start, num_rows, num_cols = comps.start.tolist(), comps.num_rows.tolist(), comps.num_cols.tolist()
        trk_of = matched_trk_id.tolist()
        picked = []
        for c in by_frame.tolist():
            lo, hi = start[c], start[c + 1]
            w = [weight[k] + CONTINUITY_BONUS * (prev[k] != NO_ID and trk_of[prev[k]] == tid[k])
                 for k in range(lo, hi)]
            for k in solve_small(local_row[lo:hi], local_col[lo:hi], w, num_rows[c], num_cols[c]):
                picked.append(edge[lo + k])
                trk_of[gt[lo + k]] = tid[lo + k]
        matched[picked] = True
    return edges[matched]


def clear(data: MatchInputs, threshold: float = CLEAR_THRESHOLD) -> dict[str, float]:
    """TrackEval's CLEAR MOT metrics.

    Args:
      data: the preprocessed detections.
      threshold: similarity a match needs (TrackEval's THRESHOLD, 0.5).
    Returns:
      {"MOTA", "MOTP", "MODA", "CLR_Re", "CLR_Pr", "MTR", "PTR", "MLR", "sMOTA", "CLR_F1",
      "FP_per_frame", "MOTAL", "MOTP_sum": float; "CLR_TP", "CLR_FN", "CLR_FP", "IDSW", "MT", "PT",
      "ML", "Frag", "CLR_Frames": int}.
    """
    pairs = clear_matches(data, threshold)
    gt_det, trk_det = data.pair_gt[pairs], data.pair_trk[pairs]
    gt_id, trk_id = data.gt_id[gt_det], data.trk_id[trk_det]
    rank = np.searchsorted(_active_frames(data), data.gt_frame[gt_det])
    order = np.lexsort((rank, gt_id))
    gt_id, trk_id, rank = gt_id[order], trk_id[order], rank[order]
    same_gt = gt_id[1:] == gt_id[:-1]
    idsw = int(np.sum(same_gt & (trk_id[1:] != trk_id[:-1])))
    starts = np.ones(gt_id.size, bool)
    starts[1:] = ~(same_gt & (rank[1:] == rank[:-1] + 1))
    fragments = np.bincount(gt_id[starts], minlength=data.num_gt_ids)
    gt_count = np.bincount(data.gt_id, minlength=data.num_gt_ids)
    ratio = np.bincount(gt_id, minlength=data.num_gt_ids)[gt_count > 0] / gt_count[gt_count > 0]
    mt = int(np.sum(ratio > MOSTLY_TRACKED))
    pt = int(np.sum(ratio >= MOSTLY_LOST)) - mt
    tp = int(pairs.size)
    res = {
        "CLR_TP": tp,
        "CLR_FN": data.num_gt - tp,
        "CLR_FP": data.num_trk - tp,
        "IDSW": idsw,
        "MT": mt,
        "PT": pt,
        "ML": data.num_gt_ids - mt - pt,
        "Frag": int(np.sum(np.maximum(fragments - 1, 0))),
        "CLR_Frames": _clear_frames(data),
        "MOTP_sum": float(np.sum(data.pair_sim[pairs])),
    }
    return _clear_final(res)


def _clear_frames(data: MatchInputs) -> int:
    """Frames of the sequences with both GT and tracker detections (TrackEval counts no others)."""
    num_seqs = data.seq_bounds.size - 1

    def seqs_of(frame: np.ndarray) -> np.ndarray:
        return np.bincount(np.searchsorted(data.seq_bounds, frame, side="right") - 1, minlength=num_seqs)

    has_gt, has_trk = seqs_of(data.gt_frame), seqs_of(data.trk_frame)
    return int(np.sum(np.diff(data.seq_bounds)[(has_gt > 0) & (has_trk > 0)]))


def _clear_final(res: dict) -> dict:
    tp, fn, fp, idsw = res["CLR_TP"], res["CLR_FN"], res["CLR_FP"], res["IDSW"]
    num_ids = max(1.0, res["MT"] + res["ML"] + res["PT"])
    gt_total = max(1.0, tp + fn)
    res["MTR"] = res["MT"] / num_ids
    res["MLR"] = res["ML"] / num_ids
    res["PTR"] = res["PT"] / num_ids
    res["CLR_Re"] = tp / gt_total
    res["CLR_Pr"] = tp / max(1.0, tp + fp)
    res["MODA"] = (tp - fp) / gt_total
    res["MOTA"] = (tp - fp - idsw) / gt_total
    res["MOTP"] = res["MOTP_sum"] / max(1.0, tp)
    res["sMOTA"] = (res["MOTP_sum"] - fp - idsw) / gt_total
    res["CLR_F1"] = tp / max(1.0, tp + 0.5 * fn + 0.5 * fp)
    res["FP_per_frame"] = fp / max(1.0, res["CLR_Frames"])
    safe_log_idsw = float(np.log10(idsw)) if idsw > 0 else float(idsw)
    res["MOTAL"] = (tp - fp - safe_log_idsw) / gt_total
    return res


def identity(data: MatchInputs, threshold: float = CLEAR_THRESHOLD) -> dict[str, float]:
    """TrackEval's Identity metrics (IDF1, IDR, IDP).

    Args:
      data: the preprocessed detections.
      threshold: similarity a co-occurrence needs (TrackEval's THRESHOLD, 0.5; no eps slack).
    Returns:
      {"IDF1", "IDR", "IDP": float; "IDTP", "IDFN", "IDFP": int}.
    """
    threshold = _check_threshold(threshold)
    pairs = np.flatnonzero(data.pair_sim >= threshold)
    combo_gt, combo_trk, combo = _id_pairs(data, pairs)
    overlap = np.bincount(combo, minlength=combo_gt.size).astype(float)
    matched = max_weight_matching(combo_gt, combo_trk, overlap, data.num_gt_ids, data.num_trk_ids)
    idtp = int(round(overlap[matched].sum()))
    res = {"IDTP": idtp, "IDFN": data.num_gt - idtp, "IDFP": data.num_trk - idtp}
    return _identity_final(res)


def _identity_final(res: dict) -> dict:
    idtp, idfn, idfp = res["IDTP"], res["IDFN"], res["IDFP"]
    res["IDR"] = idtp / max(1.0, idtp + idfn)
    res["IDP"] = idtp / max(1.0, idtp + idfp)
    res["IDF1"] = idtp / max(1.0, idtp + 0.5 * idfp + 0.5 * idfn)
    return res


SUMMARY_KEYS = ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA",
                "MOTA", "MOTP", "IDSW", "IDF1")


def evaluate(data: MatchInputs, threshold: float = CLEAR_THRESHOLD) -> dict[str, dict]:
    """All three metric families: {"HOTA": hota(data), "CLEAR": clear(...), "Identity": identity(...)}."""
    return {"HOTA": hota(data), "CLEAR": clear(data, threshold), "Identity": identity(data, threshold)}


def summary(metrics: dict[str, dict]) -> dict[str, float | int]:
    """The leaderboard figures of ``evaluate``'s output, percent (HOTA family averaged over alpha)."""
    h, c, i = metrics["HOTA"], metrics["CLEAR"], metrics["Identity"]
    out: dict[str, float | int] = {k: 100.0 * float(np.mean(h[k])) for k in SUMMARY_KEYS[:8]}
    out.update(MOTA=100.0 * c["MOTA"], MOTP=100.0 * c["MOTP"], IDSW=int(c["IDSW"]), IDF1=100.0 * i["IDF1"])
    return out
