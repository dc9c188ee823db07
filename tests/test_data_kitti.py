"""KITTI readers/writer: hand-computed geometry, the real files in place, and bad input."""

import math

import numpy as np
import pytest

from mmot_jax.data import kitti
from mmot_jax.errors import InputError
from mmot_jax.types import TrackOutputs

README_FRAMES = {
    "0001": 447,
    "0006": 270,
    "0008": 390,
    "0010": 294,
    "0012": 78,
    "0013": 340,
    "0014": 106,
    "0015": 376,
    "0016": 209,
    "0018": 339,
    "0019": 1059,
}


# ---------------------------------------------------------------- coordinates (hand computed)


def test_camera_to_tracking_hand_case_and_inverse():
    hwl = np.array([[1.5, 1.6, 4.0]])
    xyz = np.array([[2.0, 1.7, 10.0]])
    box = kitti.camera_to_tracking(hwl, xyz, np.array([math.pi / 2]))
    # centre height: bottom at y=1.7 (down), h=1.5 -> centre y_cam = 0.95 -> z up = -0.95
    np.testing.assert_allclose(box[0], [2.0, 10.0, -0.95, -math.pi / 2, 4.0, 1.6, 1.5])
    hwl2, xyz2, ry2 = kitti.tracking_to_camera(box)
    np.testing.assert_allclose(hwl2, hwl)
    np.testing.assert_allclose(xyz2, xyz)
    np.testing.assert_allclose(ry2, [math.pi / 2])


def test_out_of_range_rot_y_is_wrapped():
    box = kitti.camera_to_tracking(np.ones((2, 3)), np.zeros((2, 3)), np.array([3.9, -3.9]))
    np.testing.assert_allclose(box[:, 3], [-3.9 + 2 * math.pi, 3.9 - 2 * math.pi])
    assert np.all((box[:, 3] >= -math.pi) & (box[:, 3] < math.pi))


def test_random_round_trip():
    rng = np.random.default_rng(0)
    hwl = rng.uniform(0.5, 5, (100, 3))
    xyz = rng.uniform(-40, 40, (100, 3))
    ry = rng.uniform(-math.pi, math.pi, 100)
    hwl2, xyz2, ry2 = kitti.tracking_to_camera(kitti.camera_to_tracking(hwl, xyz, ry))
    np.testing.assert_allclose(hwl2, hwl, atol=1e-12)
    np.testing.assert_allclose(xyz2, xyz, atol=1e-12)
    np.testing.assert_allclose(np.cos(ry2 - ry), 1.0, atol=1e-12)


def test_yaw_convention_matches_kitti_corners_in_bev():
    """Camera corners (KITTI devkit convention) mapped to BEV equal the corners built from yaw_t."""
    rng = np.random.default_rng(1)
    hwl = rng.uniform(0.5, 5, (20, 3))
    xyz = rng.uniform(-20, 20, (20, 3))
    ry = rng.uniform(-math.pi, math.pi, 20)
    cam = kitti.box_corners_camera(hwl, xyz, ry)[:, :4]  # bottom face
    bev_from_cam = np.stack([cam[..., 0], cam[..., 2]], -1)  # x_t = x_cam, y_t = z_cam
    box = kitti.camera_to_tracking(hwl, xyz, ry)
    c, s = np.cos(box[:, 3]), np.sin(box[:, 3])
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * 0.5  # (along l, along w)
    along_l = local[None, :, 0] * box[:, None, 4]
    along_w = local[None, :, 1] * box[:, None, 5]
    # a standard rotation by yaw_t of (along l, along w): the KITTI z offset (+w/2) lands on the left
    bx = box[:, None, 0] + along_l * c[:, None] - along_w * s[:, None]
    by = box[:, None, 1] + along_l * s[:, None] + along_w * c[:, None]
    np.testing.assert_allclose(np.stack([bx, by], -1), bev_from_cam, atol=1e-9)


