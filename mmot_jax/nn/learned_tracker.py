"""The learned path inside the core tracker (its hooks): G2 + G3 combine the cost, G4 gates births.

Per frame, inside the same ``lax.scan`` as the baseline: the frame's per-detection latents are
expanded to (F3D, F2D) by the feature function, fused by G1 and projected once per detection
(:func:`mmot_jax.nn.modules.encode_detections`). The core tracker stores each track's copy of the
:class:`~mmot_jax.nn.modules.DetectionEncoding` row of its last matched detection (set at birth,
replaced on a match); the cost hook reads the track-side projections of that row, so a frame costs
N encodings + one [N, M, K] broadcast-add and the small MLP, never N x M raw feature pairs.

Switches (the paper's Table IV rows): ``use_dc`` — D = D_mah + alpha (D_feat - (0.5 + beta)) replaces
the Mahalanobis cost and is gated with the same threshold T; ``use_ti`` — an unmatched detection
starts a track iff G4's P > 0.5, and with ``ti_mode="paper"`` (the default) that track is reported from
its first frame (G4's decision replaces the min_hits probation, as in the paper); ``ti_mode="gate"``
keeps the probation (G4 as a gate in front of the PT-2020 rule). Mode "3d" / "2d3d" is the model's
(whether G1 fuses F2D).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import lifecycle, tracker
from mmot_jax.errors import InputError
from mmot_jax.nn import checkpoint
from mmot_jax.nn import modules as mod
from mmot_jax.nn import pair_lists as pl
from mmot_jax.nn import train as train_lib
from mmot_jax.types import Detections, TrackerConfig, TrackerParams, TrackOutputs

# Scenes vectorised together by the learned track_batch. Smaller than the core's chunk: a scene's
# learned working set is ~40x larger (two [N, M, K] pairwise tensors + the G1 hidden layer per frame).
DEFAULT_SCENE_CHUNK = 8


@dataclasses.dataclass(frozen=True)
class CombineCost:
    """Cost hook: D [N, M] -> D + alpha (D_feat - (0.5 + beta)) with the stored track projections.

    With a pair budget (``plan.budget``) G2 / G3 run on the frame's listed candidate pairs only
    (:mod:`mmot_jax.nn.pair_lists`); every other pair gets +inf. Returns (cost [N, M], pairs that did
    not fit the budget [] int32, or None for the dense form; with ``plan.audit``, the admissible pairs
    of the dense form that the list lost instead).
    """

    cfg: mod.ModelConfig
    plan: pl.PairPlan = pl.DENSE

    def __call__(self, cost, det_feat, trk_feat, ctx):
        trk = mod.track_encoding(trk_feat)
        if self.plan.budget is None:
            return mod.combine(ctx.hook_params, self.cfg, cost, det_feat, trk), None
        listed = ctx.candidates
        if self.plan.gate_scale is not None:
            listed = listed & (cost < self.plan.gate_scale * ctx.gate)
        pairs, dropped = pl.select_pairs(listed, self.plan.budget)
        # The pairwise MLPs on the listed prefix only (a frame's pairs are a fraction of the budget),
        # pooled over the scenes of a vectorised chunk (pair_lists.map_gathered_prefix).
        tables = {"det": det_feat, "trk": trk, "d_mah": cost}
        rows = {"det": pairs.det, "trk": pairs.trk, "d_mah": (pairs.det, pairs.trk)}
        values = pl.map_gathered_prefix(self._pair_costs, ctx.hook_params, tables, rows,
                                        jnp.sum(pairs.valid, dtype=jnp.int32), self.plan.block)
        combined = pl.scatter_costs(values, pairs, cost.shape)
        if self.plan.audit:  # admissible pairs of the dense form that the list lost
            dense = mod.combine(ctx.hook_params, self.cfg, cost, det_feat, trk)
            lost = ctx.candidates & (dense < ctx.gate) & ~(combined < ctx.gate)
            dropped = jnp.sum(lost, dtype=jnp.int32)
        return combined, dropped

    def _pair_costs(self, hook_params, rows):
        return mod.combine_rows(hook_params, self.cfg, rows["d_mah"], rows["det"], rows["trk"])


@dataclasses.dataclass(frozen=True)
class BirthProb:
    """Birth hook: P [N] = sigmoid(G4 logit) of each detection."""

    def __call__(self, det_feat, ctx):
        return jax.nn.sigmoid(det_feat.init_logit)


def make_hooks(cfg: mod.ModelConfig, plan: pl.PairPlan = pl.DENSE) -> tracker.Hooks:
    """Static tracker hooks of a model config (``use_dc`` -> cost hook, on the pair list of ``plan``;
    ``use_ti`` -> birth hook that confirms its births when ``ti_mode`` is "paper")."""
    return tracker.Hooks(
        combine_cost=CombineCost(cfg, plan) if cfg.use_dc else None,
        birth_prob=BirthProb() if cfg.use_ti else None,
        birth_confirms=bool(cfg.use_ti and cfg.ti_mode == "paper"),
    )


@dataclasses.dataclass
class LearnedModel:
    """A trained model ready for tracking (what :func:`load_for_tracking` returns)."""

    params: dict  # {"g1"?, "g2"?, "g3"?, "g4"?} flax params
    cfg: mod.ModelConfig  # static; use_dc / use_ti may be switched off with :meth:`with_switches`
    meta: dict  # the checkpoint's meta (training config, data stats, history)
    pairs: pl.PairPlan = pl.DENSE  # static: G2 / G3 on a candidate-pair list (:meth:`with_pairs`)
    encode_rows: int | None = None  # static: valid detections encoded before the scan (sized_encoder)

    @property
    def hooks(self) -> tracker.Hooks:
        return make_hooks(self.cfg, self.pairs)

    @functools.cached_property
    def tracking_params(self) -> dict:
        """The weights the tracker runs with: :attr:`params` plus the folded per-detection encoder
        (:func:`mmot_jax.nn.modules.tracking_params`, formed once per model)."""
        return _tracking_params(self.params, self.cfg)

    def with_pairs(self, plan: pl.PairPlan) -> LearnedModel:
        """The same model with the pairwise terms evaluated on the pair list of ``plan``."""
        return self._replace_static(pairs=plan)

    def sized_encoder(self, dets: Detections, scene_chunk: int | None = DEFAULT_SCENE_CHUNK,
                      memory_bytes: int = 1 << 30) -> LearnedModel:
        """The model encoding each scene's valid detections before its scan (``encode_rows``: the most
        valid detections of a scene of ``dets``, rounded up to :data:`ENCODE_BLOCK`), or in the scan
        (None) when the scenes' encodings [T, N, 4K + 1] of one chunk would exceed ``memory_bytes``."""
        valid = np.asarray(dets.valid, bool)
        t, n = valid.shape[-2:]
        width = 4 * self.cfg.conv_channels * self.cfg.use_dc + 1
        chunk = valid.shape[0] if scene_chunk is None else min(scene_chunk, valid.shape[0])
        rows = None
        if chunk * t * n * width * 4 <= memory_bytes:
            most = int(valid.reshape(valid.shape[0], -1).sum(axis=1).max(initial=0))
            rows = max(ENCODE_BLOCK, -(-most // ENCODE_BLOCK) * ENCODE_BLOCK)
        return self._replace_static(encode_rows=rows)

    def _replace_static(self, **changes: Any) -> LearnedModel:
        """dataclasses.replace of static fields, keeping the folded encoder (same weights)."""
        new = dataclasses.replace(self, **changes)
        if "tracking_params" in self.__dict__:
            new.__dict__["tracking_params"] = self.__dict__["tracking_params"]
        return new

    def sized_pairs(self, dets: Detections, config: TrackerConfig, max_age: int, min_score: float | None,
                    budget: int | None = None, gate_scale: float | None = None) -> LearnedModel:
        """The model with a pair list for tracking ``dets`` (host arrays [S, T, N, ...]).

        ``budget`` None sizes it from the data (:func:`mmot_jax.nn.pair_lists.class_pair_bound` with
        the largest ``max_age`` and lowest score floor the tracker will run with): no frame can
        overflow it, so without ``gate_scale`` the costs equal the dense form's. The dense form is
        kept when the list would not be smaller.
        """
        if budget is None:
            active = lifecycle.active_detections(dets, min_score)
            bound = pl.class_pair_bound(active, dets.label, dets.frame_valid, max_age, config.capacity)
            n = int(np.asarray(dets.valid).shape[-1])
            budget = pl.sized_budget(bound, n, config.capacity)
            if budget is None and gate_scale is None:
                return self.with_pairs(pl.DENSE)
            budget = budget or n * config.capacity
        return self.with_pairs(pl.PairPlan(int(budget), gate_scale))

    def with_switches(
        self, use_dc: bool | None = None, use_ti: bool | None = None, ti_mode: str | None = None
    ) -> LearnedModel:
        """The same weights with distance combination / track initialisation switched (ablation rows),
        and G4's decision entering the life cycle as ``ti_mode`` (None: unchanged).

        Raises InputError when a switch asks for a module the checkpoint was not trained with, or for
        an unknown ``ti_mode``.
        """
        dc = self.cfg.use_dc if use_dc is None else bool(use_dc)
        ti = self.cfg.use_ti if use_ti is None else bool(use_ti)
        if (dc and not self.cfg.use_dc) or (ti and not self.cfg.use_ti):
            raise InputError(
                f"model: switches use_dc={dc}, use_ti={ti} need modules the checkpoint lacks "
                f"(trained with use_dc={self.cfg.use_dc}, use_ti={self.cfg.use_ti})"
            )
        mode = self.cfg.ti_mode if ti_mode is None else str(ti_mode)
        if mode not in mod.TI_MODES:
            raise InputError(f"model.ti_mode: expected one of {list(mod.TI_MODES)}, got {mode!r}")
        cfg = dataclasses.replace(self.cfg, use_dc=dc, use_ti=ti, ti_mode=mode)
        keep = set(mod.build_modules(cfg))
        return LearnedModel({k: v for k, v in self.params.items() if k in keep}, cfg, self.meta, self.pairs,
                            self.encode_rows)


@functools.partial(jax.jit, static_argnames="cfg")
def _tracking_params(params: dict, cfg: mod.ModelConfig) -> dict:
    return mod.tracking_params(params, cfg)


def load_for_tracking(checkpoint_dir: str | Path, step: int | None = None) -> LearnedModel:
    """Load the trained modules of ``OUT/checkpoints`` (the latest step by default) for tracking.

    Usage (e.g. in experiments/track.py with ``model.checkpoint=OUT/checkpoints``)::

        model = load_for_tracking(cfg.model.checkpoint)
        out = track_batch(params, dets, config, model, latents, feature_fn)

    Raises:
      InputError: missing, partial, corrupt or incompatible checkpoint (the folder is named).
    """
    where = str(checkpoint_dir)

    def abstract(meta):
        m_cfg, t_cfg = train_lib.configs_from_meta(meta, where)
        stages = train_lib.schedule(m_cfg, t_cfg)
        return train_lib.abstract_state(m_cfg, t_cfg, stages[meta["epochs_done"] - 1])

    state, meta, _ = checkpoint.restore(checkpoint_dir, abstract, step)
    m_cfg, _ = train_lib.configs_from_meta(meta, where)
    return LearnedModel(params=state["params"], cfg=m_cfg, meta=meta)


def _encoding_template(cfg: mod.ModelConfig, n: int) -> mod.DetectionEncoding:
    k_dc = cfg.conv_channels if cfg.use_dc else 0
    z = jnp.zeros((n, k_dc), jnp.float32)
    return mod.DetectionEncoding(
        g2_det=z, g2_trk=z, g3_det=z, g3_trk=z, init_logit=jnp.zeros((n,), jnp.float32)
    )


def track_scene(
    params: TrackerParams,
    dets: Detections,
    config: TrackerConfig,
    cfg: mod.ModelConfig,
    model_params: dict,
    latents: Any,
    feature_fn: Callable,
    feature_params: Any = None,
    plan: pl.PairPlan = pl.DENSE,
    encode_rows: int | None = None,
) -> TrackOutputs:
    """Track one scene with the learned hooks: scan over frames, encoding each frame's detections
    (in the scan, or with ``encode_rows`` all of the scene's valid detections at once before it).

    Args:
      params: tracker parameters (traced).
      dets: Detections [T, N, ...] of one scene.
      config: static tracker config.
      cfg: static model config (switches included).
      model_params: trained module parameters (traced): ``LearnedModel.tracking_params`` (with the
        folded encoder) or the module parameters themselves.
      latents: pytree of [T, N, ...] per-detection latents.
      feature_fn: static (feature_params, rows [N, ...]) -> (F3D [N, C, S, S], F2D [N, F]).
      feature_params: traced pytree for ``feature_fn`` (e.g. a FeatureSource) or None.
      plan: static pair list of the pairwise terms (:class:`mmot_jax.nn.pair_lists.PairPlan`).
      encode_rows: static; None: encode each frame's N detection slots inside the scan. An int R (a
        multiple of :data:`ENCODE_BLOCK`, at least the scene's valid detections,
        :meth:`LearnedModel.sized_encoder`): encode only the valid detections, in blocks of
        :data:`ENCODE_BLOCK` rows before the scan, only the blocks they fill (no work on padding
        slots, larger products).
    Returns:
      TrackOutputs [T, M, ...] (pair_overflow [T] with a pair budget).
    """
    encode = functools.partial(_encode_rows, model_params, cfg, feature_fn, feature_params)
    if encode_rows is None:
        return _scan(params, dets, config, cfg, model_params, plan, latents,
                     lambda frame, lat: encode(lat, frame.score))
    encodings = _encode_valid(encode, latents, dets.score, dets.valid, encode_rows)
    return _scan(params, dets, config, cfg, model_params, plan, encodings, _pre_encoded)


def _scan(params: TrackerParams, dets: Detections, config: TrackerConfig, cfg: mod.ModelConfig,
          model_params: dict, plan: pl.PairPlan, xs: Any, frame_encoding: Callable) -> TrackOutputs:
    """The scan of one scene with the learned hooks: dets [T, N, ...] and per-frame inputs xs (leaves
    [T, ...]); ``frame_encoding(frame, x)`` gives the frame's DetectionEncoding [N] (encoded in the
    scan from latents, or made before it, :func:`_pre_encoded`)."""
    hooks = make_hooks(cfg, plan)
    state = tracker.init_state(params, config, _encoding_template(cfg, dets.valid.shape[-1]), hooks)

    def body(state, inputs):
        frame, x = inputs
        return tracker.step(params, state, frame, config, hooks, frame_encoding(frame, x), model_params)

    _, outs = jax.lax.scan(body, state, (dets, xs))
    return outs


def _pre_encoded(frame: Detections, encoding: mod.DetectionEncoding) -> mod.DetectionEncoding:
    """The frame encoding of :func:`_scan` when the scene was encoded before the scan."""
    return encoding


def track_chunk(
    params: TrackerParams,
    dets: Detections,
    config: TrackerConfig,
    cfg: mod.ModelConfig,
    model_params: dict,
    latents: Any,
    feature_fn: Callable,
    feature_params: Any = None,
    plan: pl.PairPlan = pl.DENSE,
    encode_rows: int | None = None,
) -> TrackOutputs:
    """:func:`track_scene` over a chunk of C scenes vectorised together, with the chunk's valid
    detections encoded jointly before the scans (``encode_rows`` set): outside the vmap the encoder's
    loop runs exactly the blocks the chunk's detections fill, where scene by scene every scene ran
    the blocks of the chunk's fullest one. Same outputs as ``jax.vmap(track_scene)``.

    Shapes: dets [C, T, N, ...], latents leaves [C, T, N, ...] -> TrackOutputs [C, T, M, ...].
    ``encode_rows`` is per scene (:meth:`LearnedModel.sized_encoder`): the chunk's buffer holds C times
    as many rows, so any C scenes fit.
    """
    if encode_rows is None:
        one = functools.partial(track_scene, config=config, cfg=cfg, feature_fn=feature_fn,
                                feature_params=feature_params, plan=plan)
        return jax.vmap(lambda d, la: one(params, d, model_params=model_params, latents=la))(dets, latents)
    encode = functools.partial(_encode_rows, model_params, cfg, feature_fn, feature_params)
    num = dets.valid.shape[0]
    encodings = _encode_valid(encode, latents, dets.score, dets.valid, num * encode_rows)

    def scene(d, e):
        return _scan(params, d, config, cfg, model_params, plan, e, _pre_encoded)

    return jax.vmap(scene)(dets, encodings)


# Rows encoded together before the scan: it bounds the expanded features in memory, and a scene pays
# for at most one partly filled block (pair_lists.map_prefix).
ENCODE_BLOCK = 128


def _encode_rows(model_params, cfg, feature_fn, feature_params, rows, score) -> mod.DetectionEncoding:
    """Encoding [R] of latent rows [R, ...] with scores [R]."""
    f3d, f2d = feature_fn(feature_params, rows)
    return mod.encode_for_tracking(model_params, cfg, f3d, f2d, score)


def _encode_valid(encode: Callable, latents: Any, score: jax.Array, valid: jax.Array,
                  rows: int, block: int = ENCODE_BLOCK) -> mod.DetectionEncoding:
    """Encodings [..., T, N] of the valid detections of one scene (or of a chunk of scenes, leading
    axes [...]): zero in the other slots, which no step reads (a pair or a birth needs an active
    detection). ``rows`` static >= their count.

    Shapes: latents leaves [..., T, N, ...], score / valid [..., T, N]. ``block``: static rows per trip
    of the encoder (:func:`mmot_jax.nn.pair_lists.map_prefix`).
    """
    lead, size = valid.shape, valid.size
    index = jnp.nonzero(valid.reshape(-1), size=rows, fill_value=0)[0]  # [R] valid slots first
    count = jnp.sum(valid, dtype=jnp.int32)
    listed = jnp.arange(rows) < count
    gather = lambda x: x.reshape(size, *x.shape[len(lead):])[index]  # noqa: E731
    # blocks past the valid count are not encoded (they stay zero and are never scattered)
    enc = pl.map_prefix(lambda xs: encode(*xs), (jax.tree.map(gather, latents), gather(score)), count, block)
    target = jnp.where(listed, index, size)  # the unlisted tail: dropped by the scatter

    def scatter(flat):
        out = jnp.zeros((size, *flat.shape[1:]), flat.dtype).at[target].set(flat, mode="drop")
        return out.reshape(*lead, *flat.shape[1:])

    return jax.tree.map(scatter, enc)


@functools.partial(jax.jit, static_argnames=("config", "cfg", "feature_fn", "scene_chunk", "plan",
                                             "encode_rows"))
def _track_batch(params, dets, config, cfg, model_params, latents, feature_fn, feature_params, scene_chunk,
                 plan, encode_rows):
    fn = functools.partial(track_chunk, config=config, cfg=cfg, feature_fn=feature_fn,
                           feature_params=feature_params, plan=plan, encode_rows=encode_rows)
    chunk = lambda xs: fn(params, xs[0], model_params=model_params, latents=xs[1])  # noqa: E731
    return tracker.map_chunks(chunk, (dets, latents), scene_chunk)


def track_batch(
    params: TrackerParams,
    dets: Detections,
    config: TrackerConfig,
    model: LearnedModel,
    latents: Any,
    feature_fn: Callable,
    feature_params: Any = None,
    scene_chunk: int | None = DEFAULT_SCENE_CHUNK,
) -> TrackOutputs:
    """Track a padded batch of scenes with the learned modules in one compiled call.

    As :func:`mmot_jax.tracker.track_batch`, scenes are vectorised ``scene_chunk`` at a time and the
    chunks run one after the other inside the compiled call (outputs do not depend on the chunking).

    Args:
      params: tracker parameters shared by all scenes (Mahalanobis distance: D_mah is what G3 combines).
      dets: Detections [S, T, N, ...].
      config: static tracker config.
      model: :func:`load_for_tracking` result (optionally ``.with_switches(...)``).
      latents: pytree of [S, T, N, ...] per-detection latents aligned with ``dets``.
      feature_fn: static hashable (feature_params, rows) -> (F3D, F2D).
      feature_params: traced pytree for ``feature_fn`` (e.g. a FeatureSource) or None.
      scene_chunk: static; scenes per vectorised chunk (None: all).
    Returns:
      TrackOutputs [S, T, M, ...].
    """
    if model.cfg.use_dc and config.distance != "mahalanobis":
        raise InputError(
            f"tracker.distance: the learned distance combination needs mahalanobis, got {config.distance!r}"
        )
    if not isinstance(dets.box, jax.core.Tracer):
        tracker.validate_detections(dets, config)
    dets = jax.tree.map(jnp.asarray, dets)
    latents = jax.tree.map(jnp.asarray, latents)
    return _track_batch(params, dets, config, model.cfg, model.tracking_params, latents, feature_fn,
                        feature_params, scene_chunk, model.pairs, model.encode_rows)
