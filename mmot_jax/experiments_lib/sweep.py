"""The ``sweep`` command (experiments/sweep.py): track + evaluate a parameter grid, or summarise a multirun.

``run_grid_command``: load the tracked split and covariances, build the tracker (baseline, or the
learned modules: trained first unless ``model.checkpoint`` is set), run the grid in one compiled call
(:mod:`.sweep_grid`), optionally the same points one by one (timing and equality check), evaluate
every point and write the report (:mod:`.sweep_report`). ``run_summarize_command`` collects the
per-job reports of a Hydra multirun into one table and heatmap.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mmot_jax import covariance_source, datasets, figures, runner
from mmot_jax.config import Settings, as_dict
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib import learned
from mmot_jax.experiments_lib import sweep_grid as grid_lib
from mmot_jax.experiments_lib import sweep_report as report_lib
from mmot_jax.metrics import nuscenes as nusc_metrics
from mmot_jax.nn import pair_lists
from mmot_jax.settings import TrainOutput
from mmot_jax.types import tracker_config, tracker_params


def _learned_inputs(s: Settings, ds: datasets.Dataset, out_dir: Path, config: Any,
                    extremes: dict | None = None) -> tuple[Any, dict]:
    """Train (or load ``model.checkpoint``) the learned modules: (their tracker inputs, info)."""
    info: dict = {}
    model = s.model
    if not model.checkpoint:
        train_dir = out_dir / s.sweep.train_dir
        train_s = s.replace(output=TrainOutput(checkpoints=s.output.checkpoints, metrics=s.output.metrics))
        metrics = learned.run_train(train_s, train_dir)
        model = type(model)(**{**as_dict(model), "checkpoint": metrics["checkpoints"]})
        info["train"] = {"dir": str(train_dir), "timing_s": metrics["timing_s"], "margins": {
            k: metrics["train"][k] for k in ("c_contr", "c_pos", "c_neg")}}
    # the track command's loader: the switches, then the data-sufficiency guard (a module trained from
    # too few positives is not used; one warning line; the record goes into the sweep summary)
    loaded = learned.load_model(model)
    info["data_guard"] = loaded.meta["tracking_guard"]
    info["checkpoint"] = str(model.checkpoint)
    request = learned.pair_request(s, **(extremes or {}))  # the pair list holds every grid point
    return learned.tracker_inputs(loaded, s.data, ds, config, request), info


def _equality(outputs: Any, singles: list, atol: float) -> dict:
    take = grid_lib.take_point
    checks = [grid_lib.compare_outputs(take(outputs, g), o, atol) for g, o in enumerate(singles)]
    return {
        "equal": all(c["equal"] for c in checks),
        "decisions_identical": all(c["decisions_identical"] for c in checks),
        "mismatched_points": [g for g, c in enumerate(checks) if not c["equal"]],
        "max_abs_diff": {n: max(c["max_abs_diff"][n] for c in checks) for n in grid_lib.CONTINUOUS_LEAVES},
        "atol": atol,
    }


def run_grid_command(
    s: Settings, out_dir: str | Path, job_overrides: Mapping[str, Any] | None = None
) -> dict:
    """``experiments/sweep.py`` with ``sweep.mode=grid``: track + evaluate a parameter grid, report the best.

    Args:
      s: settings of conf/sweep.yaml (data, tracker, covariance, model, train, pairs, run, sweep;
        output: SweepOutput; job: SweepJob).
      out_dir: the run dir; receives sweep.json, the tables and the figure.
      job_overrides: the Hydra job's overrides (multirun choices), recorded for the summary step.
    Returns:
      The report dict written to ``sweep.json``.
    """
    out_dir = Path(out_dir)
    sweep = s.sweep
    t0 = time.perf_counter()
    gt_file = datasets.gt_path(s.data)
    ds = datasets.load_data(s.data)
    if not ds.metas:
        raise InputError(f"{ds.split}: no scenes to sweep over")
    cov, cov_info = covariance_source.resolve(s.covariance, s.data, ds.classes)
    grid = grid_lib.make_grid(sweep.axes)
    extremes = grid_lib.capacity_extremes(grid, s.tracker)
    config = tracker_config(s.tracker, len(ds.classes), ds.dets, **extremes, cov=cov)
    base = tracker_params(cov, s.tracker)
    learned_info: dict = {}
    if sweep.learned:
        inputs, learned_info = _learned_inputs(s, ds, out_dir, config, extremes)
    else:
        inputs = runner.baseline_inputs(config)
    points = grid.points()
    stacked = grid_lib.stack_params(base, grid)
    load_s = time.perf_counter() - t0
    outputs, sweep_timing = grid_lib.run_grid(inputs, stacked, ds.dets, s.run, sweep.chunk_size)
    timing: dict[str, Any] = {"load_s": load_s, "grid": sweep_timing}
    equality = None
    if sweep.pointwise:
        singles = [grid_lib.point_params(base, p) for p in points]
        singles, loop_timing = grid_lib.run_pointwise(inputs, singles, ds.dets, s.run)
        timing["pointwise"] = loop_timing
        run_s = sweep_timing["run_s"]
        timing["speedup_run"] = loop_timing["run_s"] / run_s if run_s > 0 else math.inf
        equality = _equality(outputs, singles, sweep.equality_atol)
    prepared = nusc_metrics.prepare_gt(nusc_metrics.read_json(gt_file, "GT"))
    t1 = time.perf_counter()
    records, _ = report_lib.evaluate_grid(lambda g: grid_lib.take_point(outputs, g), grid.size, ds.metas,
                                          prepared, ds.classes, progress=s.job.progress)
    timing["evaluate_s"] = time.perf_counter() - t1
    timing["evaluate_s_per_point"] = timing["evaluate_s"] / grid.size
    shape = np.asarray(ds.dets.box).shape
    layout = s.run.grid_layout
    report = {
        "dataset": ds.name, "split": ds.split, "num_scenes": len(ds.metas), "classes": list(ds.classes),
        "padded_shape": {"S": shape[0], "T": shape[1], "N": shape[2], "M": config.capacity},
        "tracker": {"distance": config.distance, "matcher": config.matcher, "batch_mode": s.run.batch_mode,
                    "learned": sweep.learned},
        "covariance": cov_info.get("source"),
        "grid": {"names": list(grid.names), "values": [v.tolist() for v in grid.values], "size": grid.size,
                 "layout": layout, "chunk_size": sweep.chunk_size if layout == "points" else None,
                 "lanes": s.run.grid_lanes if layout == "items" else None},
        "points": [{"point": p, **r} for p, r in zip(points, records, strict=True)],
        "best": report_lib.best_points(points, records, ds.classes),
        "timing_s": timing,
        "equal_to_pointwise": equality,
        "overflow": int(np.asarray(outputs.overflow).sum()),
        "pair_overflow": pair_lists.overflow_total(outputs),  # None: no pair list (baseline, dense)
        "device": runner.device_name(),
        "job": {"overrides": dict(job_overrides or {})},
        **learned_info,
    }
    style = figures.style_from(s.output.style)
    files = report_lib.write_report(out_dir, report, grid, records, ds.classes, s.output.files,
                                    s.output.decimals, style)
    return json.loads(Path(files["json"]).read_text())  # as written (JSON types)


def run_summarize_command(s: Settings, out_dir: str | Path) -> dict:
    """``sweep=summarize sweep.dir=MULTIRUN_DIR``: collect the jobs' sweep.json into a table + heatmap."""
    if not s.sweep.dir:
        raise InputError("sweep.dir is required: the multirun folder "
                         "(e.g. sweep.dir=multirun/2026-01-01/00-00-00)")
    reports = report_lib.load_job_reports(s.sweep.dir, s.output.files["json"])
    summary = report_lib.summarize_multirun(reports, s.sweep.job_key, s.sweep.metric)
    style = figures.style_from(s.output.style)
    files = report_lib.write_summary(out_dir, summary, s.output.summary_files, s.output.decimals, style)
    return {**summary, "files": files}
