"""Library glue of the ``track`` and ``estimate_covariance`` commands.

load data -> covariances (preset, file, or estimated on the same dataset's train split) -> tracker
params -> one compiled call over the whole padded batch -> results in the dataset's own format +
``summary.json``. The entry points in ``experiments/`` only compose the config and call
:func:`run_track` / :func:`run_estimate`.

Datasets (``cfg.data.name``):
- ``kitti``: PointRCNN detections of ``data.split`` (or ``data.sequences``), category ``data.category``;
  train split for estimation: ``data.train_split``.
- ``nuscenes_json``: ``data.detections`` + ``data.gt`` (the project's GT JSON); train files for
  estimation: ``data.train_detections`` + ``data.train_gt`` (optional).
- ``world``: a synthetic nuScenes-like world, generated/cached by ``mmot_jax.data.world.ensure_split``
  and then read through the nuScenes JSON path.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mmot_jax import covariance as cov_lib
from mmot_jax.data.report import report_inputs
from mmot_jax.errors import InputError
from mmot_jax.io import atomic_write_json
from mmot_jax.tracker import DEFAULT_SCENE_CHUNK
from mmot_jax.types import Detections, SceneGT, SceneMeta, TrackerConfig, TrackerParams, TrackOutputs

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"  # presets named by ``fallback_preset``
KITTI = "kitti"
NUSCENES_JSON = "nuscenes_json"
WORLD = "world"


@dataclasses.dataclass
class Dataset:
    """A loaded split: padded detections (NumPy leaves [S, T, N, ...]) and host records."""

    dets: Detections
    metas: list[SceneMeta]
    gts: list[SceneGT]
    classes: tuple[str, ...]
    name: str  # dataset kind (kitti | nuscenes_json | world)
    split: str  # human-readable split / file description
    extra: dict = dataclasses.field(default_factory=dict)  # e.g. the detection file's meta header


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    value = cfg.get(key, default) if hasattr(cfg, "get") else getattr(cfg, key, default)
    return default if value is None else value


def _require(cfg: Any, key: str, where: str) -> str:
    value = _get(cfg, key)
    if value in (None, "", "???"):
        raise InputError(f"{where}.{key} is required (e.g. {where}.{key}=/path/to/file.json)")
    return str(value)


# ---------------------------------------------------------------------------------------------
# Data


def _kitti_sequences(data_cfg: Any, split: str, explicit: bool) -> list[str]:
    from mmot_jax.data import kitti

    seqs = _get(data_cfg, "sequences") if explicit else None
    if seqs:
        return [str(s).zfill(4) if str(s).isdigit() else str(s) for s in seqs]
    return kitti.read_split(_get(data_cfg, "root"), split)


def load_kitti(data_cfg: Any, split: str, explicit_sequences: bool = True) -> Dataset:
    """KITTI PointRCNN detections + GT of ``split`` (or ``data.sequences``) for ``data.category``."""
    from mmot_jax.data import kitti

    category = str(_get(data_cfg, "category", "Car"))
    seqs = _kitti_sequences(data_cfg, split, explicit_sequences)
    subset = "testing" if split == "test" else "training"
    dets, metas, gts = kitti.load_sequences(_get(data_cfg, "root"), seqs, category, subset=subset)
    classes = tuple(metas[0].classes) if metas else (category,)
    return Dataset(dets, metas, gts, classes, KITTI, split, {"category": category, "sequences": seqs})


def load_nuscenes_json(det_path: str, gt_path: str, name: str = NUSCENES_JSON) -> Dataset:
    """Detection results JSON + the project's GT JSON -> padded scenes (nuScenes class order)."""
    from mmot_jax.data import nuscenes

    for path in (det_path, gt_path):
        if not Path(path).is_file():
            raise FileNotFoundError(f"file not found: {path}")
    det_results = nuscenes.load_detection_results(det_path)
    gt = nuscenes.load_gt(gt_path)
    dets, metas, gts = nuscenes.scenes_from_json(det_results, gt)
    classes = tuple(metas[0].classes) if metas else ()
    meta_header = det_results.get("meta") if isinstance(det_results, dict) else None
    return Dataset(
        dets, metas, gts, classes, name, f"{det_path}", {"meta": meta_header, "detections": det_path}
    )


