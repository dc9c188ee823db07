"""KITTI 2D HOTA / CLEAR / Identity: mmot_jax against TrackEval 1.3.0, side by side in one run.

    JAX_PLATFORMS=cpu OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_hota.py \
        [--results-car DIR --results-pedestrian DIR] [--repeats 3]

Inputs: the project tracker's KITTI val result files for Car and Pedestrian (made with
``experiments/track.py data=kitti data.split=val data.category=C`` in a temporary folder when not
given).  Both evaluators go from files to metrics for one class: TrackEval's ``Evaluator.evaluate``
(``tests/trackeval_scripts/kitti2d_reference.py`` in ``MMOT_TRACKEVAL_PYTHON``, default
``.venv-trackeval/bin/python``; its own timer, no import or file layout) and
``mmot_jax.metrics.kitti_hota.evaluate_2d``, cold (label files parsed) and warm (labels cached, the
result files parsed).  Each figure is the best of ``--repeats`` runs, taken alternately, as wall
time and as process CPU time (the steadier one on a shared machine: both evaluators are
single-threaded).  Prints one JSON line with the seconds, the ratios and the largest difference of
any figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mmot_jax.data.kitti import default_root
from mmot_jax.metrics import kitti_hota, kitti_rows

REPO = Path(__file__).resolve().parents[1]
REFERENCE_SCRIPT = REPO / "tests" / "trackeval_scripts" / "kitti2d_reference.py"
CATEGORIES = ("Car", "Pedestrian")


def trackeval_python() -> Path:
    return Path(os.environ.get("MMOT_TRACKEVAL_PYTHON", REPO / ".venv-trackeval" / "bin" / "python"))


def make_results(category: str, out: Path) -> Path:
    """Track KITTI val with the project's command; returns the results folder."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, str(REPO / "experiments" / "track.py"), "data=kitti", "data.split=val",
                    f"data.category={category}", f"hydra.run.dir={out}"], check=True, env=env, cwd=REPO,
                   capture_output=True)
    return out / "results"


def run_trackeval(cases: list[dict], work: Path) -> dict:
    cases_path, out_path = work / "cases.json", work / "ref.json"
    cases_path.write_text(json.dumps(cases))
    command = [str(trackeval_python()), str(REFERENCE_SCRIPT), str(cases_path), str(out_path)]
    subprocess.run(command, check=True)
    return json.loads(out_path.read_text())


def _timed(fn):
    """(result, (wall seconds, process CPU seconds))."""
    start, cpu = time.perf_counter(), time.process_time()
    result = fn()
    return result, (time.perf_counter() - start, time.process_time() - cpu)


def max_difference(ours: dict, theirs: dict) -> float:
    worst = 0.0
    for family in ("HOTA", "CLEAR", "Identity"):
        for key, value in theirs[family].items():
            a, b = np.asarray(ours[family][key], float), np.asarray(value, float)
            worst = max(worst, float(np.max(np.abs(a - b))) if a.size else 0.0)
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results-car")
    parser.add_argument("--results-pedestrian")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    root = default_root()
    seqmap = [[s, kitti_hota.num_frames(root, s)]
              for s in kitti_hota.kitti.resolve_sequences(root, "val")[1]]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        given = {"Car": args.results_car, "Pedestrian": args.results_pedestrian}
        results = {c: Path(given[c]) if given[c] else make_results(c, work / c) for c in CATEGORIES}
        cases = [{"name": c, "labels": str(root / "labels"), "results": str(results[c]), "seqmap": seqmap,
                  "classes": [c.lower()]} for c in CATEGORIES]
        # [wall, cpu] seconds per run
        theirs = {c: [] for c in CATEGORIES}
        cold = {c: [] for c in CATEGORIES}
        warm = {c: [] for c in CATEGORIES}
        ours = {}
        for _ in range(args.repeats):
            ref = run_trackeval(cases, work)
            for c in CATEGORIES:
                theirs[c].append((ref[c]["seconds"], ref[c]["cpu_seconds"]))
                kitti_rows._labels_cached.cache_clear()
                ours[c], seconds = _timed(lambda c=c: kitti_hota.evaluate_2d(results[c], root, "val", c))
                cold[c].append(seconds)
                warm[c].append(_timed(lambda c=c: kitti_hota.evaluate_2d(results[c], root, "val", c))[1])
        record = {"name": "kitti_hota2d_val", "device": f"cpu ({platform.processor() or platform.machine()})",
                  "cpu_count": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
                  "repeats": args.repeats}
        for c in CATEGORIES:
            t_ref, t_cold, t_warm = (np.min(np.asarray(t), axis=0) for t in (theirs[c], cold[c], warm[c]))
            record[c] = {
                "trackeval_seconds": round(t_ref[0], 3), "mmot_cold_seconds": round(t_cold[0], 4),
                "mmot_warm_seconds": round(t_warm[0], 4), "ratio_cold": round(t_ref[0] / t_cold[0], 1),
                "ratio_warm": round(t_ref[0] / t_warm[0], 1),
                "trackeval_cpu_seconds": round(t_ref[1], 3), "mmot_cold_cpu_seconds": round(t_cold[1], 4),
                "mmot_warm_cpu_seconds": round(t_warm[1], 4),
                "cpu_ratio_cold": round(t_ref[1] / t_cold[1], 1),
                "cpu_ratio_warm": round(t_ref[1] / t_warm[1], 1),
                "max_abs_difference": max_difference(ours[c], ref[c]["classes"][c.lower()]),
                "summary": {k: round(v, 3) for k, v in ours[c]["summary"].items()},
            }
    print(json.dumps(record))


if __name__ == "__main__":
    main()
