"""Library glue of the ``train`` command and of tracking with a trained checkpoint.

``run_train(cfg, out_dir)``: load the train split (``mmot_jax.pipeline.load_data``), covariances
(``covariance`` group, estimated on the train split by default), run the baseline tracker and record
the training examples (:mod:`mmot_jax.nn.pairs`), read the per-detection features of the split,
train both stages with checkpoints under ``out_dir/checkpoints`` and write
``out_dir/train_metrics.json`` (losses per stage and epoch, examples/s, pos/neg ratios, and
``data_guard``). KITTI's pair labels and G4 targets use :func:`mmot_jax.nn.descriptors.training_gt`
(the category plus the evaluator's neighbour class); the covariances are estimated on the plain GT.

``load_model(model_cfg)`` + ``run_learned_tracker(...)``: what ``experiments/track.py`` calls when
``model.checkpoint`` is set (see the module docstring of :mod:`mmot_jax.nn.learned_tracker`).

Data-sufficiency guard (:func:`mmot_jax.nn.train.data_guard`): a switch whose module had fewer
positive training examples than ``train.min_positive_pairs`` (DC: G2 + G3) or
``train.min_positive_births`` (TI: G4) is switched off when tracking, read from the checkpoint's meta,
with one warning line; the tracker then uses the baseline rule for it (both off: the baseline tracker).

Features per dataset (``data.name``):
- ``world``: the split's ``features.npz`` latents expanded by ``SyntheticFeatureSource`` inside jit.
- ``nuscenes_json``: ``data.features`` / ``data.train_features`` (.npz, the documented layout of
  :mod:`mmot_jax.data.features`: synthetic latents or real features extracted from a detector).
- ``kitti``: geometric + RRC-agreement descriptors (:mod:`mmot_jax.nn.descriptors`) — NOT the paper's
  deep features.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mmot_jax.errors import InputError
from mmot_jax.io import atomic_write_json
from mmot_jax.nn import learned_tracker as lt
from mmot_jax.nn import modules as mod
from mmot_jax.nn import pairs as pairs_lib
from mmot_jax.nn import train as train_lib

SIZE_KEYS = ("f3d_channels", "f3d_size", "f2d_dim")
logger = logging.getLogger(__name__)


@dataclasses.dataclass
class FeatureInputs:
    """Per-detection inputs of a split and how to expand them to (F3D, F2D) inside jit."""

    latents: dict  # {key: [S, T, N, ...] np.ndarray} aligned with the padded Detections
    feature_fn: Any  # static hashable (feature_params, rows) -> (F3D, F2D)
    feature_params: Any  # traced pytree (e.g. a SyntheticFeatureSource) or None
    f3d_shape: tuple[int, int, int]
    f2d_dim: int
    description: str


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    value = cfg.get(key, default) if hasattr(cfg, "get") else getattr(cfg, key, default)
    return default if value is None else value


def feature_inputs(data_cfg: Any, ds: Any, split: str, train: bool) -> FeatureInputs:
    """The feature inputs of a loaded ``mmot_jax.pipeline.Dataset``.

    Args:
      data_cfg: the ``data`` config group.
      ds: the loaded split (dets [S, T, N, ...], metas).
      split: split name (world: which cached split; kitti: for messages).
      train: whether ``ds`` is the training split (nuscenes_json: ``data.train_features``).
    """
    from mmot_jax import pipeline

    num_t, n = np.asarray(ds.dets.box).shape[1:3]
    name = str(_get(data_cfg, "name", ""))
    if name == pipeline.KITTI:
        from mmot_jax.nn import descriptors

        return descriptors.kitti_inputs(data_cfg, ds)
    if name == pipeline.WORLD:
        from mmot_jax.data import world

        path = world.ensure_split(data_cfg, split)["features"]
    elif name == pipeline.NUSCENES_JSON:
        key = "train_features" if train else "features"
        path = _get(data_cfg, key)
        if not path:
            raise InputError(f"data.{key}: the learned modules need a per-detection features .npz")
    else:
        raise InputError(f"data.name: no feature inputs for dataset {name!r}")
    from mmot_jax.data import features

    source, inputs = features.load_inputs(path, ds.metas, num_t, n)
    return FeatureInputs(
        latents=inputs,
        feature_fn=train_lib.SourceFeatures(),
        feature_params=source,
        f3d_shape=tuple(int(v) for v in source.f3d_shape),
        f2d_dim=int(source.f2d_dim),
        description=f"{type(source).__name__} from {path}",
    )


def model_config(model_node: Any, feats: FeatureInputs) -> mod.ModelConfig:
    """ModelConfig from the ``model`` group; feature sizes left null follow the data's features."""
    c, s, _ = feats.f3d_shape
    sizes = {"f3d_channels": c, "f3d_size": s, "f2d_dim": feats.f2d_dim}
    kwargs = {}
    for field in dataclasses.fields(mod.ModelConfig):
        value = _get(model_node, field.name)
        if field.name in SIZE_KEYS:
            if value is not None and int(value) != sizes[field.name]:
                raise InputError(
                    f"model.{field.name}={value} differs from the data's features ({sizes[field.name]})"
                )
            value = sizes[field.name]
        if value is not None:
            kwargs[field.name] = type(field.default)(value)
    try:
        return mod.ModelConfig(**kwargs)
    except ValueError as err:
        raise InputError(f"model: {err}") from None


