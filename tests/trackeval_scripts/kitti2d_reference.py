"""Reference tracking metrics computed by TrackEval's own code (run in .venv-trackeval).

Usage: python kitti2d_reference.py CASES.json OUT.json

CASES.json: a list of cases of two kinds.
* KITTI 2D boxes: {"name", "labels": folder of <seq>.txt KITTI label files, "results": folder of
  <seq>.txt tracker files (a sequence without one is given an empty file), "seqmap":
  [[seq, num_frames], ...], "classes": ["car", "pedestrian"]}.  The case's files are laid out as
  TrackEval's ``Kitti2DBox`` dataset expects (``gt/label_02/<seq>.txt``,
  ``gt/evaluate_tracking.seqmap.val``, ``trackers/<name>/data/<seq>.txt``) and
  ``trackeval.Evaluator.evaluate`` runs HOTA, CLEAR and Identity on them.
* Preprocessed data: {"name", "kind": "metrics", "sequences": [{"num_gt_ids", "num_tracker_ids",
  "gt_ids": [[id, ...] per frame], "tracker_ids": [...], "similarity": [[[row], ...] per frame]}]}.
  Each sequence goes through the metrics' ``eval_sequence`` and the results through their
  ``combine_sequences`` (what the Evaluator does after a dataset's preprocessing); an optional
  "threshold" is CLEAR's and Identity's THRESHOLD (default 0.5).
OUT.json: {name: {"classes": {cls: {"HOTA": {...}, "CLEAR": {...}, "Identity": {...}}}, "seconds"}}
(a "metrics" case has the one class "all") with the combined-sequence results at full precision
(arrays over alpha as lists), or {name: {"error": "..."}}.  ``seconds`` is the wall time of the
evaluation alone (no import, no file layout), ``cpu_seconds`` its process CPU time (KITTI cases).

Everything is TrackEval's, unmodified.
"""

import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np
import trackeval

TRACKER = "mmot"
SPLIT = "val"


def _layout(case, work):
    gt = os.path.join(work, "gt")
    data = os.path.join(work, "trackers", TRACKER, "data")
    os.makedirs(os.path.join(gt, "label_02"))
    os.makedirs(data)
    lines = []
    for seq, num_frames in case["seqmap"]:
        name = seq + ".txt"
        shutil.copyfile(os.path.join(case["labels"], name), os.path.join(gt, "label_02", name))
        src = os.path.join(case["results"], seq + ".txt")
        dst = os.path.join(data, seq + ".txt")
        if os.path.isfile(src):
            shutil.copyfile(src, dst)
        else:
            open(dst, "w").close()
        lines.append(f"{seq} empty 000000 {int(num_frames):06d}")
    with open(os.path.join(gt, "evaluate_tracking.seqmap." + SPLIT), "w") as f:
        f.write("\n".join(lines) + "\n")
    return gt, os.path.join(work, "trackers")


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def run_case(case):
    with tempfile.TemporaryDirectory() as work:
        gt, trackers = _layout(case, work)
        eval_config = trackeval.Evaluator.get_default_eval_config()
        eval_config.update({
            "USE_PARALLEL": False, "PRINT_RESULTS": False, "PRINT_CONFIG": False, "TIME_PROGRESS": False,
            "OUTPUT_SUMMARY": False, "OUTPUT_DETAILED": False, "PLOT_CURVES": False, "LOG_ON_ERROR": None,
        })
        dataset_config = trackeval.datasets.Kitti2DBox.get_default_dataset_config()
        dataset_config.update({
            "GT_FOLDER": gt, "TRACKERS_FOLDER": trackers, "TRACKERS_TO_EVAL": [TRACKER],
            "CLASSES_TO_EVAL": list(case["classes"]), "SPLIT_TO_EVAL": SPLIT, "PRINT_CONFIG": False,
            "OUTPUT_FOLDER": os.path.join(work, "out"),
        })
        metrics = _metrics()
        with contextlib.redirect_stdout(io.StringIO()):
            dataset = trackeval.datasets.Kitti2DBox(dataset_config)
            evaluator = trackeval.Evaluator(eval_config)
            start, cpu_start = time.perf_counter(), time.process_time()
            res, msg = evaluator.evaluate([dataset], metrics)
            seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    status = msg["Kitti2DBox"][TRACKER]
    if status != "Success":
        return {"error": status}
    combined = res["Kitti2DBox"][TRACKER]["COMBINED_SEQ"]
    classes = {
        cls: {metric: {k: _plain(v) for k, v in combined[cls][metric].items()}
              for metric in ("HOTA", "CLEAR", "Identity")}
        for cls in case["classes"]
    }
    return {"classes": classes, "seconds": seconds, "cpu_seconds": cpu_seconds}


def _metrics(threshold=0.5):
    config = {"THRESHOLD": threshold, "PRINT_CONFIG": False}
    return [trackeval.metrics.HOTA(), trackeval.metrics.CLEAR(config), trackeval.metrics.Identity(config)]


def run_metrics_case(case):
    metrics = _metrics(case.get("threshold", 0.5))
    per_seq = {}
    start = time.perf_counter()
    for i, seq in enumerate(case["sequences"]):
        gt_ids = [np.asarray(ids, int) for ids in seq["gt_ids"]]
        tracker_ids = [np.asarray(ids, int) for ids in seq["tracker_ids"]]
        sims = [np.asarray(sim, float).reshape(len(g), len(t))
                for sim, g, t in zip(seq["similarity"], gt_ids, tracker_ids, strict=True)]
        data = {
            "num_timesteps": len(gt_ids), "gt_ids": gt_ids, "tracker_ids": tracker_ids,
            "similarity_scores": sims, "num_gt_ids": seq["num_gt_ids"],
            "num_tracker_ids": seq["num_tracker_ids"], "num_gt_dets": sum(len(g) for g in gt_ids),
            "num_tracker_dets": sum(len(t) for t in tracker_ids), "seq": str(i),
        }
        per_seq[str(i)] = {m.get_name(): m.eval_sequence(data) for m in metrics}
    combined = {m.get_name(): m.combine_sequences({k: v[m.get_name()] for k, v in per_seq.items()})
                for m in metrics}
    seconds = time.perf_counter() - start
    plain = {name: {k: _plain(v) for k, v in res.items()} for name, res in combined.items()}
    return {"classes": {"all": plain}, "seconds": seconds}


def main(cases_path, out_path):
    with open(cases_path) as f:
        cases = json.load(f)
    out = {}
    for case in cases:
        try:
            run = run_metrics_case if case.get("kind") == "metrics" else run_case
            out[case["name"]] = run(case)
        except Exception as err:  # noqa: BLE001 - the reference's failure is a result to compare
            out[case["name"]] = {"error": f"{type(err).__name__}: {err}"}
    with open(out_path, "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
