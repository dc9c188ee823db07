"""nuScenes readers/writer: hand-built JSON, the devkit's own loader and quaternion_yaw, bad input."""

import copy
import json
import math
import subprocess

import numpy as np
import pytest

from mmot_jax.data import nuscenes as nu
from mmot_jax.errors import InputError
from mmot_jax.types import TrackOutputs


def quat_z(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def det(tok, name, xyz, wlh, yaw, vel, score):
    return {
        "sample_token": tok,
        "translation": xyz,
        "size": wlh,
        "rotation": quat_z(yaw),
        "velocity": vel,
        "detection_name": name,
        "detection_score": score,
        "attribute_name": "",
    }


def gt_box(tok, idx, ts, tid, name, xyz, yaw, vel, num_pts=5):
    return {
        "sample_token": tok,
        "timestamp": ts,
        "frame_index": idx,
        "translation": xyz,
        "size": [1.0, 2.0, 1.5],
        "rotation": quat_z(yaw),
        "velocity": vel,
        "tracking_id": tid,
        "tracking_name": name,
        "num_pts": num_pts,
    }


META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}


def fixture():
    """Scene A: 3 frames (dt 0.5, 0.5, 0.6 s; sA1 has no results entry); scene B: 1 frame, no GT."""
    frames = {
        "A": [
            {"sample_token": "sA0", "timestamp": 1_000_000, "frame_index": 0},
            {"sample_token": "sA1", "timestamp": 1_500_000, "frame_index": 1},
            {"sample_token": "sA2", "timestamp": 2_100_000, "frame_index": 2},
        ],
        "B": [{"sample_token": "sB0", "timestamp": 5_000_000, "frame_index": 0}],
    }
    ego = {
        "sA0": [100.0, 200.0, 1.0],
        "sA1": [102.0, 200.0, 1.0],
        "sA2": [104.0, 200.0, 1.0],
        "sB0": [-50.0, 10.0, 0.0],
    }
    scenes = {
        "A": [
            gt_box("sA0", 0, 1_000_000, "inst-a", "car", [110.0, 205.0, 2.0], 0.3, [1.0, 0.0]),
            gt_box("sA1", 1, 1_500_000, "inst-a", "car", [110.5, 205.0, 2.0], 0.3, [1.0, 0.0]),
            gt_box("sA2", 2, 2_100_000, "inst-b", "pedestrian", [103.0, 199.0, 1.0], -1.0, [2.0, 1.0]),
        ]
    }
    results = {
        "sA0": [
            det("sA0", "car", [110.0, 205.0, 2.0], [2.0, 4.5, 1.6], math.pi / 2, [1.0, 2.0], 0.9),
            det("sA0", "barrier", [111.0, 205.0, 1.0], [2.0, 0.5, 1.0], 0.0, [0.0, 0.0], 0.8),
            det("sA0", "pedestrian", [101.0, 199.0, 1.0], [0.6, 0.7, 1.8], -0.5, [None, None], 0.4),
        ],
        "sA2": [],
        "sB0": [det("sB0", "truck", [-40.0, 12.0, 1.0], [2.5, 8.0, 3.0], -3.0, [0.0, -4.0], 0.7)],
    }
    return {"meta": META, "results": results}, {"scenes": scenes, "frames": frames, "ego_poses": ego}


