"""Reference KITTI 2D-box tracking metrics computed by TrackEval's own code (run in .venv-trackeval).

Usage: python kitti2d_reference.py CASES.json OUT.json

CASES.json: [{"name", "labels": folder of <seq>.txt KITTI label files, "results": folder of <seq>.txt
tracker files (a sequence without one is given an empty file), "seqmap": [[seq, num_frames], ...],
"classes": ["car", "pedestrian"]}, ...].
OUT.json: {name: {"classes": {cls: {"HOTA": {...}, "CLEAR": {...}, "Identity": {...}}}, "seconds"}}
with the combined-sequence results at full precision (arrays over alpha as lists), or
{name: {"error": "..."}}.

Everything is TrackEval's, unmodified: the case's files are laid out as its ``Kitti2DBox`` dataset
expects (``gt/label_02/<seq>.txt``, ``gt/evaluate_tracking.seqmap.val``,
``trackers/<name>/data/<seq>.txt``) and ``trackeval.Evaluator.evaluate`` runs HOTA, CLEAR and
Identity on them. ``seconds`` is the wall time of that call alone (no import, no file layout).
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
        metrics = [trackeval.metrics.HOTA(), trackeval.metrics.CLEAR({"PRINT_CONFIG": False}),
                   trackeval.metrics.Identity({"PRINT_CONFIG": False})]
        with contextlib.redirect_stdout(io.StringIO()):
            dataset = trackeval.datasets.Kitti2DBox(dataset_config)
            evaluator = trackeval.Evaluator(eval_config)
            start = time.perf_counter()
            res, msg = evaluator.evaluate([dataset], metrics)
            seconds = time.perf_counter() - start
    status = msg["Kitti2DBox"][TRACKER]
    if status != "Success":
        return {"error": status}
    combined = res["Kitti2DBox"][TRACKER]["COMBINED_SEQ"]
    classes = {
        cls: {metric: {k: _plain(v) for k, v in combined[cls][metric].items()}
              for metric in ("HOTA", "CLEAR", "Identity")}
        for cls in case["classes"]
    }
    return {"classes": classes, "seconds": seconds}


def main(cases_path, out_path):
    with open(cases_path) as f:
        cases = json.load(f)
    out = {}
    for case in cases:
        try:
            out[case["name"]] = run_case(case)
        except Exception as err:  # noqa: BLE001 - the reference's failure is a result to compare
            out[case["name"]] = {"error": f"{type(err).__name__}: {err}"}
    with open(out_path, "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
