"""KITTI 3D-MOT metrics speed: the three classes of KITTI val, all three IoU thresholds.

    JAX_PLATFORMS=cpu OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_kitti_metrics.py

Inputs: the AB3DMOT reference output for Car (../shared/reference/kitti_ab3dmot_results/Car_val, read
from files) and, for every class, the PointRCNN val detections as tracker output with one track per
detection (many more boxes and tracks than a tracker writes: a worst case for the evaluator).
Prints one JSON line {name, seconds, per_class, ...}: ``seconds`` is the warm time of the three
detection-as-track classes (parse from memory + IoU + all passes), ``cold_seconds`` the first call
(includes the one-off XLA compilation of the IoU kernel).
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

from mmot_jax.data.kitti import default_root, read_split
from mmot_jax.metrics import kitti

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "kitti_ab3dmot_results"
CLASSES = ("Car", "Pedestrian", "Cyclist")
# PointRCNN columns: frame, type_id, x1, y1, x2, y2, score, h, w, l, x, y, z, rot_y, alpha.
DET_COLUMNS = 15


def detections_as_tracks(root: Path, seqs: list[str], category: str) -> dict[str, kitti.SeqTracks]:
    """PointRCNN detections as tracker output, one track id per detection."""
    out = {}
    for seq in seqs:
        path = root / "detections" / "pointrcnn" / f"{category}_val" / f"{seq}.txt"
        table = np.loadtxt(path, delimiter=",", ndmin=2).reshape(-1, DET_COLUMNS)
        out[seq] = kitti.SeqTracks(
            frame=table[:, 0].astype(np.int64),
            track_id=np.arange(table.shape[0]),
            box2d=table[:, 2:6],
            hwl=table[:, 7:10],
            xyz=table[:, 10:13],
            rot_y=table[:, 13],
            score=table[:, 6],
            neighbour=np.zeros(table.shape[0], bool),
        )
    return out


def _timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


def main() -> None:
    root = default_root()
    seqs = read_split(root, "val")
    inputs = {c: detections_as_tracks(root, seqs, c) for c in CLASSES}
    _, cold = _timed(lambda: kitti.evaluate(inputs["Car"], root, seqs, "Car"))
    per_class, sAMOTA = {}, {}
    for category in CLASSES:
        metrics, per_class[category] = _timed(lambda c=category: kitti.evaluate(inputs[c], root, seqs, c))
        sAMOTA[category] = round(metrics["0.25"]["sAMOTA"], 2)
    reference, ref_seconds = _timed(lambda: kitti.evaluate(REFERENCE / "Car_val", root, seqs, "Car"))
    print(json.dumps({
        "name": "kitti_metrics_val_3_classes_3_thresholds",
        "seconds": round(sum(per_class.values()), 3),
        "per_class": {c: round(s, 3) for c, s in per_class.items()},
        "cold_seconds": round(cold, 3),
        "reference_car_files_seconds": round(ref_seconds, 3),
        "reference_car_sAMOTA_0.25": round(reference["0.25"]["sAMOTA"], 2),
        "detections_as_tracks_sAMOTA_0.25": sAMOTA,
        "boxes": {c: int(sum(t.frame.size for t in inputs[c].values())) for c in CLASSES},
        "sequences": len(seqs),
        "device": f"cpu ({platform.processor() or platform.machine()})",
    }))


if __name__ == "__main__":
    main()
