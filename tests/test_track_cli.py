"""The ``track`` / ``estimate_covariance`` commands end to end (subprocess), and config composition."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TRACK = REPO / "experiments" / "track.py"
ESTIMATE = REPO / "experiments" / "estimate_covariance.py"
KITTI_VAL = ("0001", "0006", "0008", "0010", "0012", "0013", "0014", "0015", "0016", "0018", "0019")
KITTI_TRAIN = ("0000", "0002", "0003", "0004", "0005", "0007", "0009", "0011", "0017", "0020")
META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}


def _run(script: Path, *overrides: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, str(script), *overrides],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )


def _check_kitti_file(path: Path, num_frames: int) -> int:
    """Schema of a KITTI tracking result file; returns its number of lines."""
    lines = path.read_text().splitlines()
    for line in lines:
        f = line.split()
        assert len(f) == 18
        assert 0 <= int(f[0]) < num_frames and int(f[1]) >= 0 and f[2] == "Car"
        x1, y1, x2, y2 = map(float, f[6:10])
        # projected 2D box clipped to the image, never the all-zero placeholder
        assert 0 <= x1 <= x2 <= 1242 and 0 <= y1 <= y2 <= 375 and (x2 - x1) * (y2 - y1) > 0
        assert all(float(v) > 0 for v in f[10:13])
    return len(lines)


# ---------------------------------------------------------------------------------------------
# KITTI


@pytest.mark.kitti
def test_track_kitti_one_sequence(kitti_dir, tmp_path):
    out = tmp_path / "out"
    proc = _run(
        TRACK,
        "data=kitti",
        "data.category=Car",
        "data.sequences=[0012]",
        f"data.root={kitti_dir}",
        f"hydra.run.dir={out}",
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (out / "results").iterdir()) == ["0012.txt"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenes"] == 1 and summary["frames"] == 78
    n_lines = _check_kitti_file(out / "results" / "0012.txt", 78)
    assert n_lines == summary["reported_boxes"] - summary["written"]["behind_camera"] > 0
    assert summary["compile_s"] > 0 and summary["frames_per_s"] > 0
    assert summary["startup_s"] > 0 and isinstance(summary["cache_hit"], bool)
    assert summary["jax_cache"]["hits"] + summary["jax_cache"]["misses"] > 0
    assert summary["overflow"]["total"] == 0
    # estimated on the 10 train sequences only, never on the tracked one
    assert summary["covariance"]["source"] == "estimated on kitti train"
    # the estimate is diagonal (as PT's), so the tracker runs the filter factored by axis
    assert summary["tracker"]["covariance_form"] == "axes"
    assert tuple(summary["covariance"]["train_scenes"]) == KITTI_TRAIN
    assert summary["covariance"]["counts"]["Car"]["err"] > 1000
    assert (out / "covariance.yaml").is_file()


@pytest.mark.kitti
@pytest.mark.slow
def test_track_kitti_val_car_reaches_the_goal(kitti_dir, tmp_path):
    """Acceptance 2: all 11 val sequences; sAMOTA/MOTA of the issue's goal with the KITTI evaluator."""
    out = tmp_path / "out"
    proc = _run(
        TRACK,
        "data=kitti",
        "data.split=val",
        "data.category=Car",
        f"data.root={kitti_dir}",
        f"hydra.run.dir={out}",
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.stem for p in (out / "results").iterdir()) == list(KITTI_VAL)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenes"] == 11 and summary["frames"] == 3908
    kitti_metrics = pytest.importorskip("mmot_jax.metrics.kitti")
    res = kitti_metrics.evaluate(out / "results", kitti_dir, list(KITTI_VAL), "Car", iou_thresholds=(0.25,))
    assert res["0.25"]["sAMOTA"] >= 93.2 and res["0.25"]["MOTA"] >= 86.1


