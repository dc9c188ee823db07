"""The evaluate command end to end (subprocess): the KITTI reference vector and bad paths."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO.parent / "shared" / "reference" / "kitti_ab3dmot_results" / "Car_val"
# Published scores (../shared/reference/kitti_ab3dmot_results/README.md).
_COLUMNS = ("sAMOTA", "AMOTA", "AMOTP", "MOTA", "MOTP", "IDS", "FRAG", "FP", "FN")
_TABLE = {
    "0.25": (93.16, 45.41, 77.36, 86.05, 78.45, 0, 14, 368, 801),
    "0.5": (90.29, 42.73, 75.59, 83.90, 78.97, 0, 50, 478, 871),
    "0.7": (69.69, 27.25, 66.99, 57.36, 82.40, 0, 158, 965, 2608),
}
OFFICIAL = {thr: dict(zip(_COLUMNS, row, strict=True)) for thr, row in _TABLE.items()}
TIMEOUT_S = 300


def _run(args: list[str], kitti_root: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "OPENBLAS_NUM_THREADS": "1"}
    if kitti_root is not None:
        env["MMOT_KITTI_ROOT"] = str(kitti_root)
    return subprocess.run(
        [sys.executable, str(REPO / "experiments" / "evaluate.py"), *args],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT_S,
    )


def test_kitti_reference_vector(kitti_dir, tmp_path):
    if not REFERENCE.is_dir():
        pytest.skip(f"reference results not found at {REFERENCE}")
    out = tmp_path / "out"
    proc = _run(
        ["data=kitti", "data.split=val", "data.category=Car", f"results_dir={REFERENCE}",
         f"hydra.run.dir={out}"],
        kitti_dir,
    )
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics) == sorted([*OFFICIAL, "dropped"])
    # the reference files hold Car rows only: nothing of theirs is left out, only other label types
    assert all("/labels/" in f for f in metrics["dropped"]), metrics["dropped"]
    for thr, expected in OFFICIAL.items():
        for name, value in expected.items():
            if isinstance(value, int):
                assert metrics[thr][name] == value, (thr, name)
            else:
                assert abs(metrics[thr][name] - value) <= 0.01, (thr, name)
            assert 0.0 <= metrics[thr]["sAMOTA"] <= 100.0
    assert "sAMOTA" in proc.stdout  # the printed table


def test_missing_results_dir_is_one_clean_error(kitti_dir, tmp_path):
    args = ["data=kitti", f"results_dir={tmp_path / 'nope'}", f"hydra.run.dir={tmp_path / 'out'}"]
    proc = _run(args, kitti_dir)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "results folder not found" in proc.stderr
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_missing_results_argument(kitti_dir, tmp_path):
    proc = _run(["data=kitti", f"hydra.run.dir={tmp_path / 'out'}"], kitti_dir)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "results_dir" in proc.stderr


def test_bad_result_file_is_one_clean_error(kitti_dir, tmp_path):
    res = tmp_path / "res"
    res.mkdir()
    (res / "0001.txt").write_text("0 1 Car 0 0 0 1 2 3 4 1.5 1.6 4.0 0.0 1.5 20.0 0.0\n")  # 17 columns
    proc = _run(["data=kitti", f"results_dir={res}", f"hydra.run.dir={tmp_path / 'out'}"], kitti_dir)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "0001.txt: line 1" in proc.stderr


def test_nuscenes_missing_files_are_clean_errors(tmp_path):
    proc = _run(
        ["data=nuscenes_json", f"data.gt={tmp_path / 'gt.json'}", f"results={tmp_path / 'pred.json'}",
         f"hydra.run.dir={tmp_path / 'out'}"]
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "file not found" in proc.stderr


def _nuscenes_case() -> tuple[dict, dict]:
    """One scene, four frames, one car tracked perfectly (project GT JSON + submission)."""
    tokens = [f"s{i}" for i in range(4)]
    gt_boxes, results = [], {}
    for i, tok in enumerate(tokens):
        box = {
            "sample_token": tok, "translation": [10.0 + i, 5.0, 1.0], "size": [1.8, 4.5, 1.6],
            "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [2.0, 0.0], "tracking_id": "car-1",
            "tracking_name": "car", "num_pts": 10,
        }
        gt_boxes.append(box)
        pred = {k: v for k, v in box.items() if k != "num_pts"}
        results[tok] = [{**pred, "tracking_id": "7", "tracking_score": 0.9}]
    gt = {
        "scenes": {"scene-1": gt_boxes},
        "frames": {"scene-1": [{"sample_token": t, "timestamp": 500_000 * i, "frame_index": i}
                               for i, t in enumerate(tokens)]},
        "ego_poses": {t: [0.0, 0.0, 0.0] for t in tokens},
    }
    meta = dict(use_camera=False, use_lidar=True, use_radar=False, use_map=False, use_external=False)
    return {"meta": meta, "results": results}, gt


def test_nuscenes_branch_writes_the_library_table(tmp_path):
    nuscenes = pytest.importorskip("mmot_jax.metrics.nuscenes")
    pred, gt = _nuscenes_case()
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    out = tmp_path / "out"
    proc = _run(["data=nuscenes_json", f"data.gt={tmp_path / 'gt.json'}", f"results={tmp_path / 'pred.json'}",
                 f"hydra.run.dir={out}"])
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == json.loads(json.dumps(nuscenes.evaluate(pred, gt).to_json()))
    assert set(metrics) == {"overall", "per_class"}
    assert metrics["per_class"]["car"]["ids"] == 0


HOTA_KEYS = {"HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA",
             "MOTA", "MOTP", "IDSW", "IDF1"}


def test_kitti_hota_metrics_keys(kitti_dir, tmp_path):
    if not REFERENCE.is_dir():
        pytest.skip(f"reference results not found at {REFERENCE}")
    out = tmp_path / "out"
    proc = _run(
        ["data=kitti", "data.split=val", "data.category=Car", f"results_dir={REFERENCE}",
         "metrics=[clear3d,hota2d,hota3d]", f"hydra.run.dir={out}"],
        kitti_dir,
    )
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics) == sorted([*OFFICIAL, "dropped", "hota2d", "hota3d"])
    for name in ("hota2d", "hota3d"):
        assert set(metrics[name]) == HOTA_KEYS
        assert isinstance(metrics[name]["IDSW"], int)
        assert all(0.0 < metrics[name][k] <= 100.0 for k in HOTA_KEYS - {"IDSW", "MOTA"})
    assert metrics["0.25"]["MOTA"] == pytest.approx(OFFICIAL["0.25"]["MOTA"], abs=0.01)  # clear3d unchanged
    assert "hota2d (2D boxes" in proc.stdout and "hota3d (3D IoU variant" in proc.stdout


@pytest.mark.parametrize("args,message", [
    (["metrics=[hota4d]"], "metrics=['hota4d']"),
    (["metrics=[hota2d]", "data.category=Cyclist"], "Kitti2DBox"),
])
def test_kitti_hota_bad_arguments(kitti_dir, tmp_path, args, message):
    res = tmp_path / "res"
    res.mkdir()
    proc = _run(["data=kitti", f"results_dir={res}", *args, f"hydra.run.dir={tmp_path / 'out'}"], kitti_dir)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and message in proc.stderr