def load_data(data_cfg: Any, train: bool = False) -> Dataset | None:
    """Load the tracked split (``train=False``) or the training split used for estimation.

    Args:
      data_cfg: the ``data`` config group.
      train: load the training split; returns None when the dataset has none configured.
    Returns:
      Dataset, or None (train only) when there is no training split.
    """
    name = str(_require(data_cfg, "name", "data"))
    if name == KITTI:
        if train:
            return load_kitti(data_cfg, str(_get(data_cfg, "train_split", "train")), explicit_sequences=False)
        return load_kitti(data_cfg, str(_get(data_cfg, "split", "val")))
    if name == NUSCENES_JSON:
        if train:
            det, gt = _get(data_cfg, "train_detections"), _get(data_cfg, "train_gt")
            if not det or not gt:
                return None
            return load_nuscenes_json(str(det), str(gt))
        return load_nuscenes_json(_require(data_cfg, "detections", "data"), _require(data_cfg, "gt", "data"))
    if name == WORLD:
        from mmot_jax.data import world

        split = str(_get(data_cfg, "train_split", "train")) if train else str(_get(data_cfg, "split", "val"))
        paths = world.ensure_split(data_cfg, split)
        ds = load_nuscenes_json(str(paths["detections"]), str(paths["gt"]), name=WORLD)
        ds.split = split
        return ds
    raise InputError(f"data.name: unknown dataset {name!r}; expected one of {[KITTI, NUSCENES_JSON, WORLD]}")


def has_velocity(data_cfg: Any) -> bool:
    """Whether the detector reports velocity (``data.has_velocity``; KITTI PointRCNN: no)."""
    default = str(_get(data_cfg, "name", "")) != KITTI
    return bool(_get(data_cfg, "has_velocity", default))


# ---------------------------------------------------------------------------------------------
# Covariances


def _fallback_preset(cov_cfg: Any, classes: tuple[str, ...]) -> cov_lib.Covariances:
    import yaml

    name = str(_get(cov_cfg, "fallback_preset", "pt2020"))
    path = CONF_DIR / "covariance" / f"{name}.yaml"
    if not path.is_file():
        raise InputError(f"covariance.fallback_preset: no preset file {path}")
    return cov_lib.preset(yaml.safe_load(path.read_text()), classes, where=str(path))


def estimate_on(train: Dataset, cov_cfg: Any, velocity: bool) -> cov_lib.Covariances:
    """PT-2020 estimation on a loaded training split with the settings of ``cov_cfg``."""
    with warnings.catch_warnings():
        # fallbacks are reported in summary.json / the written file; one warning line is enough
        warnings.simplefilter("ignore", UserWarning)
        return cov_lib.estimate(
            train.dets,
            train.gts,
            train.metas,
            train.classes,
            has_velocity=velocity,
            p0_velocity=str(_get(cov_cfg, "p0_velocity", "pt")),
            yaw_residual=str(_get(cov_cfg, "yaw_residual", "wrap")),
            match_distance_m=float(_get(cov_cfg, "match_distance_m", 2.0)),
            min_samples=int(_get(cov_cfg, "min_samples", 10)),
            default_variance=float(_get(cov_cfg, "default_variance", 1.0)),
            source=f"estimated on {train.name} {train.split}",
        )


def resolve_covariances(
    cov_cfg: Any, data_cfg: Any, classes: tuple[str, ...]
) -> tuple[cov_lib.Covariances, dict]:
    """Covariances for the tracked dataset from the ``covariance`` config group.

    ``source: preset`` builds them from the group itself, ``file`` loads ``covariance.path``,
    ``estimate`` estimates on the dataset's training split (never the tracked split); when the dataset
    has no training split it falls back to ``covariance.fallback_preset`` and says so.

    Returns:
      (Covariances in ``classes`` order, info dict for summary.json).
    """
    source = str(_require(cov_cfg, "source", "covariance"))
    if source == "preset":
        cov = cov_lib.preset(cov_cfg, classes, where=f"covariance preset {_get(cov_cfg, 'name', '')}")
        return cov, {"source": f"preset {_get(cov_cfg, 'name', '')}"}
    if source == "file":
        cov = cov_lib.load_file(_require(cov_cfg, "path", "covariance"), classes)
        return cov, {"source": cov.source}
    if source != "estimate":
        raise InputError(f"covariance.source: unknown {source!r}; expected preset | file | estimate")
    train = load_data(data_cfg, train=True)
    if train is None:
        cov = _fallback_preset(cov_cfg, classes)
        reason = "no training split given (data.train_detections / data.train_gt)"
        return cov, {"source": f"preset {_get(cov_cfg, 'fallback_preset', 'pt2020')}", "fallback": reason}
    if tuple(train.classes) != tuple(classes):
        raise InputError(f"training split classes {train.classes} differ from the tracked classes {classes}")
    cov = estimate_on(train, cov_cfg, has_velocity(data_cfg))
    info = {
        "source": cov.source,
        "train_scenes": [m.name for m in train.metas],
        "p0_velocity": str(_get(cov_cfg, "p0_velocity", "pt")),
        "yaw_residual": str(_get(cov_cfg, "yaw_residual", "wrap")),
        "counts": cov.counts,
        "fallbacks": list(cov.fallbacks),
        "absent_classes": list(cov.absent),
    }
    return cov, info


