"""HOTA / CLEAR / Identity (mmot_jax.metrics.hota) on hand-computed cases, and the sparse matching.

The TrackEval cross-checks (real KITTI outputs, randomised cases) are in test_metrics_kitti_hota.py.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.optimize

from mmot_jax.metrics import assignment, hota

NUM_ALPHAS = 19


def make(frames: list[tuple[list[int], list[int], list[list[float]]]], seq_lengths: list[int] | None = None):
    """MatchInputs from per-frame (GT ids, tracker ids, similarity rows); one sequence by default."""
    gt_frame, gt_id, trk_frame, trk_id, pg, pt, ps = [], [], [], [], [], [], []
    for f, (gids, tids, sim) in enumerate(frames):
        base_g, base_t = len(gt_id), len(trk_id)
        gt_frame += [f] * len(gids)
        gt_id += gids
        trk_frame += [f] * len(tids)
        trk_id += tids
        for i, row in enumerate(sim):
            for j, value in enumerate(row):
                if value > 0:
                    pg.append(base_g + i)
                    pt.append(base_t + j)
                    ps.append(value)
    lengths = seq_lengths or [len(frames)]
    ints = lambda x: np.asarray(x, np.int64)  # noqa: E731
    dense = lambda x: np.unique(ints(x), return_inverse=True)[1].reshape(-1)  # noqa: E731  ids 0..n-1
    return hota.MatchInputs(
        gt_frame=ints(gt_frame), gt_id=dense(gt_id), trk_frame=ints(trk_frame), trk_id=dense(trk_id),
        pair_gt=ints(pg), pair_trk=ints(pt), pair_sim=np.asarray(ps, float),
        num_gt_ids=len(set(gt_id)), num_trk_ids=len(set(trk_id)),
        seq_bounds=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )


def test_alphas_are_trackevals():
    np.testing.assert_allclose(hota.ALPHAS, np.linspace(0.05, 0.95, NUM_ALPHAS), atol=1e-12)


def test_perfect_tracking():
    data = make([([0, 1], [5, 7], [[1.0, 0.0], [0.0, 1.0]])] * 4)
    res = hota.evaluate(data)
    for key in ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA"):
        np.testing.assert_allclose(res["HOTA"][key], 1.0)
    assert res["CLEAR"]["MOTA"] == 1.0 and res["CLEAR"]["IDSW"] == 0 and res["CLEAR"]["MT"] == 2
    assert res["Identity"]["IDF1"] == 1.0
    assert hota.summary(res)["HOTA"] == pytest.approx(100.0)


def test_one_id_switch():
    # GT 0 over four frames, tracker id 0 for two then id 1 for two, perfect boxes.
    data = make([([0], [0], [[1.0]])] * 2 + [([0], [1], [[1.0]])] * 2)
    res = hota.evaluate(data)
    # TPA = 2 per id pair, FNA = 4 - 2, FPA = 0: A(c) = 0.5 for all four TPs.
    np.testing.assert_allclose(res["HOTA"]["DetA"], 1.0)
    np.testing.assert_allclose(res["HOTA"]["AssA"], 0.5)
    np.testing.assert_allclose(res["HOTA"]["AssRe"], 0.5)
    np.testing.assert_allclose(res["HOTA"]["AssPr"], 1.0)
    np.testing.assert_allclose(res["HOTA"]["HOTA"], math.sqrt(0.5))
    assert res["CLEAR"]["IDSW"] == 1 and res["CLEAR"]["Frag"] == 0
    assert res["CLEAR"]["MOTA"] == pytest.approx(0.75)
    # IDF1: the best id pairing keeps 2 of the 4 boxes: IDTP 2, IDFN 2, IDFP 2.
    assert (res["Identity"]["IDTP"], res["Identity"]["IDFN"], res["Identity"]["IDFP"]) == (2, 2, 2)
    assert res["Identity"]["IDF1"] == pytest.approx(0.5)


def test_similarity_decides_the_alphas():
    data = make([([0], [0], [[0.5]])])
    res = hota.hota(data)
    # alpha 0.05 ... 0.50 (10 values) count the match, 0.55 ... 0.95 do not.
    expected_det = np.r_[np.ones(10), np.zeros(9)]
    np.testing.assert_allclose(res["DetA"], expected_det)
    np.testing.assert_allclose(res["HOTA"], expected_det)
    np.testing.assert_allclose(res["LocA"], np.r_[np.full(10, 0.5), np.ones(9)])  # 1e-10 / 1e-10 = 1
    assert np.mean(res["HOTA"]) == pytest.approx(10 / 19)
    clear = hota.clear(data)
    assert clear["CLR_TP"] == 1 and clear["MOTP"] == pytest.approx(0.5)


def test_detection_counts_and_localisation():
    # Frame 0: GT 0 matched at IoU 0.8, GT 1 missed, one false tracker box. Frame 1: GT 0 at 0.6.
    data = make([([0, 1], [3, 4], [[0.8, 0.0], [0.0, 0.0]]), ([0], [3], [[0.6]])])
    res = hota.hota(data)
    alpha = hota.ALPHAS
    tp = (alpha <= 0.8 + 1e-12).astype(float) + (alpha <= 0.6 + 1e-12)
    np.testing.assert_allclose(res["HOTA_TP"], tp)
    np.testing.assert_allclose(res["HOTA_FN"], 3 - tp)
    np.testing.assert_allclose(res["HOTA_FP"], 3 - tp)
    np.testing.assert_allclose(res["DetA"], tp / (tp + 2 * (3 - tp)))
    loc = np.where(tp == 2, 0.7, np.where(tp == 1, 0.8, 1.0))
    np.testing.assert_allclose(res["LocA"], loc)
    clear = hota.clear(data)
    assert (clear["CLR_TP"], clear["CLR_FN"], clear["CLR_FP"]) == (2, 1, 1)
    assert clear["MOTA"] == pytest.approx((2 - 1) / 3)
    assert clear["MOTP"] == pytest.approx(0.7)
    # GT 1: one box, never matched -> ML; GT 0: 2/2 -> MT.
    assert (clear["MT"], clear["PT"], clear["ML"]) == (1, 0, 1)


def test_global_alignment_picks_the_consistent_id():
    # Frames 0-2: GT 0 overlaps tracker 0 (0.9). Frame 3: tracker 1 overlaps better (0.92) than
    # tracker 0 (0.9), but tracker 0's alignment with GT 0 (3.49 / 4.51) beats tracker 1's
    # (0.51 / 4.49): HOTA's Hungarian keeps tracker 0, AssA stays 1 and tracker 1 is one FP.
    frames = [([0], [0], [[0.9]])] * 3 + [([0], [0, 1], [[0.9, 0.92]])]
    res = hota.hota(make(frames))
    low = hota.ALPHAS <= 0.9 + 1e-12
    np.testing.assert_allclose(res["HOTA_TP"][low], 4)
    np.testing.assert_allclose(res["AssA"][low], 1.0)
    np.testing.assert_allclose(res["DetA"][low], 4 / 5)


def test_clear_keeps_the_previous_match():
    # Frame 1: GT 0 overlaps tracker 0 (0.6) and tracker 1 (0.8); the continuity bonus keeps 0.
    data = make([([0], [0], [[0.9]]), ([0], [0, 1], [[0.6, 0.8]])])
    res = hota.clear(data)
    assert res["IDSW"] == 0 and res["CLR_TP"] == 2 and res["CLR_FP"] == 1
    assert res["MOTP_sum"] == pytest.approx(0.9 + 0.6)


def test_fragmentation_counts_frames_with_both_kinds_only():
    # GT 0 in frames 0-4, matched in 0, 1, 3, 4. Frame 2: no tracker box at all, so TrackEval's
    # "previous timestep" skips it and no fragment starts; with an unrelated tracker box in frame 2
    # the track breaks there.
    hit = ([0], [0], [[1.0]])
    without = make([hit, hit, ([0], [], [[]]), hit, hit])
    assert hota.clear(without)["Frag"] == 0
    with_other = make([hit, hit, ([0], [9], [[0.0]]), hit, hit])
    res = hota.clear(with_other)
    assert res["Frag"] == 1 and res["IDSW"] == 0 and res["CLR_FN"] == 1 and res["CLR_FP"] == 1


def test_id_switch_counts_the_last_match_any_frames_back():
    hit = lambda tid: ([0], [tid], [[1.0]])  # noqa: E731
    data = make([hit(0), ([0], [], [[]]), ([0], [5], [[0.0]]), hit(1), hit(1), hit(0)])
    res = hota.clear(data)
    assert res["IDSW"] == 2 and res["Frag"] == 1


def test_mostly_tracked_bounds():
    # Each GT id has 5 boxes; matched 5 (MT), 4 (0.8 is not > 0.8: PT), 1 (0.2: PT), 0 (ML).
    frames = []
    for f in range(5):
        tids, sim = [], [[0.0] * 4 for _ in range(4)]
        for g, hits in enumerate((5, 4, 1, 0)):
            if f < hits:
                sim[g][len(tids)] = 1.0
                tids.append(10 + g)
        sim = [row[: len(tids)] for row in sim]
        frames.append(([0, 1, 2, 3], tids, sim))
    res = hota.clear(make(frames))
    assert (res["MT"], res["PT"], res["ML"]) == (1, 2, 1)


@pytest.mark.parametrize("case", ["empty", "gt_only", "tracker_only"])
def test_empty_sides(case):
    gt = [0, 1] if case in ("gt_only",) else []
    trk = [4] if case == "tracker_only" else []
    data = make([(gt, trk, [[0.0] * len(trk) for _ in gt])] * 3)
    res = hota.evaluate(data)
    h, c, i = res["HOTA"], res["CLEAR"], res["Identity"]
    np.testing.assert_allclose(h["HOTA"], 0.0)
    np.testing.assert_allclose(h["LocA"], 1.0)
    np.testing.assert_allclose(h["HOTA_FN"], len(gt) * 3)
    np.testing.assert_allclose(h["HOTA_FP"], len(trk) * 3)
    assert c["CLR_FN"] == 3 * len(gt) and c["CLR_FP"] == 3 * len(trk) and c["MOTA"] == -3.0 * len(trk)
    assert c["ML"] == len(gt) and c["CLR_Frames"] == 0  # TrackEval counts frames only with both sides
    assert i["IDFN"] == 3 * len(gt) and i["IDFP"] == 3 * len(trk) and i["IDF1"] == 0.0


def test_clr_frames_counts_sequences_with_both_sides():
    hit = ([0], [0], [[1.0]])
    data = make([hit, hit, ([1], [], [[]]), ([2], [], [[]]), ([], [3], [])], seq_lengths=[2, 1, 2])
    # Sequence 2 has GT (frame 3) and tracker boxes (frame 4), never in one frame: it counts.
    assert hota.clear(data)["CLR_Frames"] == 2 + 2


def test_identity_threshold_has_no_slack():
    at = make([([0], [0], [[0.5]])])
    below = make([([0], [0], [[float(np.nextafter(0.5, 0.0))]])])
    assert hota.identity(at)["IDTP"] == 1 and hota.identity(below)["IDTP"] == 0
    assert hota.clear(below)["CLR_TP"] == 1  # CLEAR allows eps below the threshold ...
    assert hota.clear(make([([0], [0], [[0.5 - 1e-9]])]))["CLR_TP"] == 0  # ... not more


def test_bad_threshold():
    from mmot_jax.errors import InputError

    with pytest.raises(InputError, match="threshold"):
        hota.clear(make([]), threshold=0.0)


# --- the sparse matching -------------------------------------------------------------------------


def _random_graph(rng, num_rows, num_cols, density):
    mask = rng.random((num_rows, num_cols)) < density
    row, col = np.nonzero(mask)
    return row, col, rng.random(row.size) + 0.01


@pytest.mark.parametrize("shape", [(0, 0), (1, 1), (1, 5), (5, 1), (3, 3), (6, 9), (40, 30), (120, 150)])
@pytest.mark.parametrize("density", [0.05, 0.3, 1.0])
def test_matching_equals_dense_hungarian(shape, density):
    rng = np.random.default_rng(hash((shape, density)) % 2**32)
    row, col, weight = _random_graph(rng, *shape, density)
    matched = assignment.max_weight_matching(row, col, weight, *shape)
    # one-to-one
    assert np.unique(row[matched]).size == matched.sum() == np.unique(col[matched]).size
    dense = np.zeros(shape)
    dense[row, col] = weight
    if min(shape) == 0:
        assert matched.sum() == 0
        return
    r, c = scipy.optimize.linear_sum_assignment(dense, maximize=True)
    keep = dense[r, c] > 0
    assert weight[matched].sum() == pytest.approx(dense[r, c].sum(), rel=1e-12)
    ours = set(zip(row[matched].tolist(), col[matched].tolist(), strict=True))
    assert ours == set(zip(r[keep].tolist(), c[keep].tolist(), strict=True))  # unique optimum


def test_matching_of_many_small_frames_equals_per_frame_hungarian():
    # Block-diagonal graph: 300 frames of up to 6 x 6 boxes, every shape path (single, star,
    # brute force, Hungarian) exercised at once.
    rng = np.random.default_rng(0)
    rows, cols, weights, expected = [], [], [], set()
    base_r = base_c = 0
    for _ in range(300):
        nr, nc = rng.integers(1, 7, size=2)
        r, c, w = _random_graph(rng, nr, nc, rng.choice([0.2, 0.5, 1.0]))
        dense = np.zeros((nr, nc))
        dense[r, c] = w
        mr, mc = scipy.optimize.linear_sum_assignment(dense, maximize=True)
        keep = dense[mr, mc] > 0
        expected |= set(zip((mr[keep] + base_r).tolist(), (mc[keep] + base_c).tolist(), strict=True))
        rows.append(r + base_r)
        cols.append(c + base_c)
        weights.append(w)
        base_r += nr
        base_c += nc
    row, col, weight = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    matched = assignment.max_weight_matching(row, col, weight, base_r, base_c)
    assert set(zip(row[matched].tolist(), col[matched].tolist(), strict=True)) == expected


def test_injections():
    cand = assignment._injections(2, 3)
    assert {tuple(x) for x in cand} == set(itertools.permutations(range(3), 2))
