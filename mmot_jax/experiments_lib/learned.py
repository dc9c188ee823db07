"""The learned modules in the commands: the ``train`` command, and loading a checkpoint to track with.

``run_train(s, out_dir)``: load the train split, covariances (``covariance`` group, estimated on the
train split by default), run the baseline tracker and record the training examples
(:mod:`mmot_jax.nn.pairs`), read the per-detection features of the split (:mod:`mmot_jax.nn.inputs`),
train both stages with checkpoints under ``out_dir/checkpoints`` and write ``train_metrics.json``
(losses per stage and epoch, examples/s, pos/neg ratios, and ``data_guard``). KITTI's pair labels and
G4 targets use :func:`mmot_jax.nn.descriptors.training_gt` (the category plus the evaluator's neighbour
class); the covariances are estimated on the plain GT.

``load_model(model)`` + ``tracker_inputs(...)``: what the track command, the sweep and the ablation use
to track with a trained checkpoint (its switches, less those the data-sufficiency guard turns off:
:mod:`mmot_jax.nn.guard`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

from mmot_jax import covariance_source, datasets, runner
from mmot_jax import settings as st
from mmot_jax.config import Settings, as_dict
from mmot_jax.errors import InputError
from mmot_jax.io import atomic_write_json
from mmot_jax.nn import descriptors, guard, inputs
from mmot_jax.nn import learned_tracker as lt
from mmot_jax.nn import modules as mod
from mmot_jax.nn import pair_lists as pl
from mmot_jax.nn import pairs as pairs_lib
from mmot_jax.nn import train as train_lib
from mmot_jax.types import TrackerConfig, tracker_config, tracker_params

logger = logging.getLogger(__name__)


def load_model(model: st.ModelSettings | None) -> lt.LearnedModel | None:
    """The trained model of ``model.checkpoint`` with the ``use_dc`` / ``use_ti`` switches and
    ``ti_mode`` (None: as trained), less those the data-sufficiency guard switches off, or None when
    ``model.checkpoint`` is null (the baseline). The guard record is ``model.meta["tracking_guard"]``."""
    if model is None or not model.checkpoint:
        return None
    loaded = lt.load_for_tracking(model.checkpoint)
    loaded = loaded.with_switches(model.use_dc, model.use_ti, model.ti_mode)
    loaded, record = guard.apply_data_guard(loaded, str(model.checkpoint))
    loaded.meta["tracking_guard"] = record
    return loaded


@dataclasses.dataclass(frozen=True)
class PairRequest:
    """The pair-list settings of a run and the tracker settings its budget is sized for: the largest
    ``max_age`` and the lowest score floor the tracker runs with (a grid's extremes)."""

    settings: st.PairListSettings
    max_age: int
    min_score: float | None


def pair_request(s: Settings, max_age: int | None = None,
                 min_score: float | None = None) -> PairRequest | None:
    """The :class:`PairRequest` of ``s.model`` for ``s.tracker`` (or the given extremes of a grid);
    None (the model as it is) for settings without a tracker or a model group."""
    if (s.tracker is None and max_age is None) or not isinstance(s.model, st.PairListSettings):
        return None
    return PairRequest(s.model, s.tracker.max_age if max_age is None else int(max_age),
                       s.tracker.min_score if min_score is None else min_score)


def sized_for_data(model: lt.LearnedModel, request: PairRequest | None, ds: datasets.Dataset,
                   config: TrackerConfig) -> lt.LearnedModel:
    """``model`` sized for tracking ``ds`` (unchanged without a request): the valid detections
    encoded before the scans, a chunk of scenes together
    (:meth:`~mmot_jax.nn.learned_tracker.LearnedModel.sized_encoder`)
    and G2 / G3 on the candidate-pair list of ``request`` (the dense form with ``pair_list`` off or
    without the distance combination)."""
    if request is None:
        return model
    model = model.sized_encoder(ds.dets)
    if not request.settings.pair_list or not model.cfg.use_dc:
        return model.with_pairs(pl.DENSE)
    p = request.settings
    return model.sized_pairs(ds.dets, config, request.max_age, request.min_score, p.pair_budget, p.pair_gate)


def tracker_inputs(
    model: lt.LearnedModel | None, data: st.DataSettings, ds: datasets.Dataset, config: TrackerConfig,
    pairs: PairRequest | None = None,
) -> runner.TrackerInputs:
    """The tracker of a run: the learned modules of ``model`` on ``ds``'s features (G2 / G3 on the
    pair list of ``pairs``, :func:`sized_for_data`), or the baseline when there is no model or the
    guard left no switch on (the same rules, without encoding features nobody reads)."""
    if model is None or not guard.uses_learned_modules(model):
        return runner.baseline_inputs(config)
    feats = inputs.feature_inputs(data, ds, str(ds.split), train=False)
    return runner.learned_inputs(sized_for_data(model, pairs, ds, config), feats, config)


# The last split's recorded examples, keyed by the settings that determine them: the ablation job
# trains both modes (3d, 2d3d) on the same examples, recorded by the same baseline tracker.
_EXAMPLES_MEMO: dict[str, tuple] = {}


def training_examples(s: Settings) -> tuple[tuple, tuple[float, float, float]]:
    """(train split, covariance info, feature inputs, PairDataset) of ``s`` and the (start, loaded,
    recorded) times; a repeat call with the same data / covariance / tracker / pairs settings reuses
    the previous result (then all three times are equal: nothing was loaded or recorded)."""
    key = json.dumps({g: as_dict(getattr(s, g)) for g in ("data", "covariance", "tracker", "pairs")},
                     sort_keys=True, default=str)
    t0 = time.perf_counter()
    if key in _EXAMPLES_MEMO:
        return _EXAMPLES_MEMO[key], (t0, t0, t0)
    ds = datasets.load_data(s.data, train=True)
    if ds is None or not ds.metas:
        raise InputError("data: no training split to train the learned modules on")
    if s.tracker.distance != "mahalanobis":
        raise InputError(f"tracker.distance={s.tracker.distance!r}: training records Mahalanobis distances")
    cov, cov_info = covariance_source.resolve(s.covariance, s.data, ds.classes)
    config = tracker_config(s.tracker, len(ds.classes), ds.dets, cov=cov)
    params = tracker_params(cov, s.tracker)
    feats = inputs.feature_inputs(s.data, ds, ds.split, train=True)
    t1 = time.perf_counter()
    # KITTI: the pair labels and G4 targets also see the evaluator's neighbour class (Van for Car), so
    # the modules do not learn to drop tracks the evaluator counts; the covariances stay on ds.gts.
    gts = descriptors.training_gt(ds) if ds.name == datasets.KITTI else ds.gts
    examples = pairs_lib.record_pairs(params, ds.dets, gts, config, s.pairs)
    t2 = time.perf_counter()
    _EXAMPLES_MEMO.clear()  # one split at a time: the examples of a large world are hundreds of MB
    _EXAMPLES_MEMO[key] = (ds, cov_info, feats, examples)
    return _EXAMPLES_MEMO[key], (t0, t1, t2)


def _data_label(data: st.DataSettings, model_cfg: mod.ModelConfig) -> str:
    """A short name of what was trained, for the guard's warning (e.g. "kitti Cyclist, mode 2d3d")."""
    parts = [data.name, str(getattr(data, "category", "") or getattr(data, "preset", "") or "")]
    return f"{' '.join(p for p in parts if p)}, mode {model_cfg.mode}"


def _stage_summary(history: list[dict]) -> dict:
    out: dict[str, dict] = {}
    for h in history:
        stage = out.setdefault(str(h["stage"]), {"loss": [], "examples_per_s": []})
        stage["loss"].append(h["loss"])
        stage["examples_per_s"].append(h["examples_per_s"])
    return out


def run_train(s: Settings, out_dir: str | Path) -> dict:
    """The ``train`` command (see the module docstring). Returns the metrics dict it writes.

    Args:
      s: settings with data, tracker, covariance, model (LearnedModel), train, pairs and output
        (TrainOutput).
      out_dir: receives ``<output.checkpoints>/`` and ``<output.metrics>``.
    """
    if not isinstance(s.model, st.LearnedModel):
        raise InputError("model: training needs the module sizes (model=learned or model=learned_small)")
    out_dir = Path(out_dir)
    (ds, cov_info, feats, examples), (t0, t1, t2) = training_examples(s)
    model_cfg = inputs.model_config(s.model, feats)
    ckpt = out_dir / s.output.checkpoints
    result = train_lib.train(
        examples, feats.latents, feats.feature_fn, model_cfg, s.train, checkpoint_dir=ckpt,
        feature_params=feats.feature_params,
        extra_meta={"data": as_dict(s.data), "features": feats.description},
    )
    t3 = time.perf_counter()
    data_guard = result.data_stats["guard"]
    where = _data_label(s.data, model_cfg)
    message = guard.guard_message(data_guard, model_cfg.use_dc, model_cfg.use_ti, where)
    if message:
        logger.warning(message)
    counts = {k: mod.count_params(v) for k, v in result.params.items()}
    metrics = {
        "dataset": ds.name,
        "split": ds.split,
        "scenes": len(ds.metas),
        "model": dataclasses.asdict(model_cfg),
        "train": dataclasses.asdict(s.train),
        "features": feats.description,
        "parameters": {**counts, "total": sum(counts.values())},
        "data_stats": result.data_stats,
        # the data-sufficiency guard: which trained switches tracking will use (train.min_positive_*)
        "data_guard": {**data_guard, "warning": message},
        "epochs": result.history,
        "resumed_from_step": result.resumed_from,  # None: trained from scratch
        "stages": _stage_summary(result.history),
        "checkpoints": str(ckpt),
        "covariance": {k: v for k, v in cov_info.items() if k in ("source", "fallback")},
        "timing_s": {"load": t1 - t0, "record_pairs": t2 - t1, "train": t3 - t2},
        "device": runner.device_name(),
    }
    atomic_write_json(out_dir / s.output.metrics, metrics)
    return metrics

