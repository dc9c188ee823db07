"""One tracking runner: every command's compiled call, its scene layout, and its timing.

Every path that tracks a padded batch — ``experiments/track.py`` (baseline or learned), the ablation
rows, the sweep's pointwise check and both grid layouts — goes through the pieces here:

- a per-scene tracking function ``scene_fn(params, scene dets [T, ...], scene aux, shared aux) ->
  TrackOutputs [T, ...]`` with its traced extra inputs (:class:`TrackerInputs`: none for the baseline;
  the latents and the model weights for the learned modules, passed as arguments so that the weights are
  not baked into the program);
- :func:`batched`: that function over the scenes of a batch in the layout of ``run.batch_mode``
  (:func:`mmot_jax.tracker.map_scenes`: ``chunk`` scenes vectorised together, ``vmap`` all at once,
  ``map`` one at a time), or the tracker's own chunk function over the same groups
  (``TrackerInputs.chunk_fn``, :func:`mmot_jax.tracker.map_chunks`);
- :func:`compile_timed` / :func:`timed_call`: one compiled call, compile and steady state timed apart.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import lanes, program_cache, tracker
from mmot_jax.errors import InputError
from mmot_jax.settings import RunSettings
from mmot_jax.types import Detections, TrackerConfig, TrackerParams, TrackOutputs

if TYPE_CHECKING:
    from mmot_jax.nn.learned_tracker import LearnedModel

# XLA options of the packed-lane program (track.py on KITTI). LLVM at optimisation level 1 instead of
# XLA's default 3: on the 2-core machine the KITTI Car val lane program (4 x 1,059 frames, N 24, M 64)
# compiled in 2.09-2.13 s instead of 2.53-2.66 s, its steady state 7 % slower (0.31 vs 0.29 s) and its
# outputs bit-identical (2026-12-22, benchmarks/RESULTS.md): a cold run gains 0.45 s, a warm one loses
# 0.02 s. Not for the nuScenes-sized batch, where it saved 0.1-0.3 s of compile and cost 5 % of the
# steady state.
LANE_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}

# (params, scene dets [T, ...], scene aux [T, ...] or None, shared aux) -> TrackOutputs [T, ...]
SceneFn = Callable[[TrackerParams, Detections, Any, Any], TrackOutputs]
# (params, lane dets [T_lane, K, ...] time-major, reset [T_lane, K], shared aux) -> TrackOutputs
# [T_lane, K, ...] or their tracker.PackedOutputs: every lane of a packed batch in one call
# (mmot_jax.lanes; tracker.unpack_outputs on the host)
LaneFn = Callable[[TrackerParams, Detections, Any, Any], Any]


@dataclasses.dataclass(frozen=True)
class TrackerInputs:
    """A per-scene tracker and its traced extra inputs.

    Attributes:
      scene_fn: static per-scene tracking function (:data:`SceneFn`).
      scene_aux: traced per-scene inputs, leaves [S, ...] (learned: the latents), or None.
      shared_aux: traced inputs shared by all scenes (learned: model and feature params), or None.
      max_chunk: the most scenes vectorised together (the learned working set is ~40x a baseline
        scene's: two [N, M, K] pairwise tensors and the G1 hidden layer per frame).
      key: a complete description of ``scene_fn``'s static behaviour, for the traced-program cache
        (:mod:`mmot_jax.program_cache`); None: never cached.
      lanes: the same tracker over packed lanes, time-major (:data:`LaneFn`,
        :func:`mmot_jax.tracker.track_lanes`; ``key`` describes it too); None: not packable.
      chunk_fn: ``(params, dets [C, T, ...], scene aux [C, ...], shared aux) -> TrackOutputs [C, ...]``,
        the same tracker over a chunk of scenes at once, for work shared by the chunk (learned: its
        detections encoded together); None: ``scene_fn`` vmapped over the chunk.
    """

    scene_fn: SceneFn
    scene_aux: Any = None
    shared_aux: Any = None
    max_chunk: int | None = None
    key: str | None = None
    lanes: LaneFn | None = None
    chunk_fn: Callable | None = None


def baseline_inputs(config: TrackerConfig) -> TrackerInputs:
    """The baseline tracker (no learned modules, no extra inputs)."""
    key = f"tracker.track_scene {config!r}"
    return TrackerInputs(lambda params, dets, scene_aux, shared: tracker.track_scene(params, dets, config),
                         key=key, lanes=functools.partial(_baseline_lanes, config=config))


def _baseline_lanes(params, dets, reset, shared, config):
    """:data:`LaneFn` of the baseline tracker."""
    return tracker.track_lanes(params, dets, config, reset, packed=True)


def learned_inputs(model: LearnedModel, feats: Any, config: TrackerConfig) -> TrackerInputs:
    """The tracker with the learned modules of ``model`` on the features ``feats``
    (:class:`mmot_jax.nn.inputs.FeatureInputs` of the tracked split).

    Raises:
      InputError: the checkpoint was trained on other feature sizes, or DC is on without the
        Mahalanobis distance (G3 combines D_mah).
    """
    want = (model.cfg.f3d_channels, model.cfg.f3d_size, model.cfg.f2d_dim)
    if tuple(feats.sizes) != want:
        raise InputError(f"model.checkpoint: trained on features {want}, the data has {tuple(feats.sizes)}")
    if model.cfg.use_dc and config.distance != "mahalanobis":
        raise InputError(
            f"tracker.distance={config.distance!r}: the learned distance combination needs mahalanobis"
        )
    # flax, optax and orbax come with the learned modules: imported when a learned run needs them
    from mmot_jax.nn import learned_tracker as lt

    cfg, feature_fn, plan, rows = model.cfg, feats.feature_fn, model.pairs, model.encode_rows

    def with_model(track):  # lt.track_scene (one scene) or lt.track_chunk (a chunk of scenes)
        def fn(params, dets, latents, shared):
            model_params, feature_params = shared
            return track(params, dets, config, cfg, model_params, latents, feature_fn, feature_params, plan,
                         rows)

        return fn

    latents = jax.tree.map(jnp.asarray, feats.latents)
    shared = (model.tracking_params, feats.feature_params)  # the folded encoder, formed once
    return TrackerInputs(with_model(lt.track_scene), latents, shared, lt.DEFAULT_SCENE_CHUNK,
                         chunk_fn=with_model(lt.track_chunk))


def scene_chunk(inputs: TrackerInputs, run: RunSettings) -> int | None:
    """Scenes vectorised together in ``run.batch_mode`` (None: all; 1: one at a time, no vmap)."""
    if run.batch_mode == "map":
        return 1
    chunk = None if run.batch_mode == "vmap" else run.scene_chunk
    if inputs.max_chunk is None:
        return chunk
    return inputs.max_chunk if chunk is None else min(chunk, inputs.max_chunk)


def batched(inputs: TrackerInputs, run: RunSettings) -> Callable:
    """``(params, dets [S, ...], scene aux [S, ...], shared aux) -> TrackOutputs [S, ...]`` in the
    scene layout of ``run`` (outputs do not depend on the layout)."""
    chunk = scene_chunk(inputs, run)

    def fn(params, dets, scene_aux, shared_aux):
        if inputs.chunk_fn is not None:
            group = lambda xs: inputs.chunk_fn(params, xs[0], xs[1], shared_aux)  # noqa: E731
            return tracker.map_chunks(group, (dets, scene_aux), chunk)
        one = lambda xs: inputs.scene_fn(params, xs[0], xs[1], shared_aux)  # noqa: E731
        return tracker.map_scenes(one, (dets, scene_aux), chunk)

    return fn


def compile_timed(fn: Callable, *args: Any) -> tuple[Any, float]:
    """(the jit-compiled ``fn`` for ``args``, seconds to lower and compile it)."""
    compiled, info = program_cache.compile_program(fn, None, *args)
    return compiled, info["compile_s"]


def timed_call(fn: Callable, *args: Any, key: str | None = None,
               compiler_options: dict | None = None) -> tuple[Any, dict]:
    """Compile ``fn`` for ``args`` (through the traced-program cache when ``key`` describes ``fn``,
    :func:`mmot_jax.program_cache.compile_program`, with XLA's ``compiler_options``) and run it once:
    (outputs as NumPy, {"compile_s", "run_s", "program_cache"})."""
    compiled, timing = program_cache.compile_program(fn, key, *args, compiler_options=compiler_options)
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    timing["run_s"] = time.perf_counter() - t0
    return jax.device_get(out), timing


def track(
    params: TrackerParams, dets: Detections, config: TrackerConfig, inputs: TrackerInputs, run: RunSettings
) -> tuple[TrackOutputs, dict[str, float]]:
    """Track the whole padded batch in ONE compiled call; compile and steady state timed apart.

    Args:
      params: tracker parameters (jnp leaves).
      dets: Detections with NumPy or jnp leaves [S, T, N, ...] (validated on the host first).
      config: static tracker config.
      inputs: the per-scene tracker (:func:`baseline_inputs` / :func:`learned_inputs`).
      run: the scene layout.
    Returns:
      (TrackOutputs with NumPy leaves [S, T, M, ...], {"compile_s", "run_s", "program_cache"}, and
      "lanes": K when the scenes ran packed into K lanes (``run.pack_lanes``, :mod:`mmot_jax.lanes`)).
    """
    tracker.validate_detections(dets, config)
    tracker.validate_params(params, config)
    layout = lanes.plan(np.asarray(dets.frame_valid)) if run.pack_lanes and inputs.lanes else None
    if layout is not None and layout.saves_frames:
        lane_dets, reset = jax.tree.map(jnp.asarray, lanes.pack(dets, layout))
        key = None if inputs.key is None else f"runner.lanes {inputs.key}"
        out, timing = timed_call(inputs.lanes, params, lane_dets, reset, inputs.shared_aux, key=key,
                                 compiler_options=LANE_COMPILER_OPTIONS)
        return lanes.unpack(tracker.unpack_outputs(out), layout), {**timing, "lanes": layout.num_lanes}
    dets = jax.tree.map(jnp.asarray, dets)
    key = None if inputs.key is None else f"runner.batched {inputs.key} chunk={scene_chunk(inputs, run)}"
    return timed_call(batched(inputs, run), params, dets, inputs.scene_aux, inputs.shared_aux, key=key)


def device_name() -> str:
    """The device the runs use, for summaries (e.g. "cpu x1")."""
    return f"{jax.devices()[0].platform} x{jax.device_count()}"