def test_scenes_from_json_hand_case():
    dets, metas, gts = nu.scenes_from_json(*fixture())
    assert dets.box.shape == (2, 3, 8, 7)
    np.testing.assert_array_equal(dets.frame_valid, [[True, True, True], [True, False, False]])
    np.testing.assert_array_equal(dets.valid.sum(-1), [[2, 0, 0], [1, 0, 0]])
    a, b = metas
    assert a.name == "A" and a.frame_tokens == ["sA0", "sA1", "sA2"] and a.timestamps[2] == 2_100_000
    assert a.origin == (102.0, 200.0, 1.0) and b.origin == (-50.0, 10.0, 0.0)
    np.testing.assert_allclose(a.extra["frame_interval_s"], [0.5, 0.5, 0.6])
    np.testing.assert_allclose(b.extra["frame_interval_s"], [nu.NOMINAL_FRAME_INTERVAL_S])
    car, ped = nu.NUSCENES_CLASSES.index("car"), nu.NUSCENES_CLASSES.index("pedestrian")
    # car: (110, 205, 2) - origin, yaw pi/2, l=4.5 w=2 h=1.6, v*(0.5 s)
    np.testing.assert_allclose(dets.box[0, 0, 0], [8.0, 5.0, 1.0, math.pi / 2, 4.5, 2.0, 1.6], atol=1e-6)
    np.testing.assert_allclose(dets.vel[0, 0, 0], [0.5, 1.0])
    np.testing.assert_allclose(dets.box[0, 0, 1], [-1.0, -1.0, 0.0, -0.5, 0.7, 0.6, 1.8], atol=1e-6)
    np.testing.assert_allclose(dets.vel[0, 0, 1], [0.0, 0.0])  # NaN velocity -> 0, counted
    assert dets.label[0, 0, :2].tolist() == [car, ped]
    np.testing.assert_allclose(dets.score[0, 0, :2], [0.9, 0.4], rtol=1e-6)
    np.testing.assert_allclose(dets.box[1, 0, 0, :4], [10.0, 2.0, 1.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(dets.vel[1, 0, 0], [0.0, -2.0])
    assert a.extra["det_source_index"][0, :3].tolist() == [0, 2, nu.NO_SOURCE]  # barrier was row 1
    report = nu.load_report(metas)
    assert report["skipped_class"] == {"barrier": 1} and report["missing_samples"] == 1
    assert report["nan_velocity_det"] == 1 and report["frames"] == 4 and report["unknown_samples"] == 0
    np.testing.assert_allclose(a.extra["ego_poses"][1], [102.0, 200.0, 1.0])
    # GT: string ids -> ints per scene, boxes in the same local frame, velocity x dt (0.6 s at sA2)
    g = gts[0]
    assert g.box.shape == (3, 8, 7) and gts[1].box.shape == (1, 8, 7) and not gts[1].valid.any()
    assert g.valid.sum(-1).tolist() == [1, 1, 1]
    assert [g.track_id[t, 0] for t in range(3)] == [0, 0, 1] and a.extra["gt_track_ids"] == [
        "inst-a",
        "inst-b",
    ]
    np.testing.assert_allclose(g.box[1, 0], [8.5, 5.0, 1.0, 0.3, 2.0, 1.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(g.vel[2, 0], [1.2, 0.6], atol=1e-6)
    assert g.label[2, 0] == ped and a.extra["gt_num_pts"][:, 0].tolist() == [5, 5, 5]


def test_capacity_drop_is_counted():
    dets, metas, _ = nu.scenes_from_json(*fixture(), capacity=1, overflow="drop")
    assert dets.box.shape[2] == 1 and nu.load_report(metas)["dropped"] == 1
    np.testing.assert_allclose(dets.score[0, 0], [0.9], rtol=1e-6)
    with pytest.raises(InputError, match="capacity is 1"):
        nu.scenes_from_json(*fixture(), capacity=1)


def test_unknown_samples_skip_counts():
    d, g = fixture()
    d["results"]["zzz"] = [det("zzz", "car", [0, 0, 0], [1, 1, 1], 0.0, [0, 0], 0.5)]
    with pytest.raises(InputError, match="sample zzz, which is in no scene"):
        nu.scenes_from_json(d, g)
    _, metas, _ = nu.scenes_from_json(d, g, unknown_samples="skip")
    rep = nu.load_report(metas)
    assert rep["unknown_samples"] == 1 and rep["unknown_sample_boxes"] == 1


def _mutate(path, value):
    d, g = fixture()
    root = {"det": d, "gt": g}
    obj = root
    for key in path[:-1]:
        obj = obj[key]
    if value is KeyError:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value
    return d, g


BAD_CASES = [
    (
        ("det", "results", "sA0", 0, "translation"),
        [1.0, float("nan"), 0.0],
        r"sample sA0: translation .* not finite",
    ),
    (("det", "results", "sA0", 0, "size"), [2.0, 0.0, 1.0], r"sample sA0: size .* must be positive"),
    # finite in float64, inf once tracked in float32
    (("det", "results", "sA0", 0, "translation"), [1e39, 0.0, 0.0], r"sA0: translation .* overflows float32"),
    (("det", "results", "sA0", 0, "detection_score"), 1e39, r"sA0: detection_score is not finite in float32"),
    (("det", "results", "sA0", 0, "rotation"), [0.0, 0.0, 0.0, 0.0], r"sample sA0: rotation .* not a unit"),
    (("det", "results", "sA0", 0, "rotation"), [2.0, 0.0, 0.0, 0.0], r"not a unit quaternion"),
    (
        ("det", "results", "sA0", 0, "detection_score"),
        float("inf"),
        r"sample sA0: detection_score is not finite",
    ),
    (
        ("det", "results", "sA0", 0, "detection_name"),
        "spaceship",
        r"sample sA0: unknown detection_name 'spaceship'",
    ),
    (("det", "results", "sA0", 0, "size"), [2.0, 1.0], r"sample sA0: size must be a list of 3 numbers"),
    (("det", "results", "sA0", 0, "velocity"), KeyError, r"sample sA0: box missing key 'velocity'"),
    (("det", "results", "sA0", 0, "sample_token"), "sA1", r"results\['sA0'\]\[0\] has sample_token 'sA1'"),
    (("det", "results"), KeyError, r"missing key 'results'"),
    (("gt", "frames", "A", 1, "timestamp"), 900_000, r"sample sA1\): timestamp 900000 not after"),
    (("gt", "frames", "A", 1, "frame_index"), 5, r"sample sA1\): frame_index 5, expected 1"),
    (("gt", "frames", "B", 0, "sample_token"), "sA0", r"duplicate sample token"),
    (("gt", "frames", "B"), [], r"frames\['B'\]: scene has no frames"),
    (("gt", "frames", "A", 0, "timestamp"), KeyError, r"missing key 'timestamp'"),
    (("gt", "ego_poses", "sA2"), KeyError, r"ego_poses has no entry for sample sA2"),
    (("gt", "scenes", "A", 0, "tracking_name"), "barrier", r"sample sA0: unknown tracking_name 'barrier'"),
    (("gt", "scenes", "A", 0, "sample_token"), "sB0", r"box 0 has sample_token 'sB0', which is not a frame"),
    (("gt", "scenes", "A", 1, "tracking_id"), "inst-a", None),  # same id in another frame: fine
    (("gt", "scenes", "A", 1, "sample_token"), "sA0", r"sample sA0: frame_index 1, frames say 0"),
    (("gt", "scenes", "Z"), [], r"scenes\['Z'\] has no entry in 'frames'"),
]


@pytest.mark.parametrize("path,value,match", BAD_CASES)
def test_bad_input_names_the_token(path, value, match):
    d, g = _mutate(path, value)
    if match is None:
        nu.scenes_from_json(d, g)
        return
    with pytest.raises(InputError, match=match):
        nu.scenes_from_json(d, g)


def test_duplicate_gt_id_in_a_frame():
    d, g = fixture()
    g["scenes"]["A"].append(copy.deepcopy(g["scenes"]["A"][0]))
    with pytest.raises(InputError, match="sample sA0: duplicate tracking_id"):
        nu.scenes_from_json(d, g)


def test_files_malformed_json_and_paths(tmp_path):
    d, g = fixture()
    (tmp_path / "det.json").write_text(json.dumps(d))
    (tmp_path / "gt.json").write_text(json.dumps(g))
    dets, metas, _ = nu.scenes_from_json(tmp_path / "det.json", tmp_path / "gt.json")
    assert dets.valid.sum() == 3
    (tmp_path / "bad.json").write_text('{"results": {\n  "a": [1, 2,,]}}')
    with pytest.raises(InputError, match=r"bad.json: malformed JSON at line 2, column 14"):
        nu.load_detection_results(tmp_path / "bad.json")
    (tmp_path / "dup.json").write_text('{"results": {"a": [], "b": [], "a": []}}')
    with pytest.raises(InputError, match=r"dup.json: duplicate key 'a'"):
        nu.load_detection_results(tmp_path / "dup.json")
    with pytest.raises(InputError, match=r"missing.json: file not found"):
        nu.load_gt(tmp_path / "missing.json")
    # errors name the file the data came from
    d["results"]["sA0"][0]["size"] = [1.0, -1.0, 1.0]
    (tmp_path / "det2.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"det2.json \(scene A\): sample sA0: size"):
        nu.scenes_from_json(tmp_path / "det2.json", tmp_path / "gt.json")


def _outputs(dets):
    s, t, n = dets.score.shape
    ids = np.where(dets.valid, np.arange(n)[None, None, :], -1)
    return TrackOutputs(
        box=dets.box,
        vel=dets.vel,
        track_id=ids,
        score=dets.score,
        label=dets.label,
        reported=dets.valid,
        det_index=ids,
        overflow=np.zeros((s, t), np.int32),
    )


def test_write_submission_round_trip(tmp_path):
    d, g = fixture()
    dets, metas, _ = nu.scenes_from_json(d, g)
    summary = nu.write_submission(tmp_path / "sub.json", _outputs(dets), metas)
    assert summary == {"samples": 4, "boxes": 3, "dropped_over_limit": 0, "meta_filled": []}
    sub = json.loads((tmp_path / "sub.json").read_text())
    assert sub["meta"] == META and set(sub["results"]) == {"sA0", "sA1", "sA2", "sB0"}
    assert sub["results"]["sA1"] == [] and sub["results"]["sA2"] == []
    car, ped = sub["results"]["sA0"]
    src = d["results"]["sA0"][0]
    np.testing.assert_allclose(car["translation"], src["translation"], atol=1e-5)
    np.testing.assert_allclose(car["size"], src["size"], atol=1e-6)
    np.testing.assert_allclose(car["rotation"], src["rotation"], atol=1e-6)
    np.testing.assert_allclose(car["velocity"], src["velocity"], atol=1e-6)
    assert (
        car["tracking_name"] == "car" and car["tracking_id"] == "0" and ped["tracking_name"] == "pedestrian"
    )
    assert ped["velocity"] == [0.0, 0.0] and abs(car["tracking_score"] - 0.9) < 1e-6
    truck = sub["results"]["sB0"][0]
    np.testing.assert_allclose(truck["velocity"], [0.0, -4.0], atol=1e-6)  # single frame: nominal dt
    np.testing.assert_allclose(truck["translation"], [-40.0, 12.0, 1.0], atol=1e-5)


def test_write_submission_limit_and_meta_fill(tmp_path):
    dets, metas, _ = nu.scenes_from_json(*fixture())
    summary = nu.write_submission(
        tmp_path / "s.json", _outputs(dets), metas, meta_header={"use_lidar": True}, max_boxes_per_sample=1
    )
    assert summary["dropped_over_limit"] == 1 and summary["boxes"] == 2
    assert summary["meta_filled"] == ["use_camera", "use_radar", "use_map", "use_external"]
    sub = json.loads((tmp_path / "s.json").read_text())
    assert [b["tracking_score"] for b in sub["results"]["sA0"]] == [pytest.approx(0.9)]


EXPORT_SCRIPT = """
import importlib.util, json, sys
spec = importlib.util.spec_from_file_location("nuscenes_export", sys.argv[1])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
from nuscenes.eval.tracking.utils import category_to_tracking_name

class FakeNusc:
    scene = [{"name": "scene-0001", "token": "sc1", "first_sample_token": "s0"},
             {"name": "scene-0002", "token": "sc2", "first_sample_token": "t0"}]
    tables = {
        "sample": {"s0": {"timestamp": 10, "data": {"LIDAR_TOP": "d0"}, "anns": ["a0", "a1"], "next": "s1"},
                   "s1": {"timestamp": 500010, "data": {"LIDAR_TOP": "d1"}, "anns": ["a2"], "next": ""},
                   "t0": {"timestamp": 99, "data": {"LIDAR_TOP": "d2"}, "anns": [], "next": ""}},
        "sample_data": {"d0": {"ego_pose_token": "e0"}, "d1": {"ego_pose_token": "e1"},
                        "d2": {"ego_pose_token": "e2"}},
        "ego_pose": {"e0": {"translation": [1.0, 2.0, 0.0]}, "e1": {"translation": [3.0, 2.0, 0.0]},
                     "e2": {"translation": [0.0, 0.0, 0.0]}},
        "sample_annotation": {
            "a0": {"category_name": "vehicle.car", "instance_token": "i0", "translation": [5.0, 2.0, 1.0],
                   "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0], "num_lidar_pts": 3,
                   "num_radar_pts": 1},
            "a1": {"category_name": "movable_object.barrier", "instance_token": "i1",
                   "translation": [0, 0, 0], "size": [1, 1, 1], "rotation": [1, 0, 0, 0],
                   "num_lidar_pts": 1, "num_radar_pts": 0},
            "a2": {"category_name": "vehicle.car", "instance_token": "i0", "translation": [6.0, 2.0, 1.0],
                   "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0], "num_lidar_pts": 0,
                   "num_radar_pts": 0},
        },
    }
    def get(self, table, token):
        return self.tables[table][token]
    def box_velocity(self, token):
        return [2.0, 0.0, 0.0] if token == "a0" else [float("nan")] * 3

gt, counts = mod.export_scenes(FakeNusc(), ["scene-0001", "scene-0002"], category_to_tracking_name)
mod.write_json_atomic(sys.argv[2], gt)

from pyquaternion import Quaternion
from nuscenes.eval.common.loaders import load_prediction
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.tracking.data_classes import TrackingBox
cfg = config_factory("tracking_nips_2019")  # also registers the tracking class names
boxes, meta = load_prediction(sys.argv[3], cfg.max_boxes_per_sample, TrackingBox)
print(json.dumps({
    "export_counts": counts,
    "counts": {t: len(boxes[t]) for t in boxes.sample_tokens},
    "meta": meta,
    "max": cfg.max_boxes_per_sample,
    "ids": [b.tracking_id for t in boxes.sample_tokens for b in boxes[t]],
    "yaws": [quaternion_yaw(Quaternion(q)) for q in json.load(open(sys.argv[4]))],
}))
"""

QUATS = np.random.default_rng(0).normal(size=(50, 4))
QUATS /= np.linalg.norm(QUATS, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def devkit_run(tmp_path_factory, devkit_python):
    """One devkit subprocess (its imports take seconds): export with fake tables, load our submission,
    and the devkit's quaternion_yaw of random quaternions."""
    tmp = tmp_path_factory.mktemp("devkit")
    dets, metas, _ = nu.scenes_from_json(*fixture())
    nu.write_submission(tmp / "sub.json", _outputs(dets), metas)
    (tmp / "q.json").write_text(json.dumps(QUATS.tolist()))
    export = nu.__file__.replace("nuscenes.py", "nuscenes_export.py")
    args = [export, str(tmp / "gt.json"), str(tmp / "sub.json"), str(tmp / "q.json")]
    out = subprocess.run(
        [str(devkit_python), "-c", EXPORT_SCRIPT, *args], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return tmp, json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.devkit
def test_devkit_loads_submission_and_agrees_on_yaw(devkit_run):
    _, res = devkit_run
    assert res["counts"] == {"sA0": 2, "sA1": 0, "sA2": 0, "sB0": 1} and res["meta"] == META
    assert all(isinstance(i, str) for i in res["ids"]) and res["max"] == nu.DEVKIT_MAX_BOXES_PER_SAMPLE
    np.testing.assert_allclose(nu.quaternion_yaw(QUATS), res["yaws"], atol=1e-9)


@pytest.mark.devkit
def test_export_script_output_loads(devkit_run):
    """nuscenes_export (devkit venv, fake NuScenes tables) -> GT JSON -> scenes_from_json."""
    tmp_path, res = devkit_run
    counts = res["export_counts"]
    assert counts == {
        "scenes": 2,
        "frames": 3,
        "boxes": 2,
        "skipped_category": {"movable_object.barrier": 1},
        "nan_velocity": 1,
    }
    dets, metas, gts = nu.scenes_from_json({"meta": META, "results": {}}, tmp_path / "gt.json")
    assert [m.name for m in metas] == ["sc1", "sc2"] and metas[0].frame_tokens == ["s0", "s1"]
    assert metas[0].origin == (2.0, 2.0, 0.0) and not dets.valid.any()
    rep = nu.load_report(metas)
    assert rep["missing_samples"] == 3 and rep["nan_velocity_gt"] == 1
    g = gts[0]
    assert g.valid.sum(-1).tolist() == [1, 1] and g.track_id[:, 0].tolist() == [0, 0]
    np.testing.assert_allclose(g.box[:, 0, :3], [[3.0, 0.0, 1.0], [4.0, 0.0, 1.0]])
    np.testing.assert_allclose(g.vel[:, 0], [[1.0, 0.0], [0.0, 0.0]])  # 2 m/s x 0.5 s; NaN -> 0
    assert metas[0].extra["gt_num_pts"][:, 0].tolist() == [4, 0]


def test_class_subset_skips_are_counted():
    dets, metas, gts = nu.scenes_from_json(*fixture(), classes=("car",))
    rep = nu.load_report(metas)
    assert rep["skipped_class"] == {"barrier": 1, "pedestrian": 1, "truck": 1}
    assert rep["skipped_gt_class"] == {"pedestrian": 1}
    assert int(dets.valid.sum()) == 1 and dets.label[0, 0, 0] == 0
    assert gts[0].valid.sum(-1).tolist() == [1, 1, 0] and metas[0].extra["gt_track_ids"] == ["inst-a"]


def test_short_outputs_are_rejected(tmp_path):
    dets, metas, _ = nu.scenes_from_json(*fixture())
    short = _outputs(dets).replace(reported=dets.valid[:, :2])
    with pytest.raises(ValueError, match="2 frames but a scene has 3"):
        nu.write_submission(tmp_path / "s.json", short, metas)