def train_config(train_node: Any) -> train_lib.TrainConfig:
    """TrainConfig from the ``train`` group (unset keys keep the paper defaults)."""
    kwargs = {}
    for field in dataclasses.fields(train_lib.TrainConfig):
        value = _get(train_node, field.name)
        if value is not None:
            kwargs[field.name] = type(field.default)(value)
    return train_lib.TrainConfig(**kwargs)


def pair_config(node: Any) -> pairs_lib.PairConfig:
    """PairConfig from the ``pairs`` group (a null value keeps None: record_gate null = no gate)."""
    values = {f.name: _get(node, f.name, f.default) for f in dataclasses.fields(pairs_lib.PairConfig)}
    return pairs_lib.PairConfig(**{k: None if v is None else float(v) for k, v in values.items()})


def _plain(cfg: Any) -> Any:
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(cfg):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:
        pass
    return cfg


def baseline_tracker(cfg: Any, ds: Any) -> tuple[Any, Any, dict]:
    """(TrackerParams, TrackerConfig, covariance info) of the baseline tracker on ``ds``'s classes."""
    from mmot_jax import covariance as cov_lib
    from mmot_jax import pipeline

    cov, info = pipeline.resolve_covariances(cfg.covariance, cfg.data, ds.classes)
    params = cov_lib.make_params(cov, cfg.tracker)
    return params, pipeline.tracker_config(cfg.tracker, len(ds.classes)), info


# The last split's recorded examples, keyed by the configs that determine them: the ablation job trains
# both modes (3d, 2d3d) on the same examples, recorded by the same baseline tracker.
_EXAMPLES_MEMO: dict[str, tuple] = {}


def _training_examples(cfg: Any, split: str) -> tuple[tuple, tuple[float, float, float]]:
    """(train split, covariance info, feature inputs, PairDataset) of ``cfg`` and the (start, loaded,
    recorded) times; a repeat call with the same data / covariance / tracker / pairs configs reuses the
    previous result (then all three times are equal: nothing was loaded or recorded)."""
    import json

    from mmot_jax import pipeline

    key = json.dumps({g: _plain(cfg[g]) for g in ("data", "covariance", "tracker", "pairs")},
                     sort_keys=True, default=str)
    t0 = time.perf_counter()
    if key in _EXAMPLES_MEMO:
        return _EXAMPLES_MEMO[key], (t0, t0, t0)
    ds = pipeline.load_data(cfg.data, train=True)
    if ds is None or not ds.metas:
        raise InputError("data: no training split to train the learned modules on")
    params, tconfig, cov_info = baseline_tracker(cfg, ds)
    if tconfig.distance != "mahalanobis":
        raise InputError(f"tracker.distance={tconfig.distance!r}: training records Mahalanobis distances")
    feats = feature_inputs(cfg.data, ds, split, train=True)
    t1 = time.perf_counter()
    # KITTI: the pair labels and G4 targets also see the evaluator's neighbour class (Van for Car), so
    # the modules do not learn to drop tracks the evaluator counts; the covariances stay on ds.gts.
    if ds.name == pipeline.KITTI:
        from mmot_jax.nn import descriptors

        gts = descriptors.training_gt(ds)
    else:
        gts = ds.gts
    examples = pairs_lib.record_pairs(params, ds.dets, gts, tconfig, pair_config(cfg.pairs))
    t2 = time.perf_counter()
    _EXAMPLES_MEMO.clear()  # one split at a time: the examples of a large world are hundreds of MB
    _EXAMPLES_MEMO[key] = (ds, cov_info, feats, examples)
    return _EXAMPLES_MEMO[key], (t0, t1, t2)