def test_observation_angle():
    # object straight ahead: alpha = rot_y; object at 45 deg to the right: alpha = rot_y - pi/4
    np.testing.assert_allclose(kitti.observation_angle(np.array([[0, 1, 10.0]]), np.array([0.3])), [0.3])
    np.testing.assert_allclose(
        kitti.observation_angle(np.array([[5, 1, 5.0]]), np.array([0.3])), [0.3 - math.pi / 4]
    )


# ---------------------------------------------------------------- projection (hand computed)

F, CX, CY = 700.0, 600.0, 180.0
P_SIMPLE = np.array([[F, 0, CX, 0], [0, F, CY, 0], [0, 0, 1, 0]])


def test_projection_hand_case():
    # axis-aligned box l=4 (x), w=2 (z), h=2, bottom centre (0, 1, 10): x in [-2, 2], y in [-1, 1],
    # z in [9, 11]; extremes are on the near face z=9
    bbox, front = kitti.project_boxes(
        np.array([[2.0, 2.0, 4.0]]), np.array([[0.0, 1.0, 10.0]]), np.array([0.0]), P_SIMPLE
    )
    assert front.all()
    np.testing.assert_allclose(bbox[0], [CX - 2 * F / 9, CY - F / 9, CX + 2 * F / 9, CY + F / 9])


def test_projection_clips_to_image_and_handles_the_camera_plane():
    hwl = np.array([[2.0, 4.0, 4.0], [2.0, 2.0, 4.0], [2.0, 2.0, 4.0]])
    xyz = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, -10.0], [50.0, 1.0, 10.0]])
    bbox, front = kitti.project_boxes(hwl, xyz, np.zeros(3), P_SIMPLE)
    # straddling the camera: the near-plane cut projects far outside -> the whole image
    np.testing.assert_allclose(bbox[0], [0, 0, kitti.IMAGE_WIDTH - 1, kitti.IMAGE_HEIGHT - 1])
    # entirely behind: no projection
    assert front.tolist() == [True, False, True] and np.isnan(bbox[1]).all()
    # far right of the image: x clipped to the border
    assert bbox[2, 0] == bbox[2, 2] == kitti.IMAGE_WIDTH - 1


# ---------------------------------------------------------------- real files


def test_split_and_frame_counts(kitti_dir):
    val = kitti.read_split(kitti_dir, "val")
    assert val == sorted(README_FRAMES)
    assert kitti.read_split(kitti_dir, "train") == [
        "0000",
        "0002",
        "0003",
        "0004",
        "0005",
        "0007",
        "0009",
        "0011",
        "0017",
        "0020",
    ]
    assert len(kitti.read_split(kitti_dir, "test")) == 29


def test_calib_matches_file(kitti_dir):
    calib = kitti.load_calib(kitti_dir, "0001")
    assert calib["P2"].shape == (3, 4) and calib["R0_rect"].shape == (3, 3)
    assert calib["Tr_velo_to_cam"].shape == (3, 4)
    # first P2 entries of calib/training/0001.txt
    np.testing.assert_allclose(calib["P2"][0], [721.5377, 0.0, 609.5593, 44.85728])
    again = kitti.load_calib(kitti_dir, "training", "0001")  # DESIGN.md argument order
    np.testing.assert_array_equal(again["P2"], calib["P2"])


def _independent_rows(path, sep):
    return np.loadtxt(path, delimiter=sep, ndmin=2)


