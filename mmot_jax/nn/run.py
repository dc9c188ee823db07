"""Library glue of the ``train`` command and of tracking with a trained checkpoint.

``run_train(cfg, out_dir)``: load the train split (``mmot_jax.pipeline.load_data``), covariances
(``covariance`` group, estimated on the train split by default), run the baseline tracker and record
the training examples (:mod:`mmot_jax.nn.pairs`), read the per-detection features of the split,
train both stages with checkpoints under ``out_dir/checkpoints`` and write
``out_dir/train_metrics.json`` (losses per stage and epoch, examples/s, pos/neg ratios).

``load_model(model_cfg)`` + ``run_learned_tracker(...)``: what ``experiments/track.py`` calls when
``model.checkpoint`` is set (see the module docstring of :mod:`mmot_jax.nn.learned_tracker`).

Features per dataset (``data.name``):
- ``world``: the split's ``features.npz`` latents expanded by ``SyntheticFeatureSource`` inside jit.
- ``nuscenes_json``: ``data.features`` / ``data.train_features`` (.npz, the documented layout of
  :mod:`mmot_jax.data.features`: synthetic latents or real features extracted from a detector).
- ``kitti``: geometric + RRC-agreement descriptors (:mod:`mmot_jax.nn.descriptors`) — NOT the paper's
  deep features.
"""

from __future__ import annotations

import dataclasses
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
    return pairs_lib.PairConfig(
        **{f.name: float(_get(node, f.name, f.default)) for f in dataclasses.fields(pairs_lib.PairConfig)}
    )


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
    examples = pairs_lib.record_pairs(params, ds.dets, ds.gts, tconfig, pair_config(cfg.pairs))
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
        "epochs": result.history,
        "stages": _stage_summary(result.history),
        "checkpoints": str(ckpt),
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


def load_model(model_node: Any) -> lt.LearnedModel | None:
    """The trained model of ``model.checkpoint`` with the ``model.use_dc`` / ``model.use_ti`` switches,
    or None when ``model.checkpoint`` is null (the baseline)."""
    path = _get(model_node, "checkpoint")
    if not path:
        return None
    model = lt.load_for_tracking(path)
    return model.with_switches(_get(model_node, "use_dc"), _get(model_node, "use_ti"))


def run_learned_tracker(
    model: lt.LearnedModel, data_cfg: Any, ds: Any, params: Any, config: Any
) -> tuple[Any, dict[str, float]]:
    """Track ``ds`` with the learned modules in one compiled call (compile and run timed apart).

    Returns:
      (TrackOutputs with NumPy leaves [S, T, M, ...], {"compile_s", "run_s"}).
    """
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
