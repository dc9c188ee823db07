"""Two-stage training of G1-G4 (paper §III-D) over padded frame batches.

Stage 1: G1 + G2 with BCE(D_feat, K) and G1 + G4 with BCE(P, P_target), summed (G1 is trained through
them, never alone). Stage 2: G1 and G2 frozen, G3 trained with L_coef (see :mod:`mmot_jax.nn.losses`).
Adam; one jit-compiled step per stage over a padded batch of frame examples; the batch order of epoch
e is a permutation seeded by (seed, e), so a run resumed from a checkpoint ends with the same weights
as an uninterrupted one. A checkpoint (params + optimizer state + config + metrics) is written after
every epoch.

Features: the examples only hold indices. ``latents`` is a pytree of [S, T, N, ...] per-detection
arrays (e.g. the synthetic world's compact latents, or KITTI descriptors) and ``feature_fn`` (static,
hashable) expands gathered rows inside jit: ``feature_fn(feature_params, rows) -> (F3D [..., C, S, S],
F2D [..., F])``, ``feature_params`` a traced pytree (e.g. the world's ``SyntheticFeatureSource``
projection matrices) or None.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from mmot_jax.errors import InputError
from mmot_jax.nn import checkpoint, losses
from mmot_jax.nn import modules as mod
from mmot_jax.nn.pairs import PairDataset, pair_list_size, take
from mmot_jax.settings import TrainConfig

logger = logging.getLogger(__name__)

STAGE1, STAGE2 = 1, 2
STAGE1_MODULES = ("g1", "g2", "g4")
STAGE2_MODULES = ("g3",)


@dataclasses.dataclass(frozen=True)
class RawFeatures:
    """feature_fn for latents that already are the features: {"f3d": [..., C, S, S], "f2d": [..., F]}."""

    def __call__(self, feature_params: Any, rows: dict) -> tuple[jax.Array, jax.Array]:
        return jnp.asarray(rows["f3d"], jnp.float32), jnp.asarray(rows["f2d"], jnp.float32)


@dataclasses.dataclass(frozen=True)
class SourceFeatures:
    """feature_fn of a :mod:`mmot_jax.data.features` FeatureSource passed as ``feature_params``."""

    def __call__(self, source: Any, rows: dict) -> tuple[jax.Array, jax.Array]:
        return source.expand(rows)


@dataclasses.dataclass
class TrainResult:
    params: dict
    history: list[dict]  # one entry per epoch: stage, epoch, losses, examples/s
    data_stats: dict
    resumed_from: int | None = None  # the checkpoint step training resumed from; None = from scratch


def schedule(model_cfg: mod.ModelConfig, train_cfg: TrainConfig) -> list[int]:
    """The stage of every global epoch: stage 1 if any of G2/G4 is on, stage 2 if G3 is on."""
    if not (model_cfg.use_dc or model_cfg.use_ti):
        raise InputError("model: nothing to train (use_dc and use_ti are both off)")
    stage2 = train_cfg.stage2_epochs if model_cfg.use_dc else 0
    return [STAGE1] * train_cfg.stage1_epochs + [STAGE2] * stage2


def split_params(params: dict, stage: int) -> tuple[dict, dict]:
    """(trainable, frozen) sub-dicts of the parameters for a stage."""
    names = STAGE1_MODULES if stage == STAGE1 else STAGE2_MODULES
    trainable = {k: v for k, v in params.items() if k in names}
    frozen = {k: v for k, v in params.items() if k not in names}
    return trainable, frozen


def _gather_features(latents: Any, feature_fn: Callable, batch: dict):
    """Raw features of the batch's detections [B, N] and of its tracks' source detections [B, M].

    ``latents`` = (feature_params, rows pytree [S, T, N, ...]).
    """
    fparams, latents = latents
    n = jax.tree.leaves(latents)[0].shape[2]
    s = batch["scene"]
    det = jax.tree.map(lambda x: x[s[:, None], batch["frame"][:, None], jnp.arange(n)[None, :]], latents)
    trk = jax.tree.map(lambda x: x[s[:, None], batch["trk_frame"], batch["trk_det"]], latents)
    return feature_fn(fparams, det), feature_fn(fparams, trk)


def _pair_rows(det_proj: jax.Array, trk_proj: jax.Array, batch: dict) -> tuple[jax.Array, jax.Array]:
    """The projections [P, K] of both sides of every listed pair (det [B, N, K], trk [B, M, K])."""
    return det_proj[batch["pair_b"], batch["pair_n"]], trk_proj[batch["pair_b"], batch["pair_m"]]


def _to_dense(values: jax.Array, batch: dict) -> jax.Array:
    """Scatter per-pair values [P] into [B, N, M] (0 off the list; pairs are unique, padding adds 0)."""
    dense = jnp.zeros(batch["pair_mask"].shape, values.dtype)
    values = jnp.where(batch["pair_valid"], values, 0.0)
    return dense.at[batch["pair_b"], batch["pair_n"], batch["pair_m"]].add(values)


def _project(modules, params, name, fused_d, fused_t):
    var = {"params": params[name]}
    return (
        modules[name].apply(var, fused_d, method="project_det"),
        modules[name].apply(var, fused_t, method="project_trk"),
    )


def stage1_loss(params: dict, batch: dict, latents: Any, weights: dict, cfg: mod.ModelConfig, feature_fn):
    """Stage-1 loss: BCE of G2 (if use_dc) + BCE of G4 (if use_ti). Returns (total, dict of parts).

    The G2 head runs on the batch's pair list only; the logits are scattered back to [B, N, M] for the
    masked loss (identical to the dense form on the recorded pairs).
    """
    (f3d_d, f2d_d), (f3d_t, f2d_t) = _gather_features(latents, feature_fn, batch)
    modules = mod.build_modules(cfg)
    fused_d = mod.fuse(params, cfg, f3d_d, f2d_d)
    parts = {}
    if cfg.use_dc:
        fused_t = mod.fuse(params, cfg, f3d_t, f2d_t)
        rows = _pair_rows(*_project(modules, params, "g2", fused_d, fused_t), batch)
        logits = modules["g2"].apply({"params": params["g2"]}, *rows, method="pair_logits")
        parts["feat"] = losses.feature_distance_loss(
            _to_dense(logits, batch), batch["positive"], batch["pair_mask"], weights["pair"]
        )
    if cfg.use_ti:
        init_logits = mod.birth_logits(params, cfg, fused_d, batch["det_score"])
        parts["init"] = losses.init_prob_loss(
            init_logits, batch["init_target"], batch["init_mask"], weights["init"]
        )
    total = sum(parts.values())
    return total, parts


def stage2_loss(
    params: dict,
    batch: dict,
    latents: Any,
    margins: losses.CoefficientMargins,
    cfg: mod.ModelConfig,
    feature_fn,
):
    """Stage-2 loss L_coef on the combined distance D = D_mah + alpha (D_feat - (0.5 + beta))."""
    (f3d_d, f2d_d), (f3d_t, f2d_t) = _gather_features(latents, feature_fn, batch)
    modules = mod.build_modules(cfg)
    fused_d = mod.fuse(params, cfg, f3d_d, f2d_d)
    fused_t = mod.fuse(params, cfg, f3d_t, f2d_t)
    rows2 = _pair_rows(*_project(modules, params, "g2", fused_d, fused_t), batch)
    rows3 = _pair_rows(*_project(modules, params, "g3", fused_d, fused_t), batch)
    d_feat = jax.nn.sigmoid(modules["g2"].apply({"params": params["g2"]}, *rows2, method="pair_logits"))
    alpha, beta = modules["g3"].apply({"params": params["g3"]}, *rows3, method="pair_coefficients")
    d_mah = batch["d_mah"][batch["pair_b"], batch["pair_n"], batch["pair_m"]]
    d = _to_dense(mod.combined_distance(d_mah, d_feat, alpha, beta), batch)
    parts = losses.coefficient_loss(d, batch["positive"], batch["pair_mask"], margins)
    total = parts.pop("total")
    return total, parts


@functools.cache
def _adam(learning_rate: float) -> optax.GradientTransformation:
    return optax.adam(learning_rate)


def make_optimizer(train_cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam at the configured rate. Cached per rate: the optimizer is a static argument of
    :func:`train_step`, so a fresh object per ``train()`` call would recompile both stage steps."""
    return _adam(float(train_cfg.learning_rate))