def run_train(cfg: Any, out_dir: str | Path) -> dict:
    """The ``train`` command (see the module docstring). Returns the metrics dict it writes."""
    out_dir = Path(out_dir)
    split = str(_get(cfg.data, "train_split", "train"))
    (ds, cov_info, feats, examples), (t0, t1, t2) = _training_examples(cfg, split)
    model_cfg = model_config(cfg.model, feats)
    train_cfg = train_config(cfg.train)
    ckpt = out_dir / str(_get(cfg.output, "checkpoints", "checkpoints"))
    result = train_lib.train(
        examples,
        feats.latents,
        feats.feature_fn,
        model_cfg,
        train_cfg,
        checkpoint_dir=ckpt,
        feature_params=feats.feature_params,
        extra_meta={"data": _plain(cfg.data), "features": feats.description},
    )
    t3 = time.perf_counter()
    guard = result.data_stats["guard"]
    message = guard_message(guard, model_cfg.use_dc, model_cfg.use_ti, _data_label(cfg.data, model_cfg))
    if message:
        logger.warning(message)
    counts = {k: mod.count_params(v) for k, v in result.params.items()}
    metrics = {
        "dataset": ds.name,
        "split": split,
        "scenes": len(ds.metas),
        "model": dataclasses.asdict(model_cfg),
        "train": dataclasses.asdict(train_cfg),
        "features": feats.description,
        "parameters": {**counts, "total": sum(counts.values())},
        "data_stats": result.data_stats,
        # the data-sufficiency guard: which trained switches tracking will use (train.min_positive_*)
        "data_guard": {**guard, "warning": message},
        "epochs": result.history,
        "stages": _stage_summary(result.history),
        "checkpoints": str(ckpt),
        "resumed_from_step": result.resumed_from,  # None: trained from scratch
        "covariance": {k: v for k, v in cov_info.items() if k in ("source", "fallback")},
        "timing_s": {"load": t1 - t0, "record_pairs": t2 - t1, "train": t3 - t2},
        "device": f"{jax.devices()[0].platform} x{jax.device_count()}",
    }
    atomic_write_json(out_dir / str(_get(cfg.output, "metrics", "train_metrics.json")), metrics)
    return metrics


def _stage_summary(history: list[dict]) -> dict:
    out: dict[str, dict] = {}
    for h in history:
        s = out.setdefault(str(h["stage"]), {"loss": [], "examples_per_s": []})
        s["loss"].append(h["loss"])
        s["examples_per_s"].append(h["examples_per_s"])
    return out


def _data_label(data_cfg: Any, model_cfg: mod.ModelConfig) -> str:
    """A short name of what was trained, for the guard's warning (e.g. "kitti Cyclist, mode 2d3d")."""
    parts = [str(_get(data_cfg, "name", "data"))]
    for key in ("category", "preset"):
        if _get(data_cfg, key):
            parts.append(str(_get(data_cfg, key)))
    return f"{' '.join(parts)}, mode {model_cfg.mode}"


def guard_message(guard: dict, use_dc: bool, use_ti: bool, where: str) -> str | None:
    """The one warning line of a data-sufficiency guard that switches something off, else None."""
    reasons = train_lib.guard_reasons(guard, use_dc, use_ti)
    if not reasons:
        return None
    return f"data guard ({where}): {'; '.join(reasons)}; tracking uses the baseline rule instead"


def checkpoint_guard(model: lt.LearnedModel) -> dict:
    """The data-sufficiency guard of a loaded checkpoint (:func:`mmot_jax.nn.train.data_guard`).

    Recomputed from the counts and thresholds in the checkpoint meta (``data_stats``, ``train``), so
    checkpoints written before the guard existed get it too (the thresholds' defaults then apply).
    """
    _, train_cfg = train_lib.configs_from_meta(model.meta, "model.checkpoint")
    stats = model.meta.get("data_stats") or {}
    if "pairs_pos" not in stats or "init_pos" not in stats:
        raise InputError("model.checkpoint: checkpoint meta lacks the training counts (data_stats)")
    return train_lib.data_guard(stats, train_cfg)


