"""The ``track`` and ``estimate_covariance`` commands (experiments/track.py, estimate_covariance.py).

load data -> covariances (preset, file, or estimated on the same dataset's train split) -> tracker
params -> one compiled call over the whole padded batch (baseline, or the learned modules of
``model.checkpoint``) -> results in the dataset's own format + ``summary.json``.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from mmot_jax import compile_cache, covariance_learn, covariance_source, datasets, runner
from mmot_jax import covariance as cov_lib
from mmot_jax import settings as st
from mmot_jax.config import Settings
from mmot_jax.data.report import report_inputs
from mmot_jax.errors import InputError
from mmot_jax.io import atomic_write_json
from mmot_jax.types import SceneMeta, TrackOutputs, tracker_config, tracker_params

logger = logging.getLogger(__name__)


def overflow_summary(outputs: TrackOutputs, metas: list[SceneMeta], field: str = "overflow") -> dict:
    """What did not fit, per frame ``outputs.<field>`` [S, T] (births that did not fit the track table,
    or with ``pair_overflow`` the candidate pairs that did not fit the pair budget): total, frames with
    any, and per scene."""
    counts = np.asarray(getattr(outputs, field))
    per_scene = counts.sum(axis=1)
    return {
        "total": int(per_scene.sum()),
        "frames": int((counts > 0).sum()),
        "per_scene": {m.name: int(n) for m, n in zip(metas, per_scene, strict=True) if n},
    }


def run_track(s: Settings, out_dir: str | Path) -> dict:
    """The ``track`` command: load, covariances, one compiled tracking call, write results + summary.

    Args:
      s: settings of conf/track.yaml (data, tracker, covariance, model, run; output: TrackOutput).
      out_dir: folder receiving the results, ``summary.json`` and the covariances used.
    Returns:
      The summary dict (also written to ``out_dir/<output.summary>``).
    """
    out_dir = Path(out_dir)
    cache_window = compile_cache.window()
    t_load = time.perf_counter()
    ds = datasets.load_data(s.data)
    if not ds.metas:
        raise InputError(f"{ds.split}: no scenes to track")
    inputs_report = report_inputs(ds.dets, ds.gts, ds.metas)  # per-scene counts; drops and empty files said
    cov, cov_info = covariance_source.resolve(s.covariance, s.data, ds.classes)
    load_s = time.perf_counter() - t_load
    config = tracker_config(s.tracker, len(ds.classes), ds.dets, cov=cov)
    params = tracker_params(cov, s.tracker)
    model, inputs = None, runner.baseline_inputs(config)
    if s.model is not None and s.model.checkpoint:
        # flax, optax and orbax come with the learned modules: a baseline run never imports them
        from mmot_jax.experiments_lib import learned

        model = learned.sized_for_data(learned.load_model(s.model), learned.pair_request(s), ds, config)
        inputs = learned.tracker_inputs(model, s.data, ds, config)
    outputs, timing = runner.track(params, ds.dets, config, inputs, s.run)
    written = datasets.write_outputs(ds, outputs, out_dir)
    overflow = overflow_summary(outputs, ds.metas)
    if overflow["total"]:
        logger.warning("capacity: %d new tracks did not fit tracker.capacity=%d (in %d frames; summary.json "
                       "'overflow' lists the scenes): raise tracker.capacity", overflow["total"],
                       config.capacity, overflow["frames"])
    pair_overflow = None
    if outputs.pair_overflow is not None:
        pair_overflow = overflow_summary(outputs, ds.metas, "pair_overflow")
    if pair_overflow and pair_overflow["total"]:
        logger.warning("model.pair_budget: %d candidate pairs did not fit the %d per frame (in %d frames; "
                       "summary.json 'learned.pair_list'): raise model.pair_budget or leave it null",
                       pair_overflow["total"], model.pairs.budget, pair_overflow["frames"])
    if s.output.covariance:
        cov_lib.write_file(out_dir / s.output.covariance, cov, name="used",
                           description=f"covariances used: {cov.source}")
    frames = int(sum(m.num_frames for m in ds.metas))
    shape = np.asarray(ds.dets.box).shape
    run_s = timing["run_s"]
    summary = {
        "dataset": ds.name,
        "split": ds.split,
        "category": ds.extra.get("category"),
        "num_scenes": len(ds.metas),
        "scenes": [m.name for m in ds.metas],
        "classes": list(ds.classes),
        "frames": frames,
        "padded_shape": {"S": shape[0], "T": shape[1], "N": shape[2], "M": config.capacity},
        "compile_s": timing["compile_s"],
        "program_cache": timing.get("program_cache"),
        "lanes": timing.get("lanes"),  # K when the scenes ran packed into K lanes (run.pack_lanes)
        "run_s": run_s,
        "frames_per_s": frames / run_s if run_s > 0 else math.inf,
        "padded_scene_frames_per_s": shape[0] * shape[1] / run_s if run_s > 0 else math.inf,
        "load_and_covariance_s": load_s,
        "device": runner.device_name(),
        "overflow": overflow,
        "reported_boxes": int(np.asarray(outputs.reported).sum()),
        "covariance": cov_info,
        "tracker": {
            "distance": config.distance,
            "matcher": config.matcher,
            "threshold": float(params.threshold),
            "max_age": int(params.max_age),
            "min_hits": int(params.min_hits),
            "min_score": float(params.min_score),
            "capacity": config.capacity,
            "batch_mode": s.run.batch_mode,
            # "axes": the filter factored by axis (the covariances are zero off the per-axis blocks)
            "covariance_form": config.covariance,
        },
        "learned": None if model is None else {
            "checkpoint": str(s.model.checkpoint),
            "mode": model.cfg.mode,
            "use_dc": bool(model.cfg.use_dc),
            "use_ti": bool(model.cfg.use_ti),
            "ti_mode": model.cfg.ti_mode,
            # G2 / G3 on a per-frame candidate-pair list (budget null: the dense N x M form)
            "pair_list": {"budget": model.pairs.budget, "gate_scale": model.pairs.gate_scale,
                          "overflow": pair_overflow},
            "encode_rows": model.encode_rows,  # valid detections encoded before a scene's scan (null: in it)
        },
        "written": written,
        "inputs": inputs_report,
        **compile_cache.report(cache_window),
    }
    atomic_write_json(out_dir / s.output.summary, summary)
    return summary


def run_estimate(s: Settings, out_path: str | Path) -> dict:
    """The ``estimate_covariance`` command: estimate on the train split and write a covariance file.

    Args:
      s: settings of conf/estimate_covariance.yaml (data, covariance: an EstimateCovariance).
      out_path: YAML file to write (loadable with ``covariance=file covariance.path=...``).
    Returns:
      {"path", "source", "counts", "fallbacks"}.
    """
    if not isinstance(s.covariance, st.EstimateCovariance | st.LearnedCovariance):
        raise InputError("estimate_covariance: covariance must be estimate or learned")
    train = covariance_source.training_split(s.data, None, "estimate_covariance")
    if train is None:
        raise InputError("estimate_covariance needs a training split (data.train_detections / data.train_gt)")
    if isinstance(s.covariance, st.LearnedCovariance):
        cov, info = covariance_learn.fit_on(train, s.covariance, s.data.has_velocity)
        name = f"learned_{train.name}_{train.extra.get('category', '')}".rstrip("_")
        cov_lib.write_file(out_path, cov, name=name, description=cov.source, extra={"learned": info})
        return {"path": str(out_path), "source": cov.source, "fallbacks": info["fallbacks"]}
    cov = covariance_source.estimate_on(train, s.covariance, s.data.has_velocity)
    settings = {k: getattr(s.covariance, k) for k in ("p0_velocity", "yaw_residual", "match_distance_m",
                                                       "min_samples")}
    extra = {
        "estimated_on": {"dataset": train.name, "split": train.split,
                         "scenes": [m.name for m in train.metas]},
        "settings": settings,
        "counts": {k: dict(v) for k, v in cov.counts.items()},
        "fallbacks": list(cov.fallbacks),
        "absent_classes": list(cov.absent),
    }
    name = f"estimated_{train.name}_{train.extra.get('category', '')}".rstrip("_")
    cov_lib.write_file(out_path, cov, name=name, description=cov.source, extra=extra)
    return {"path": str(out_path), "source": cov.source, **{k: extra[k] for k in ("counts", "fallbacks")}}