# ---------------------------------------------------------------------------------------------
# Tracking


def tracker_config(tracker_cfg: Any, num_classes: int) -> TrackerConfig:
    """Static tracker settings from the ``tracker`` config group."""
    return TrackerConfig(
        capacity=int(_get(tracker_cfg, "capacity", 128)),
        num_classes=int(num_classes),
        distance=str(_get(tracker_cfg, "distance", "mahalanobis")),
        matcher=str(_get(tracker_cfg, "matcher", "greedy")),
    )


BATCH_MODES = ("chunk", "vmap", "map")


def batched_tracker(config: TrackerConfig, batch_mode: str, scene_chunk: int = DEFAULT_SCENE_CHUNK):
    """The whole-batch tracking function ``(params, dets[S, ...]) -> TrackOutputs[S, ...]`` to jit.

    ``chunk`` (the default) is the core's :func:`mmot_jax.tracker.track_batch`: ``scene_chunk`` scenes
    vmapped together, the chunks one after the other in the same compiled call. ``vmap`` vectorises
    the whole batch at once, ``map`` runs one scene at a time under ``lax.map`` (least memory). All
    three give the same outputs. (An older build of the tracker deadlocked in the fully vmapped KITTI
    val batch on this jax 0.10.2 CPU build; the table-layout tracker does not: 11 x 1059 frames ran
    in 2.7 s.)
    """
    from mmot_jax import tracker

    if batch_mode == "chunk":
        return functools.partial(tracker.track_batch, config=config, scene_chunk=scene_chunk)
    if batch_mode == "vmap":
        return functools.partial(tracker.track_batch, config=config, scene_chunk=None)
    if batch_mode == "map":
        return lambda p, d: jax.lax.map(lambda scene: tracker.track_scene(p, scene, config), d)
    raise InputError(f"run.batch_mode must be one of {BATCH_MODES}, got {batch_mode!r}")


def run_tracker(
    params: TrackerParams,
    dets: Detections,
    config: TrackerConfig,
    batch_mode: str = "chunk",
    scene_chunk: int = DEFAULT_SCENE_CHUNK,
) -> tuple[TrackOutputs, dict[str, float]]:
    """Track the whole padded batch in ONE compiled call; compile and steady state timed apart.

    Args:
      params: tracker parameters (jnp leaves).
      dets: Detections with NumPy or jnp leaves [S, T, N, ...].
      config: static tracker config.
      batch_mode: "chunk", "vmap" or "map" over scenes (:func:`batched_tracker`).
      scene_chunk: scenes per vectorised chunk of "chunk".
    Returns:
      (TrackOutputs with NumPy leaves [S, T, M, ...], {"compile_s", "run_s"}).
    """
    from mmot_jax import tracker

    tracker.validate_detections(dets, config)
    dets = jax.tree.map(jax.numpy.asarray, dets)
    fn = jax.jit(batched_tracker(config, batch_mode, scene_chunk))
    t0 = time.perf_counter()
    compiled = fn.lower(params, dets).compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(params, dets))
    t2 = time.perf_counter()
    return jax.device_get(out), {"compile_s": t1 - t0, "run_s": t2 - t1}


def _overflow_summary(outputs: TrackOutputs, metas: list[SceneMeta]) -> dict:
    per_scene = np.asarray(outputs.overflow).sum(axis=1)
    return {
        "total": int(per_scene.sum()),
        "frames": int((np.asarray(outputs.overflow) > 0).sum()),
        "per_scene": {m.name: int(n) for m, n in zip(metas, per_scene, strict=True) if n},
    }


def write_outputs(ds: Dataset, outputs: TrackOutputs, out_dir: Path) -> dict:
    """Write results in the dataset's format: KITTI ``results/<seq>.txt``, else ``results.json``."""
    if ds.name == KITTI:
        from mmot_jax.data import kitti

        info = kitti.write_results(out_dir / "results", outputs, ds.metas, ds.extra["category"])
        return {"results": str(out_dir / "results"), **info}
    from mmot_jax.data import nuscenes

    # None: the writer copies the detection file's meta header
    info = nuscenes.write_submission(out_dir / "results.json", outputs, ds.metas, ds.extra.get("meta"))
    return {"results": str(out_dir / "results.json"), **(info if isinstance(info, dict) else {})}


def _learned_model(cfg: Any) -> Any:
    """The trained G1-G4 of ``model.checkpoint`` (with its use_dc / use_ti switches), or None."""
    model_node = _get(cfg, "model")
    if model_node is None or not _get(model_node, "checkpoint"):
        return None
    from mmot_jax.nn.run import load_model

    return load_model(model_node)