def apply_data_guard(model: lt.LearnedModel, where: str = "model.checkpoint") -> tuple[lt.LearnedModel, dict]:
    """Switch off the learned switches the checkpoint had too few positive examples for.

    Logs one warning line when a requested switch is switched off.

    Args:
      model: a loaded model with the requested switches (``with_switches``).
      where: names the model in the warning (checkpoint path, ablation row).
    Returns:
      (the model with the usable switches, the guard record: the guard's counts and thresholds plus
      ``requested`` and ``used`` {"use_dc", "use_ti"} and ``warning`` (the line, or None)).
    """
    guard = checkpoint_guard(model)
    requested = {"use_dc": bool(model.cfg.use_dc), "use_ti": bool(model.cfg.use_ti)}
    used = {k: v and guard[k] for k, v in requested.items()}
    message = guard_message(guard, requested["use_dc"], requested["use_ti"], where)
    if message:
        logger.warning(message)
        model = model.with_switches(used["use_dc"], used["use_ti"])
    return model, {**guard, "requested": requested, "used": used, "warning": message}


def load_model(model_node: Any) -> lt.LearnedModel | None:
    """The trained model of ``model.checkpoint`` with the ``model.use_dc`` / ``model.use_ti`` switches,
    less those the data-sufficiency guard switches off (:func:`apply_data_guard`), or None when
    ``model.checkpoint`` is null (the baseline). The guard record is ``model.meta["tracking_guard"]``."""
    path = _get(model_node, "checkpoint")
    if not path:
        return None
    model = lt.load_for_tracking(path)
    model = model.with_switches(_get(model_node, "use_dc"), _get(model_node, "use_ti"))
    model, record = apply_data_guard(model, str(path))
    model.meta["tracking_guard"] = record
    return model


def uses_learned_modules(model: lt.LearnedModel) -> bool:
    """Whether any learned switch is on (both off: the baseline tracker runs instead)."""
    return bool(model.cfg.use_dc or model.cfg.use_ti)


def run_learned_tracker(
    model: lt.LearnedModel,
    data_cfg: Any,
    ds: Any,
    params: Any,
    config: Any,
    baseline_batch_mode: str = "chunk",
) -> tuple[Any, dict[str, float]]:
    """Track ``ds`` with the learned modules in one compiled call (compile and run timed apart).

    With both switches off (e.g. by the data-sufficiency guard) the baseline tracker runs
    (``mmot_jax.pipeline.run_tracker`` with ``baseline_batch_mode``, track.py's default "chunk"): the
    same rules, without encoding features nobody reads.

    Returns:
      (TrackOutputs with NumPy leaves [S, T, M, ...], {"compile_s", "run_s"}).
    """
    if not uses_learned_modules(model):
        from mmot_jax import pipeline

        return pipeline.run_tracker(params, ds.dets, config, baseline_batch_mode)
    feats = feature_inputs(data_cfg, ds, str(ds.split), train=False)
    c, s, _ = feats.f3d_shape
    got = (c, s, feats.f2d_dim)
    want = (model.cfg.f3d_channels, model.cfg.f3d_size, model.cfg.f2d_dim)
    if got != want:
        raise InputError(f"model.checkpoint: trained on features {want}, the data has {got}")
    dets = jax.tree.map(jax.numpy.asarray, ds.dets)
    latents = jax.tree.map(jax.numpy.asarray, feats.latents)
    from mmot_jax import tracker

    tracker.validate_detections(ds.dets, config)
    if model.cfg.use_dc and config.distance != "mahalanobis":
        raise InputError(
            f"tracker.distance={config.distance!r}: the learned distance combination needs mahalanobis"
        )

    def fn(p, d, mp, lat, fp):
        return lt.track_batch(p, d, config, dataclasses.replace(model, params=mp), lat, feats.feature_fn, fp)

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(params, dets, model.params, latents, feats.feature_params).compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(params, dets, model.params, latents, feats.feature_params))
    t2 = time.perf_counter()
    run_s = t2 - t1
    s_, t_ = np.asarray(ds.dets.box).shape[:2]
    timing = {
        "compile_s": t1 - t0,
        "run_s": run_s,
        "padded_scene_frames_per_s": s_ * t_ / run_s if run_s > 0 else math.inf,
    }
    return jax.device_get(out), timing