def test_load_sequences_val_car_against_raw_files(kitti_dir):
    seqs = ["0012", "0014"]
    dets, metas, gts = kitti.load_sequences(kitti_dir, seqs, "Car")
    assert dets.box.shape[:2] == (2, max(README_FRAMES[s] for s in seqs))
    assert dets.box.shape[2] % 8 == 0
    for s, seq in enumerate(seqs):
        raw = _independent_rows(kitti_dir / "detections/pointrcnn/Car_val" / f"{seq}.txt", ",")
        n = README_FRAMES[seq]
        assert metas[s].num_frames == n and dets.frame_valid[s].sum() == n
        assert metas[s].timestamps[:3] == [0, 100_000, 200_000]
        per_frame = np.bincount(raw[:, 0].astype(int), minlength=n)
        np.testing.assert_array_equal(dets.valid[s, :n].sum(-1), per_frame)
        # frame-by-frame, file order: tracking box from the raw columns
        t = int(raw[0, 0])
        rows = raw[raw[:, 0] == t]
        k = rows.shape[0]
        h, w, ln, x, y, z, ry = rows[:, 7:14].T
        expect = np.stack([x, z, -(y - h / 2), (-ry + np.pi) % (2 * np.pi) - np.pi, ln, w, h], -1)
        np.testing.assert_allclose(dets.box[s, t, :k], expect, atol=1e-5)
        np.testing.assert_allclose(dets.score[s, t, :k], rows[:, 6], atol=1e-5)
        assert not dets.vel.any()
        # GT: the Car rows of the label file
        with open(kitti_dir / "labels" / f"{seq}.txt") as f:
            car = [ln.split() for ln in f if ln.split()[2] == "Car"]
        assert int(gts[s].valid.sum()) == len(car)
        first = [r for r in car if int(r[0]) == int(car[0][0])]
        ids = set(gts[s].track_id[int(car[0][0])][gts[s].valid[int(car[0][0])]].tolist())
        assert ids == {int(r[1]) for r in first}
        assert len(metas[s].extra["labels"].type) == sum(1 for _ in open(kitti_dir / "labels" / f"{seq}.txt"))


@pytest.mark.parametrize("category", ["Pedestrian", "Cyclist"])
def test_other_categories_load(kitti_dir, category):
    dets, metas, gts = kitti.load_sequences(kitti_dir, ["0012"], category)
    raw = _independent_rows(kitti_dir / f"detections/pointrcnn/{category}_val/0012.txt", ",")
    assert int(dets.valid.sum()) == raw.shape[0]
    assert set(np.unique(dets.label[dets.valid]).tolist()) <= {kitti.KITTI_CLASSES.index(category)}


def _outputs_from_dets(dets):
    s, t, n = dets.score.shape
    ids = np.where(dets.valid, np.arange(n)[None, None, :] + 1000 * np.arange(t)[None, :, None], -1)
    return TrackOutputs(
        box=dets.box,
        vel=dets.vel,
        track_id=ids,
        score=dets.score,
        label=dets.label,
        reported=dets.valid,
        det_index=np.where(dets.valid, np.arange(n), -1),
        overflow=np.zeros((s, t), np.int32),
    )


