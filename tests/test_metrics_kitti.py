"""KITTI 3D-MOT metrics (AB3DMOT protocol): the published reference table, hand cases, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mmot_jax.errors import InputError
from mmot_jax.metrics import kitti
from mmot_jax.metrics.kitti_clear import KittiEvalInputs, evaluate_class, recall_thresholds

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "kitti_ab3dmot_results"

# Published scores of the reference output by AB3DMOT's own evaluator
# (../shared/reference/kitti_ab3dmot_results/README.md): an independent reference.
_COLUMNS = ("sAMOTA", "AMOTA", "AMOTP", "MOTA", "MOTP", "IDS", "FRAG", "FP", "FN")
_TABLE = {
    "0.25": (93.16, 45.41, 77.36, 86.05, 78.45, 0, 14, 368, 801),
    "0.5": (90.29, 42.73, 75.59, 83.90, 78.97, 0, 50, 478, 871),
    "0.7": (69.69, 27.25, 66.99, 57.36, 82.40, 0, 158, 965, 2608),
}
OFFICIAL = {thr: dict(zip(_COLUMNS, row, strict=True)) for thr, row in _TABLE.items()}
OFFICIAL_NGT = 8379  # non-ignored GT boxes at IoU 0.25 (same README)
PERCENT_TOL = 0.01
COUNTS = ("IDS", "FRAG", "FP", "FN")


@pytest.fixture(scope="module")
def reference_metrics(kitti_dir):
    results = REFERENCE / "Car_val"
    if not results.is_dir():
        pytest.skip(f"reference results not found at {results}")
    return kitti.evaluate(results, kitti_dir, "val", "Car")


@pytest.mark.parametrize("thr", sorted(OFFICIAL))
def test_reference_vector_matches_official_table(reference_metrics, thr):
    ours, official = reference_metrics[thr], OFFICIAL[thr]
    for name, value in official.items():
        if name in COUNTS:
            assert ours[name] == value, (thr, name, ours[name], value)
        else:
            assert abs(ours[name] - value) <= PERCENT_TOL, (thr, name, ours[name], value)
    assert ours["nGT"] == OFFICIAL_NGT
    assert ours["missing_sequences"] == []


def test_in_memory_tracks_equal_files(kitti_dir):
    seqs = ["0012", "0014"]
    from_files = kitti.evaluate(REFERENCE / "Car_val", kitti_dir, seqs, "Car")
    tracks, missing = kitti.load_results(REFERENCE / "Car_val", seqs, "Car")
    assert missing == []
    in_memory = kitti.evaluate(tracks, kitti_dir, seqs, "Car")
    assert in_memory == from_files


# ---------------------------------------------------------------------------------------------
# Hand-built cases on a tiny KITTI folder (labels + seqmap written to tmp_path).

CAR = dict(h=1.5, w=1.6, l=4.0, x=0.0, y=1.5, z=20.0, ry=0.0)
BOX2D = (100.0, 100.0, 200.0, 200.0)  # 100 px tall: not "small"
SCORE = 1.0  # sums of 1.0 are exact: no re-averaging drift in the hand cases


def _label_line(frame, tid, typ="Car", trunc=0, occl=0, box2d=BOX2D, **box):
    b = {**CAR, **box}
    return (
        f"{frame} {tid} {typ} {trunc} {occl} 0 {box2d[0]} {box2d[1]} {box2d[2]} {box2d[3]} "
        f"{b['h']} {b['w']} {b['l']} {b['x']} {b['y']} {b['z']} {b['ry']}"
    )


def _result_line(frame, tid, score=SCORE, box2d=BOX2D, **box):
    return _label_line(frame, tid, box2d=box2d, **box) + f" {score}"


def _dontcare_line(frame, box2d):
    x1, y1, x2, y2 = box2d
    return f"{frame} -1 DontCare -1 -1 -10 {x1} {y1} {x2} {y2} -1000 -1000 -1000 -10 -1 -1 -1"


def _kitti_folder(tmp_path: Path, labels: list[str], frames: int) -> Path:
    root = tmp_path / "kitti"
    (root / "labels").mkdir(parents=True)
    (root / "splits").mkdir()
    (root / "labels" / "0000.txt").write_text("\n".join(labels) + "\n")
    (root / "splits" / "evaluate_tracking.seqmap.val").write_text(f"0000 empty 000000 {frames:06d}\n")
    (root / "splits" / "val.txt").write_text("0000\n")
    return root


def _results(tmp_path: Path, lines: list[str]) -> Path:
    res = tmp_path / "res"
    res.mkdir(exist_ok=True)
    (res / "0000.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    return res


def test_id_switch_and_fragmentation_hand_case(tmp_path):
    # One GT car over 4 frames; the tracker follows it with id 1, then id 2 from frame 2.
    root = _kitti_folder(tmp_path, [_label_line(f, 7) for f in range(4)], 4)
    res = _results(tmp_path, [_result_line(f, 1 if f < 2 else 2) for f in range(4)])
    m = kitti.evaluate(res, root, ["0000"], "Car", iou_thresholds=(0.5,))["0.5"]
    assert (m["IDS"], m["FRAG"], m["FP"], m["FN"], m["TP"]) == (1, 1, 0, 0, 4)
    # MOTA = 1 - 1 / 4; identical boxes: IoU 1.
    assert m["MOTA"] == pytest.approx(75.0)
    assert m["MOTP"] == pytest.approx(100.0)
    # 4 equal scores, 4 GT: sampled recalls 1/40, 2/40, 3/40 (3 points of 40), sMOTA clipped to 1.
    assert m["num_thresholds"] == 3
    assert m["AMOTA"] == pytest.approx(100.0 * 3 * 0.75 / 40)
    assert m["sAMOTA"] == pytest.approx(100.0 * 3 / 40)
    assert m["AMOTP"] == pytest.approx(100.0 * 3 / 40)


def test_gap_then_new_id_is_a_fragment_not_a_switch(tmp_path):
    # The devkit counts an ID switch only when the previous frame was tracked: 1, 1, -, 2.
    root = _kitti_folder(tmp_path, [_label_line(f, 7) for f in range(4)], 4)
    res = _results(tmp_path, [_result_line(f, 1 if f < 2 else 2) for f in (0, 1, 3)])
    m = kitti.evaluate(res, root, ["0000"], "Car", iou_thresholds=(0.5,))["0.5"]
    assert (m["IDS"], m["FRAG"], m["FN"], m["FP"]) == (0, 1, 1, 0)


def test_ignore_rules_hand_case(tmp_path):
    far = dict(x=30.0)  # no overlap with the GT car
    dontcare = (300.0, 300.0, 400.0, 400.0)
    labels = [
        _label_line(0, 1),  # matched
        _label_line(0, 2, occl=3, x=-10.0),  # unmatched, occluded -> ignored, not FN
        _label_line(0, 3, typ="Van", x=10.0),  # matched by a tracker box -> TP, not in nGT
        _label_line(0, 4, trunc=1, x=-20.0),  # unmatched, truncated -> ignored
        _label_line(0, 5, typ="Pedestrian", x=-30.0),  # other class: not loaded
        _dontcare_line(0, dontcare),
    ]
    root = _kitti_folder(tmp_path, labels, 1)
    res = _results(
        tmp_path,
        [
            _result_line(0, 1),  # TP
            _result_line(0, 2, x=10.0),  # matches the Van: TP, not FP
            _result_line(0, 3, box2d=(0.0, 0.0, 50.0, 20.0), **far),  # 20 px tall: ignored
            # 82 % inside the DontCare box: ignored
            _result_line(0, 4, box2d=(310.0, 310.0, 390.0, 420.0), z=40.0, **far),
            _result_line(0, 5, z=60.0, **far),  # plain FP
        ],
    )
    m = kitti.evaluate(res, root, ["0000"], "Car", iou_thresholds=(0.25,))["0.25"]
    assert (m["nGT"], m["TP"], m["FP"], m["FN"]) == (1, 2, 1, 0)
    assert m["MOTA"] == pytest.approx(0.0)  # 1 - (0 + 1 + 0) / 1


def test_iou_threshold_decides_tp(tmp_path):
    # Same-size boxes shifted by half their length along x (camera x = length axis at ry = 0): IoU 1/3.
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    res = _results(tmp_path, [_result_line(0, 1, x=CAR["l"] / 2)])
    m = kitti.evaluate(res, root, ["0000"], "Car", iou_thresholds=(0.25, 0.5))
    assert (m["0.25"]["TP"], m["0.25"]["FN"], m["0.25"]["FP"]) == (1, 0, 0)
    assert m["0.25"]["MOTP"] == pytest.approx(100.0 / 3)
    assert (m["0.5"]["TP"], m["0.5"]["FN"], m["0.5"]["FP"]) == (0, 1, 1)


def test_hungarian_maximises_matches():
    # GT a, b; tracks x, y.  Greedy on IoU would take (a, x) only; Hungarian takes (a, y), (b, x).
    inputs = KittiEvalInputs(
        gt_traj=np.array([0, 1]),
        gt_ignored=np.array([False, False]),
        trk_track=np.array([0, 1]),
        trk_ignorable=np.array([False, False]),
        track_mean=np.array([SCORE, SCORE]),
        track_count=np.array([1, 1]),
        pair_gt=np.array([0, 0, 1]),
        pair_trk=np.array([0, 1, 0]),
        pair_iou=np.array([0.9, 0.6, 0.6]),
    )
    m = evaluate_class(inputs)
    assert (m["TP"], m["FN"], m["FP"]) == (2, 0, 0)
    assert m["MOTP"] == pytest.approx(60.0)


def test_recall_thresholds_hand_case():
    # 10 GT, 5 matched boxes with distinct scores: recall steps of 1/40 map to every box once.
    thresholds, recalls = recall_thresholds(np.array([0.1, 0.5, 0.3, 0.9, 0.7]), 10)
    assert thresholds == [0.7, 0.5, 0.3, 0.1]
    np.testing.assert_allclose(recalls, [0.025, 0.05, 0.075, 0.1])


def test_empty_results_give_zero_recall(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(f, 7) for f in range(3)], 3)
    res = _results(tmp_path, [])
    m = kitti.evaluate(res, root, ["0000"], "Car", iou_thresholds=(0.5,))["0.5"]
    assert (m["TP"], m["FN"], m["FP"], m["num_thresholds"]) == (0, 3, 0, 0)
    assert m["sAMOTA"] == 0.0 and m["AMOTA"] == 0.0


# ---------------------------------------------------------------------------------------------
# Bad input.


def test_short_line_names_file_and_line(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    bad = _result_line(0, 1).rsplit(" ", 1)[0]  # 17 columns
    res = _results(tmp_path, [_result_line(0, 2, x=9.0), bad])
    with pytest.raises(InputError, match=r"0000\.txt: line 2: expected 18 columns, got 17"):
        kitti.evaluate(res, root, ["0000"], "Car")


def test_non_numeric_token_names_file_and_line(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    res = _results(tmp_path, [_result_line(0, 1).replace(" 4.0 ", " four ", 1)])
    with pytest.raises(InputError, match=r"0000\.txt: line 1: non-numeric token 'four'"):
        kitti.evaluate(res, root, ["0000"], "Car")


def test_duplicate_track_id_in_frame(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    res = _results(tmp_path, [_result_line(0, 1), _result_line(0, 1, x=9.0)])
    with pytest.raises(InputError, match="track id 1 occurs more than once in frame 0"):
        kitti.evaluate(res, root, ["0000"], "Car")


def test_missing_results_dir(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    with pytest.raises(InputError, match="results folder not found"):
        kitti.evaluate(tmp_path / "nope", root, ["0000"], "Car")


def test_missing_sequence_file_is_empty_and_reported(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    res = tmp_path / "res"
    res.mkdir()
    with pytest.warns(UserWarning, match="0000"):
        m = kitti.evaluate(res, root, ["0000"], "Car", iou_thresholds=(0.5,))["0.5"]
    assert m["missing_sequences"] == ["0000"]
    assert (m["FN"], m["TP"]) == (1, 0)
    with pytest.raises(InputError, match="result file of sequence 0000 not found"):
        kitti.evaluate(res, root, ["0000"], "Car", allow_missing=False)


def test_unknown_category(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    with pytest.raises(InputError, match="unknown KITTI category"):
        kitti.evaluate(_results(tmp_path, []), root, ["0000"], "Truck")


def test_in_memory_tracks_with_bad_shape(tmp_path):
    root = _kitti_folder(tmp_path, [_label_line(0, 1)], 1)
    good = kitti.load_result_file(_results(tmp_path, [_result_line(0, 1)]) / "0000.txt", "Car")
    bad = kitti.SeqTracks(**{**good.__dict__, "hwl": good.hwl[:, :2]})
    with pytest.raises(InputError, match="sequence 0000: field hwl"):
        kitti.evaluate({"0000": bad}, root, ["0000"], "Car")
    m = kitti.evaluate({"0000": good}, root, ["0000"], "Car", iou_thresholds=(0.7,))["0.7"]
    assert (m["TP"], m["FP"], m["FN"]) == (1, 0, 0)