@pytest.mark.kitti
def test_estimate_covariance_writes_a_loadable_file(kitti_dir, tmp_path):
    from mmot_jax import covariance

    path = tmp_path / "cov_cyc.yaml"
    proc = _run(
        ESTIMATE,
        "data=kitti",
        "data.category=Cyclist",
        f"data.root={kitti_dir}",
        f"out={path}",
        f"hydra.run.dir={tmp_path / 'h'}",
    )
    assert proc.returncode == 0, proc.stderr
    cov = covariance.load_file(path, ("Car", "Pedestrian", "Cyclist"))
    r = np.diag(cov.R[2])
    assert np.all(r[:7] > 0) and np.all(np.isfinite(cov.P0)) and cov.obs_mask.tolist()[7:] == [0, 0]
    out = tmp_path / "out"
    proc = _run(
        TRACK,
        "data=kitti",
        "data.category=Cyclist",
        "data.sequences=[0012]",
        f"data.root={kitti_dir}",
        "covariance=file",
        f"covariance.path={path}",
        f"hydra.run.dir={out}",
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["covariance"]["source"] == f"file {path}"


# ---------------------------------------------------------------------------------------------
# nuScenes JSON


def _quat(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _nusc_pair(tmp_path: Path, seed: int = 0) -> tuple[Path, Path, list[str]]:
    """Two scenes x 6 frames (2 Hz): two cars driving along x, detections = GT + noise + one FP."""
    rng = np.random.default_rng(seed)
    frames, scenes, ego, results = {}, {}, {}, {}
    tokens = []
    for s, scene in enumerate(("scA", "scB")):
        frames[scene], scenes[scene] = [], []
        for t in range(6):
            tok = f"{scene}-{t}"
            tokens.append(tok)
            ts = 1_000_000 * (10 * s + 1) + 500_000 * t
            frames[scene].append({"sample_token": tok, "timestamp": ts, "frame_index": t})
            ego[tok] = [500.0 + t, 1000.0, 0.0]
            results[tok] = []
            for k, (x0, y0, v) in enumerate(((510.0, 1002.0, 4.0), (520.0, 995.0, -2.0))):
                xyz = [x0 + v * 0.5 * t, y0, 1.0]
                scenes[scene].append(
                    {
                        "sample_token": tok,
                        "timestamp": ts,
                        "frame_index": t,
                        "translation": xyz,
                        "size": [1.9, 4.5, 1.6],
                        "rotation": _quat(0.0 if v > 0 else math.pi),
                        "velocity": [v, 0.0],
                        "tracking_id": f"{scene}-car{k}",
                        "tracking_name": "car",
                        "num_pts": 20,
                    }
                )
                noisy = [xyz[0] + rng.normal(0, 0.2), xyz[1] + rng.normal(0, 0.2), xyz[2]]
                results[tok].append(
                    {
                        "sample_token": tok,
                        "translation": noisy,
                        "size": [1.9, 4.5, 1.6],
                        "rotation": _quat(0.0 if v > 0 else math.pi),
                        "velocity": [v + rng.normal(0, 0.3), 0.0],
                        "detection_name": "car",
                        "detection_score": 0.9,
                        "attribute_name": "",
                    }
                )
            results[tok].append(
                {
                    "sample_token": tok,
                    "translation": [530.0 + 7 * t, 1010.0, 1.0],
                    "size": [0.6, 0.7, 1.8],
                    "rotation": _quat(0.0),
                    "velocity": [0.0, 0.0],
                    "detection_name": "pedestrian",
                    "detection_score": 0.3,
                    "attribute_name": "",
                }
            )
    det_path, gt_path = tmp_path / "det.json", tmp_path / "gt.json"
    det_path.write_text(json.dumps({"meta": META, "results": results}))
    gt_path.write_text(json.dumps({"scenes": scenes, "frames": frames, "ego_poses": ego}))
    return det_path, gt_path, tokens


def _check_submission(path: Path, tokens: list[str]) -> dict:
    sub = json.loads(path.read_text())
    assert sub["meta"] == META
    assert sorted(sub["results"]) == sorted(tokens)
    for tok, boxes in sub["results"].items():
        for b in boxes:
            assert b["sample_token"] == tok and isinstance(b["tracking_id"], str)
            assert b["tracking_name"] in ("car", "pedestrian") and 0 <= b["tracking_score"] <= 1
            assert len(b["translation"]) == 3 and len(b["size"]) == 3 and len(b["rotation"]) == 4
    return sub


def test_track_nuscenes_json_fallback_preset(tmp_path):
    det, gt, tokens = _nusc_pair(tmp_path)
    out = tmp_path / "out"
    proc = _run(
        TRACK, "data=nuscenes_json", f"data.detections={det}", f"data.gt={gt}", f"hydra.run.dir={out}"
    )
    assert proc.returncode == 0, proc.stderr
    sub = _check_submission(out / "results.json", tokens)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenes"] == 2 and summary["frames"] == 12
    # no train split given: the documented fallback preset, said so in the summary
    assert summary["covariance"]["source"] == "preset pt2020" and "fallback" in summary["covariance"]
    # the two cars of a scene are tracked with two ids that persist over the scene's last frames
    last = sub["results"]["scA-5"]
    cars = [b for b in last if b["tracking_name"] == "car"]
    assert len(cars) == 2 and len({b["tracking_id"] for b in cars}) == 2
    ids_a = {
        b["tracking_id"]
        for t in range(3, 6)
        for b in sub["results"][f"scA-{t}"]
        if b["tracking_name"] == "car"
    }
    assert len(ids_a) == 2


def test_track_nuscenes_json_estimated_on_train_files(tmp_path):
    det, gt, tokens = _nusc_pair(tmp_path)
    train_dir = tmp_path / "train"
    train_dir.mkdir()
    tdet, tgt, _ = _nusc_pair(train_dir, seed=1)
    out = tmp_path / "out"
    proc = _run(
        TRACK,
        "data=nuscenes_json",
        f"data.detections={det}",
        f"data.gt={gt}",
        f"data.train_detections={tdet}",
        f"data.train_gt={tgt}",
        "covariance.min_samples=2",
        f"hydra.run.dir={out}",
    )
    assert proc.returncode == 0, proc.stderr
    _check_submission(out / "results.json", tokens)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["covariance"]["source"].startswith("estimated on nuscenes_json")
    assert summary["covariance"]["counts"]["car"]["err"] == 24  # 2 scenes x 6 frames x 2 cars
    assert summary["covariance"]["counts"]["car"]["vel_err"] == 24


@pytest.mark.parametrize(
    "overrides, needle",
    [
        (
            ("data=nuscenes_json", "data.detections=/nonexistent/det.json", "data.gt=/nonexistent/gt.json"),
            "/nonexistent/det.json",
        ),
        (("data=nuscenes_json",), "data.detections"),
        (("data=kitti", "data.category=Tram"), "Tram"),
        (("data=kitti", "covariance=file", "covariance.path=/nonexistent/cov.yaml"), "/nonexistent/cov.yaml"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, overrides, needle):
    proc = _run(TRACK, *overrides, f"hydra.run.dir={tmp_path / 'out'}")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0]


# ---------------------------------------------------------------------------------------------
# config composition (no subprocess)


@pytest.mark.parametrize("tracker", ["mahalanobis", "centerpoint", "iou", "giou"])
@pytest.mark.parametrize("cov", ["pt2020", "estimate", "file"])
def test_every_config_composes(tracker, cov):
    from hydra import compose, initialize_config_dir

    from mmot_jax import covariance
    from mmot_jax.config import to_settings
    from mmot_jax.settings import TrackOutput
    from mmot_jax.types import Detections, tracker_config, tracker_params

    # covariance=file leaves its path mandatory (???): the typed settings need one
    path = ["covariance.path=cov.yaml"] if cov == "file" else []
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("track", overrides=[f"tracker={tracker}", f"covariance={cov}", "data=nuscenes_json",
                                          *path])
        est = compose("estimate_covariance")
    s, s_est = to_settings(cfg, output=TrackOutput), to_settings(est)
    assert s.covariance.source in ("preset", "estimate", "file") and s_est.covariance.source == "estimate"
    classes = ("car", "pedestrian", "bicycle")
    preset_cfg = compose_preset()
    params = tracker_params(covariance.preset(preset_cfg, classes), s.tracker)
    # the table is sized from the detections tracked (here: none, so the smallest size)
    assert s.tracker.capacity is None
    none = Detections(box=np.zeros((1, 2, 1, 7)), vel=np.zeros((1, 2, 1, 2)), score=np.zeros((1, 2, 1)),
                      label=np.zeros((1, 2, 1), np.int32), valid=np.zeros((1, 2, 1), bool),
                      frame_valid=np.ones((1, 2), bool))
    config = tracker_config(s.tracker, len(classes), none)
    assert config.capacity == 32
    assert config.distance in ("mahalanobis", "centre", "iou", "giou")
    assert config.matcher in ("greedy", "hungarian")
    assert params.centre_gate.shape == (3,) and np.isfinite(float(params.threshold))


def compose_preset():
    import yaml

    return yaml.safe_load((REPO / "conf" / "covariance" / "pt2020.yaml").read_text())


def test_capacity_overflow_warns_on_the_console(tmp_path):
    """Births that did not fit the track table are counted in summary.json AND said on the console."""
    out = tmp_path / "out"
    proc = _run(TRACK, "data=tiny", f"data.cache_dir={tmp_path / 'worlds'}", "tracker.capacity=2",
                f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    total = summary["overflow"]["total"]
    assert total > 0
    console = proc.stdout + proc.stderr
    assert f"capacity: {total} new tracks did not fit tracker.capacity=2" in console
    assert "Traceback" not in console
