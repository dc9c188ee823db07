"""Benchmark: mmot_jax nuScenes tracking metrics vs nuscenes-devkit 1.2.0 on a val-sized case.

A synthetic val-sized case (default 150 scenes x ~40 frames, ~40 GT boxes per frame, noisy
predictions with misses, id switches, fragments and low-score false positives; the generator of
tests/test_metrics_nuscenes.py) is evaluated by ``mmot_jax.metrics.nuscenes.evaluate`` (parsing and
pre-processing included). The devkit's full run on such a case takes over an hour, so it is timed on
the first ``--devkit-scenes`` scenes (its own pre-processing + TrackingEval.evaluate, import excluded)
and extrapolated linearly in the number of GT boxes; ours is also timed on that subset for a
same-data ratio, and the subset metrics are compared.

Prints one JSON line: {name, rate, compile_s, reference, ratio, ...}; ``rate`` is scene-frames/s of
ours on the full case, ``reference`` the extrapolated devkit seconds, ``ratio`` = reference / ours
(wall; ``ratio_cpu`` on process CPU time, steadier on a shared machine); ``sweep_point_s`` is one
evaluation in sweep mode (``prepare_gt`` once, predictions as arrays through ``evaluate_arrays``).
Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_nuscenes_metrics.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_metrics_nuscenes import REFERENCE_SCRIPT, _as_arrays, deviations, make_case  # noqa: E402

from mmot_jax.metrics.nuscenes import evaluate, evaluate_arrays, prepare_gt  # noqa: E402

SEED = 2021


def subset(pred: dict, gt: dict, num_scenes: int) -> tuple[dict, dict]:
    """The first ``num_scenes`` scenes of a case (GT and the predictions of their samples)."""
    scenes = list(gt["frames"])[:num_scenes]
    tokens = {fr["sample_token"] for s in scenes for fr in gt["frames"][s]}
    sub_gt = {"scenes": {s: gt["scenes"].get(s, []) for s in scenes},
              "frames": {s: gt["frames"][s] for s in scenes},
              "ego_poses": {t: gt["ego_poses"][t] for t in tokens}}
    sub_pred = {"meta": pred["meta"], "results": {t: pred["results"][t] for t in tokens}}
    return sub_pred, sub_gt


def time_ours(pred: dict, gt: dict, repeat: int) -> tuple[float, float, float, dict]:
    """(first-call wall s, best steady wall s, best steady CPU s, metrics JSON).

    NumPy code has no compilation; the first call only pays imports and caches.
    """
    start = time.perf_counter()
    out = evaluate(pred, gt).to_json()
    first = time.perf_counter() - start
    best, best_cpu = first, float("inf")
    for _ in range(repeat):
        start, cpu = time.perf_counter(), time.process_time()
        evaluate(pred, gt)
        best = min(best, time.perf_counter() - start)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    return first, best, best_cpu, out


def time_sweep_point(pred: dict, gt: dict, repeat: int) -> tuple[float, float]:
    """Sweep mode: GT prepared once, predictions as arrays. (best wall s, best CPU s) per evaluation."""
    for boxes in pred["results"].values():
        for box in boxes:
            box.pop("num_pts", None)  # arrays carry no num_pts
    prepared = prepare_gt(gt)
    arrays = _as_arrays(pred, prepared)
    best, best_cpu = float("inf"), float("inf")
    for _ in range(max(repeat, 1)):
        start, cpu = time.perf_counter(), time.process_time()
        evaluate_arrays(prepared, *arrays)
        best = min(best, time.perf_counter() - start)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    return best, best_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--objects", type=int, default=110, help="GT objects per scene (~40 GT/frame)")
    parser.add_argument("--noise", type=float, default=0.6)
    parser.add_argument("--devkit-scenes", type=int, default=5, help="0 skips the devkit")
    parser.add_argument("--repeat", type=int, default=2)
    default_devkit = os.environ.get("MMOT_NUSC_PYTHON", str(REPO / ".venv-nusc" / "bin" / "python"))
    parser.add_argument("--devkit-python", default=default_devkit)
    args = parser.parse_args()

    pred, gt = make_case(SEED, args.scenes, args.frames, args.objects, args.noise)
    n_gt = sum(len(b) for b in gt["scenes"].values())
    n_pred = sum(len(b) for b in pred["results"].values())
    scene_frames = sum(len(f) for f in gt["frames"].values())
    first, steady, steady_cpu, _ = time_ours(pred, gt, args.repeat)
    record = {"name": "nuscenes_metrics", "device": "cpu", "rate": scene_frames / steady,
              "compile_s": max(first - steady, 0.0), "ours_s": steady, "ours_cpu_s": steady_cpu,
              "scenes": args.scenes,
              "scene_frames": scene_frames, "gt_boxes": n_gt, "pred_boxes": n_pred,
              "gt_per_frame": n_gt / scene_frames}
    record["sweep_point_s"], record["sweep_point_cpu_s"] = time_sweep_point(pred, gt, args.repeat)
    if args.devkit_scenes > 0:
        sub_pred, sub_gt = subset(pred, gt, args.devkit_scenes)
        sub_gt_boxes = sum(len(b) for b in sub_gt["scenes"].values())
        _, sub_ours, sub_ours_cpu, sub_metrics = time_ours(sub_pred, sub_gt, args.repeat)
        with tempfile.TemporaryDirectory() as tmp:
            cases, out = Path(tmp) / "cases.json", Path(tmp) / "out.json"
            cases.write_text(json.dumps([{"name": "subset", "pred": sub_pred, "gt": sub_gt}]))
            subprocess.run([args.devkit_python, str(REFERENCE_SCRIPT), str(cases), str(out)], check=True)
            ref = json.loads(out.read_text())["subset"]
        devkit_sub, devkit_sub_cpu = ref["seconds"], ref["cpu_seconds"]
        scale = n_gt / sub_gt_boxes
        reference = devkit_sub * scale
        record.update({
            "reference": reference, "reference_kind": "devkit wall s extrapolated linearly in GT boxes",
            "ratio": reference / steady, "reference_cpu_s": devkit_sub_cpu * scale,
            "ratio_cpu": devkit_sub_cpu * scale / steady_cpu, "devkit_subset_s": devkit_sub,
            "devkit_subset_cpu_s": devkit_sub_cpu, "devkit_subset_scenes": args.devkit_scenes,
            "devkit_subset_gt_boxes": sub_gt_boxes, "ours_subset_s": sub_ours,
            "ours_subset_cpu_s": sub_ours_cpu,
            "subset_ratio": devkit_sub / sub_ours, "subset_ratio_cpu": devkit_sub_cpu / sub_ours_cpu,
            "subset_max_deviation": max(deviations(sub_metrics, ref).values()),
        })
    print(json.dumps(record))


if __name__ == "__main__":
    main()