def test_write_round_trip_matches_pointrcnn_files(kitti_dir, tmp_path):
    """load -> write: 3D fields equal the file's, 2D boxes equal its P2 projections within 1 px."""
    seqs = ["0012", "0001"]
    dets, metas, _ = kitti.load_sequences(kitti_dir, seqs, "Car")
    summary = kitti.write_results(tmp_path, _outputs_from_dets(dets), metas)
    assert summary["files"] == 2 and summary["behind_camera"] == 0
    for seq in seqs:
        raw = _independent_rows(kitti_dir / "detections/pointrcnn/Car_val" / f"{seq}.txt", ",")
        lines = (tmp_path / f"{seq}.txt").read_text().splitlines()
        tok = [ln.split(" ") for ln in lines]
        assert all(len(t) == 18 for t in tok) and {t[2] for t in tok} == {"Car"}
        out = np.array([[float(v) for i, v in enumerate(t) if i != 2] for t in tok])
        assert out.shape[0] == raw.shape[0]
        # loader keeps file order within a frame and frames ascend: sort raw stably by frame
        raw = raw[np.argsort(raw[:, 0], kind="stable")]
        np.testing.assert_array_equal(out[:, 0], raw[:, 0])
        assert (out[:, 1] >= 0).all() and (out[:, 2:4] == 0).all()
        np.testing.assert_allclose(out[:, 9:15], raw[:, 7:13], atol=2e-5)  # h w l x y z
        np.testing.assert_allclose(np.cos(out[:, 15] - raw[:, 13]), 1.0, atol=1e-9)  # rot_y (wrapped)
        np.testing.assert_allclose(out[:, 16], raw[:, 6], atol=1e-5)  # score
        assert np.abs(out[:, 5:9] - raw[:, 2:6]).max() < 1.0  # 2D box
        d_alpha = (out[:, 4] - raw[:, 14] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(d_alpha).max() < 1e-3


def test_write_skips_and_counts_boxes_behind_camera(tmp_path):
    meta = kitti.SceneMeta(
        name="0000",
        frame_tokens=["0", "1"],
        timestamps=[0, 100_000],
        origin=(0, 0, 0),
        classes=kitti.KITTI_CLASSES,
        extra={"category": "Car", "calib": {"P2": P_SIMPLE}},
    )
    box = np.zeros((1, 2, 2, 7), np.float32)
    box[..., 4:] = [4.0, 2.0, 1.5]
    box[0, :, 0, 1] = 10.0  # in front
    box[0, :, 1, 1] = -10.0  # behind
    reported = np.ones((1, 2, 2), bool)
    reported[0, 1, 0] = False
    ids = np.array([[[3, 4], [3, 4]]])
    out = TrackOutputs(
        box=box,
        vel=box[..., :2],
        track_id=ids,
        score=np.ones((1, 2, 2)),
        label=ids * 0,
        reported=reported,
        det_index=ids,
        overflow=np.zeros((1, 2)),
    )
    summary = kitti.write_results(tmp_path, out, [meta])
    assert summary == {"files": 1, "boxes": 1, "behind_camera": 2}
    assert (tmp_path / "0000.txt").read_text().startswith("0 3 Car 0 0 ")
    with pytest.raises(ValueError, match="non-negative"):
        kitti.write_results(tmp_path, out.replace(track_id=ids - 10), [meta])


# ---------------------------------------------------------------- bad input


def _fake_root(tmp_path, det_text, label_text="", calib_text=None):
    (tmp_path / "splits").mkdir()
    (tmp_path / "splits" / "evaluate_tracking.seqmap.training").write_text("0000 empty 000000 000003\n")
    (tmp_path / "detections/pointrcnn/Car_val").mkdir(parents=True)
    (tmp_path / "detections/pointrcnn/Car_val/0000.txt").write_text(det_text)
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels/0000.txt").write_text(label_text)
    (tmp_path / "calib/training").mkdir(parents=True)
    p2 = " ".join(str(v) for v in P_SIMPLE.ravel())
    eye = "1 0 0 0 1 0 0 0 1"
    tr = "0 -1 0 0 0 0 -1 0 1 0 0 0"
    if calib_text is None:
        calib_text = f"P2: {p2}\nR0_rect: {eye}\nTr_velo_to_cam: {tr}\n"
    (tmp_path / "calib/training/0000.txt").write_text(calib_text)
    return tmp_path


GOOD_DET = "0,2,1,2,3,4,5.0,1.5,1.6,4.0,1.0,1.7,10.0,0.1,0.0\n"


def test_fake_root_loads(tmp_path):
    label = (
        "1 7 Car 0 0 0.1 1 2 3 4 1.5 1.6 4.0 1.0 1.7 10.0 0.1\n1 -1 DontCare -1 -1 -10 1 2 3 4 "
        "-1000 -1000 -1000 -10 -1 -1 -1\n"
    )
    root = _fake_root(tmp_path, GOOD_DET + "\n" + GOOD_DET, label)
    dets, metas, gts = kitti.load_sequences(root, ["0000"], "Car")
    assert dets.box.shape == (1, 3, 8, 7) and dets.valid.sum() == 2 and dets.valid[0, 0].sum() == 2
    assert gts[0].valid[1].sum() == 1 and gts[0].track_id[1, 0] == 7 and gts[0].valid.sum() == 1


@pytest.mark.parametrize(
    "det_text,match",
    [
        (GOOD_DET + "0,2,1,2,3\n", r"0000.txt: line 2: expected 15 columns, got 5"),
        (GOOD_DET + GOOD_DET.replace("5.0", "abc"), r"line 2, column 7: non-numeric value 'abc'"),
        (GOOD_DET.replace("0,2,", "5,2,", 1), r"line 1: frame 5 outside 0..2"),
        (GOOD_DET.replace("1.5,1.6", "0.0,1.6"), r"line 1: non-positive size"),
        (GOOD_DET.replace("0,2,", "0,1,", 1), r"line 1: type_id 1 is not Car"),
        (GOOD_DET.replace("5.0", "nan"), r"line 1: non-finite"),
    ],
)
def test_bad_detection_lines(tmp_path, det_text, match):
    root = _fake_root(tmp_path, det_text)
    with pytest.raises(InputError, match=match):
        kitti.load_sequences(root, ["0000"], "Car")


def test_bad_label_and_calib(tmp_path):
    root = _fake_root(tmp_path, GOOD_DET, "0 1 Car 0 0 0.1 1 2 3 4 1.5 1.6\n", calib_text="P2: 1 2 3\n")
    with pytest.raises(InputError, match=r"labels/0000.txt: line 1: expected 17 columns"):
        kitti.load_labels(root, "0000")
    with pytest.raises(InputError, match=r"calib/training/0000.txt: line 1 \(P2\): expected 12"):
        kitti.load_calib(root, "0000")


def test_missing_root_and_files(tmp_path, monkeypatch):
    monkeypatch.setenv(kitti.ROOT_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(InputError, match=r"nowhere.*MMOT_KITTI_ROOT"):
        kitti.read_split(None, "val")
    root = _fake_root(tmp_path, GOOD_DET)
    with pytest.raises(InputError, match=r"0001.*not in"):
        kitti.load_sequences(root, ["0001"], "Car")
    with pytest.raises(InputError, match="unknown KITTI category"):
        kitti.load_sequences(root, ["0000"], "Van")
    with pytest.raises(InputError, match=r"splits/val.txt: file not found"):
        kitti.read_split(root, "val")


# README counts over the 21 training sequences: PointRCNN detections and label rows per class
README_COUNTS = {"Car": (48_553, 27_300), "Pedestrian": (23_462, 11_470), "Cyclist": (8_456, 1_938)}


@pytest.mark.parametrize("category", sorted(README_COUNTS))
def test_all_training_sequences_match_readme_counts(kitti_dir, category):
    dets, metas, gts = kitti.load_sequences(kitti_dir, kitti.read_split(kitti_dir, "training"), category)
    n_det, n_gt = README_COUNTS[category]
    assert int(dets.valid.sum()) == n_det
    assert sum(int(g.valid.sum()) for g in gts) == n_gt
    assert all(int(m.extra["dropped"].sum()) == 0 for m in metas)


def test_rrc_rows(kitti_dir):
    rows = kitti.load_rrc(kitti_dir, "0001", "Car")
    raw = _independent_rows(kitti_dir / "detections/rrc_2d/Car_val/0001.txt", ",")
    np.testing.assert_array_equal(rows.frame, raw[:, 0].astype(int))
    np.testing.assert_array_equal(rows.bbox, raw[:, 1:5])
    assert rows.score.min() >= 0.1 and rows.score.max() <= 1.0


def test_capacity_drop_counts_and_row_index(kitti_dir):
    dets, metas, _ = kitti.load_sequences(kitti_dir, ["0012"], "Car", capacity=4, overflow="drop")
    raw = _independent_rows(kitti_dir / "detections/pointrcnn/Car_val/0012.txt", ",")
    per_frame = np.bincount(raw[:, 0].astype(int), minlength=78)
    np.testing.assert_array_equal(metas[0].extra["dropped"], np.maximum(per_frame - 4, 0))
    assert dets.box.shape[2] == 4
    idx = metas[0].extra["det_row_index"]
    t, k = np.nonzero(idx >= 0)
    np.testing.assert_allclose(dets.score[0, t, k], raw[idx[t, k], 6], atol=1e-5)
    np.testing.assert_array_equal(dets.valid[0, :78], idx >= 0)
    with pytest.raises(InputError, match="capacity is 4"):
        kitti.load_sequences(kitti_dir, ["0012"], "Car", capacity=4)