def run_track(cfg: Any, out_dir: str | Path) -> dict:
    """The ``track`` command: load, covariances, one compiled tracking call, write results + summary.

    Args:
      cfg: composed conf/track.yaml (groups data, tracker, covariance; output.*).
      out_dir: folder receiving the results, ``summary.json`` and the covariances used.
    Returns:
      The summary dict (also written to ``out_dir/summary.json``).
    """
    out_dir = Path(out_dir)
    t_load = time.perf_counter()
    ds = load_data(cfg.data)
    if not ds.metas:
        raise InputError(f"{ds.split}: no scenes to track")
    inputs = report_inputs(ds.dets, ds.gts, ds.metas)  # per-scene counts; drops and empty files said
    cov, cov_info = resolve_covariances(cfg.covariance, cfg.data, ds.classes)
    load_s = time.perf_counter() - t_load
    config = tracker_config(cfg.tracker, len(ds.classes))
    params = cov_lib.make_params(cov, cfg.tracker)
    batch_mode = str(_get(_get(cfg, "run", {}), "batch_mode", "chunk"))
    scene_chunk = int(_get(_get(cfg, "run", {}), "scene_chunk", DEFAULT_SCENE_CHUNK))
    model = _learned_model(cfg)
    if model is None:
        outputs, timing = run_tracker(params, ds.dets, config, batch_mode, scene_chunk)
    else:
        from mmot_jax.nn.run import run_learned_tracker

        outputs, timing = run_learned_tracker(model, cfg.data, ds, params, config)
    written = write_outputs(ds, outputs, out_dir)
    cov_file = _get(cfg.output, "covariance")
    if cov_file:
        cov_lib.write_file(
            out_dir / str(cov_file), cov, name="used", description=f"covariances used: {cov.source}"
        )
    frames = int(sum(m.num_frames for m in ds.metas))
    shape = np.asarray(ds.dets.box).shape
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
        "run_s": timing["run_s"],
        "frames_per_s": frames / timing["run_s"] if timing["run_s"] > 0 else math.inf,
        "padded_scene_frames_per_s": shape[0] * shape[1] / timing["run_s"]
        if timing["run_s"] > 0
        else math.inf,
        "load_and_covariance_s": load_s,
        "device": f"{jax.devices()[0].platform} x{jax.device_count()}",
        "overflow": _overflow_summary(outputs, ds.metas),
        "reported_boxes": int(np.asarray(outputs.reported).sum()),
        "inputs": inputs,
        "covariance": cov_info,
        "tracker": {
            "distance": config.distance,
            "matcher": config.matcher,
            "threshold": float(params.threshold),
            "max_age": int(params.max_age),
            "min_hits": int(params.min_hits),
            "min_score": float(params.min_score),
            "capacity": config.capacity,
            "batch_mode": batch_mode,
        },
        "learned": None if model is None else {
            "checkpoint": str(_get(cfg.model, "checkpoint")),
            "mode": model.cfg.mode,
            "use_dc": bool(model.cfg.use_dc),
            "use_ti": bool(model.cfg.use_ti),
        },
        "written": written,
    }
    atomic_write_json(out_dir / str(_get(cfg.output, "summary", "summary.json")), summary)
    return summary


def run_estimate(cfg: Any, out_path: str | Path) -> dict:
    """The ``estimate_covariance`` command: estimate on the train split and write a covariance file.

    Args:
      cfg: composed conf/estimate_covariance.yaml (groups data, covariance; ``out``).
      out_path: YAML file to write (loadable with ``covariance=file covariance.path=...``).
    Returns:
      {"path", "source", "counts", "fallbacks", "absent_classes"}.
    """
    train = load_data(cfg.data, train=True)
    if train is None:
        raise InputError("estimate_covariance needs a training split (data.train_detections / data.train_gt)")
    cov = estimate_on(train, cfg.covariance, has_velocity(cfg.data))
    settings = {
        k: _get(cfg.covariance, k) for k in ("p0_velocity", "yaw_residual", "match_distance_m", "min_samples")
    }
    extra = {
        "estimated_on": {
            "dataset": train.name,
            "split": train.split,
            "scenes": [m.name for m in train.metas],
        },
        "settings": settings,
        "counts": {k: dict(v) for k, v in cov.counts.items()},
        "fallbacks": list(cov.fallbacks),
        "absent_classes": list(cov.absent),
    }
    name = f"estimated_{train.name}_{train.extra.get('category', '')}".rstrip("_")
    cov_lib.write_file(out_path, cov, name=name, description=cov.source, extra=extra)
    return {"path": str(out_path), "source": cov.source, **{k: extra[k] for k in ("counts", "fallbacks")}}