@functools.partial(jax.jit, static_argnames=("stage", "cfg", "feature_fn", "tx"))
def train_step(trainable, opt_state, frozen, batch, latents, aux, stage, cfg, feature_fn, tx):
    """One Adam step of a stage on a padded batch. ``aux``: class weights (stage 1) or margins (stage 2).

    Returns (trainable, opt_state, total loss [], dict of loss parts).
    """

    def loss_fn(tr):
        params = {**frozen, **tr}
        if stage == STAGE1:
            return stage1_loss(params, batch, latents, aux, cfg, feature_fn)
        return stage2_loss(params, batch, latents, aux, cfg, feature_fn)

    (total, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
    updates, opt_state = tx.update(grads, opt_state, trainable)
    return optax.apply_updates(trainable, updates), opt_state, total, parts


def data_guard(stats: dict, train_cfg: TrainConfig) -> dict:
    """Whether each learned switch had enough positive training examples to be used when tracking.

    A module trained from a handful of positives can be far worse than the rule it replaces (KITTI
    Cyclist: G4 from 17 positive births gave P > 0.5 to 0.6 % of the val detections, so almost no
    track was born). Below the configured count the switch is off at tracking time and the tracker
    uses the baseline rule (Mahalanobis cost / every unmatched detection starts a track).

    Args:
      stats: :meth:`mmot_jax.nn.pairs.PairDataset.stats` of the training examples
        (``pairs_pos``, ``init_pos``).
      train_cfg: the thresholds ``min_positive_pairs``, ``min_positive_births``.
    Returns:
      {"use_dc": bool, "use_ti": bool, "pairs_pos", "init_pos", "min_positive_pairs",
      "min_positive_births"}: a switch is usable iff its count >= its threshold.
    """
    pairs_pos, init_pos = int(stats["pairs_pos"]), int(stats["init_pos"])
    return {
        "use_dc": pairs_pos >= int(train_cfg.min_positive_pairs),
        "use_ti": init_pos >= int(train_cfg.min_positive_births),
        "pairs_pos": pairs_pos,
        "init_pos": init_pos,
        "min_positive_pairs": int(train_cfg.min_positive_pairs),
        "min_positive_births": int(train_cfg.min_positive_births),
    }


def guard_reasons(guard: dict, use_dc: bool = True, use_ti: bool = True) -> list[str]:
    """What :func:`data_guard` switches off among the requested switches, one phrase each."""
    out = []
    if use_dc and not guard["use_dc"]:
        out.append(
            f"distance combination (G2+G3) off: {guard['pairs_pos']} positive pairs "
            f"< train.min_positive_pairs={guard['min_positive_pairs']}"
        )
    if use_ti and not guard["use_ti"]:
        out.append(
            f"track initialisation (G4) off: {guard['init_pos']} positive births "
            f"< train.min_positive_births={guard['min_positive_births']}"
        )
    return out


def class_weights(ds: PairDataset, train_cfg: TrainConfig) -> dict:
    """Balancing weights of the rare class: positives of G2 pairs, and G4 target-1 detections."""
    st = ds.stats()
    return {
        "pair": losses.balanced_pos_weight(st["pairs_pos"], st["pairs_neg"], train_cfg.max_pos_weight),
        "init": losses.balanced_pos_weight(st["init_pos"], st["init_neg"], train_cfg.max_pos_weight),
    }


def _batches(num: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """Index batches of epoch ``epoch``: a (seed, epoch)-seeded permutation, the last batch padded by
    wrapping (its padded rows are masked out through ``_mask_padding``)."""
    order = np.random.default_rng([seed, epoch]).permutation(num)
    out = []
    for lo in range(0, num, batch_size):
        idx = order[lo : lo + batch_size]
        out.append(idx)
    return out


def _padded_batch(ds: PairDataset, idx: np.ndarray, batch_size: int, num_pairs: int) -> dict:
    return take(ds, np.resize(idx, batch_size), num_pairs, num_real=len(idx))


def abstract_state(model_cfg: mod.ModelConfig, train_cfg: TrainConfig, stage: int) -> dict:
    """ShapeDtypeStruct tree of {"params", "opt_state"} as saved after an epoch of ``stage``."""

    def build():
        params = mod.init_params(jax.random.key(train_cfg.seed), model_cfg)
        trainable, _ = split_params(params, stage)
        return {"params": params, "opt_state": make_optimizer(train_cfg).init(trainable)}

    return jax.eval_shape(build)


def configs_from_meta(meta: dict, where: str) -> tuple[mod.ModelConfig, TrainConfig]:
    try:
        # Checkpoints written before G4 read the score have no "g4_score": their G4 is the paper's.
        model = {"g4_score": False, **meta["model"]}
        return mod.ModelConfig(**model), TrainConfig(**meta["train"])
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{where}: checkpoint meta has an unusable config ({err})") from None


def train(
    ds: PairDataset,
    latents: Any,
    feature_fn: Callable,
    model_cfg: mod.ModelConfig,
    train_cfg: TrainConfig,
    checkpoint_dir: str | Path | None = None,
    stop_after: int | None = None,
    extra_meta: dict | None = None,
    feature_params: Any = None,
) -> TrainResult:
    """Train G1-G4 in two stages; resume from ``checkpoint_dir`` if it holds a checkpoint.

    Args:
      ds: recorded training examples (:func:`mmot_jax.nn.pairs.record_pairs`).
      latents: pytree of [S, T, N, ...] per-detection arrays the examples index.
      feature_fn: static hashable callable (feature_params, rows) -> (F3D, F2D).
      model_cfg, train_cfg: configs (static).
      checkpoint_dir: where to write (and resume from) orbax checkpoints; None = no checkpoints.
      stop_after: stop after this many global epochs (simulates an interruption; tests resume).
      extra_meta: JSON-able data stored in each checkpoint's meta (e.g. the data config).
      feature_params: traced pytree handed to ``feature_fn`` (e.g. a FeatureSource), or None.
    Returns:
      TrainResult(params, per-epoch history, data statistics incl. the class weights).
    """
    if len(ds) == 0:
        raise InputError("training data: no recorded pair or G4 example (empty train split?)")
    stages = schedule(model_cfg, train_cfg)
    weights = class_weights(ds, train_cfg)
    stats = {**ds.stats(), "pos_weight_pair": weights["pair"], "pos_weight_init": weights["init"]}
    max_neg = losses.max_negatives_per_row(ds.positive, ds.pair_mask)
    stats["max_negatives_per_row"] = max_neg  # the exact static bound of the stage-2 contrast rows
    stats["guard"] = data_guard(stats, train_cfg)  # read back from the checkpoint meta when tracking
    margins = losses.CoefficientMargins.create(
        train_cfg.threshold, train_cfg.c_contr, train_cfg.c_pos, train_cfg.c_neg, max_negatives=max_neg
    )
    aux = {STAGE1: jax.tree.map(jnp.float32, weights), STAGE2: margins}
    tx = make_optimizer(train_cfg)
    # every epoch's batches are a deterministic function of (seed, epoch): size the static pair list
    # by the largest of them (no recompiles, and far less padding than batch_size x largest example)
    epoch_batches = [_batches(len(ds), train_cfg.batch_size, train_cfg.seed, e) for e in range(len(stages))]
    num_pairs = pair_list_size(ds, train_cfg.batch_size, [b for bs in epoch_batches for b in bs])
    latents = (feature_params, jax.tree.map(jnp.asarray, latents))

    params = mod.init_params(jax.random.key(train_cfg.seed), model_cfg)
    opt_state, history, done, resumed_from = None, [], 0, None
    mgr = None
    if checkpoint_dir is not None:
        if checkpoint.latest_step(checkpoint_dir) is not None:
            where = str(checkpoint_dir)

            def abstract(meta):
                m_cfg, t_cfg = configs_from_meta(meta, where)
                if m_cfg != model_cfg:
                    raise InputError(
                        f"{where}: checkpoint model config {m_cfg} differs from the requested {model_cfg}"
                    )
                return abstract_state(m_cfg, t_cfg, stages[meta["epochs_done"] - 1])

            state, meta, done = checkpoint.restore(checkpoint_dir, abstract)
            params, opt_state, history = state["params"], state["opt_state"], list(meta.get("history", []))
            resumed_from = done
            rest = "nothing left to train" if done >= len(stages) else f"continuing with epoch {done + 1}"
            logger.info("resumed from %s at step %d of %d (%s)", checkpoint_dir, done, len(stages), rest)
        mgr = checkpoint.manager(checkpoint_dir, max_to_keep=train_cfg.max_to_keep)
    meta_base = {
        "model": dataclasses.asdict(model_cfg),
        "train": dataclasses.asdict(train_cfg),
        "data_stats": stats,
        **(extra_meta or {}),
    }
    end = len(stages) if stop_after is None else min(stop_after, len(stages))
    try:
        for epoch in range(done, end):
            stage = stages[epoch]
            trainable, frozen = split_params(params, stage)
            if epoch == 0 or stages[epoch - 1] != stage:
                opt_state = tx.init(trainable)  # a new stage starts its own Adam moments
            sums: dict[str, float] = {}
            steps, examples, t_steady, n_steady = 0, 0, 0.0, 0
            idx_batches = epoch_batches[epoch]
            bar = tqdm(
                idx_batches,
                desc=f"stage {stage} epoch {epoch + 1}/{len(stages)}",
                disable=not train_cfg.progress,
                leave=False,
            )
            for i, idx in enumerate(bar):
                batch = _padded_batch(ds, idx, train_cfg.batch_size, num_pairs)
                t0 = time.perf_counter()
                trainable, opt_state, total, parts = train_step(
                    trainable, opt_state, frozen, batch, latents, aux[stage], stage, model_cfg, feature_fn, tx
                )
                total = float(total)  # blocks: the step time below is the real one
                if i > 0:  # the first step of an epoch may compile
                    t_steady += time.perf_counter() - t0
                    n_steady += len(idx)
                for k, v in {"loss": total, **{k: float(v) for k, v in parts.items()}}.items():
                    sums[k] = sums.get(k, 0.0) + v * len(idx)
                steps += 1
                examples += len(idx)
                bar.set_postfix(loss=f"{total:.4f}")
            params = {**frozen, **trainable}
            entry = {
                "stage": stage,
                "epoch": epoch + 1,
                "steps": steps,
                "examples": examples,
                **{k: v / examples for k, v in sums.items()},
                "examples_per_s": n_steady / t_steady if t_steady > 0 else None,
            }
            history.append(entry)
            if mgr is not None:
                meta = {**meta_base, "epochs_done": epoch + 1, "stage": stage, "history": history}
                checkpoint.save(mgr, epoch + 1, {"params": params, "opt_state": opt_state}, meta)
    finally:
        if mgr is not None:
            mgr.close()
    return TrainResult(params=params, history=history, data_stats=stats, resumed_from=resumed_from)
