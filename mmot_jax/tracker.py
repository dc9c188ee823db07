"""The PT-2020 probabilistic 3D tracker as pure JAX functions: ``init_state``, ``step``, ``track_scene``
(``lax.scan`` over frames) and ``track_batch`` (``vmap`` over scenes, one compiled call).

Usage::

    out = track_batch(params, dets, config)          # dets: Detections with a leading S axis
    # out: TrackOutputs [S, T, M, ...]; write out.box[s, t, out.reported[s, t]] with out.track_id.

``params`` (TrackerParams) are traced: a sweep over thresholds is ``jax.vmap`` over a params axis, e.g.
``jax.vmap(lambda p: track_batch(p, dets, config))(stacked_params)``. ``config`` (TrackerConfig) and
``hooks`` are static: changing them recompiles.

Hooks for learned modules (all optional; identity and zero cost when unused)
--------------------------------------------------------------------------
Pass ``det_feat``, a pytree aligned with the detections (leaves [T, N, ...] per scene, [S, T, N, ...]
for ``track_batch``), and a static :class:`Hooks`. Each track stores a feature pytree (leaves [M, ...],
``TrackState.feature``): set to the detection's feature at birth and, on a match, replaced by the
matched detection's feature (or ``hooks.update_feature(trk_row, det_row)`` per slot, vmapped). Network
weights go in ``hook_params`` (a traced pytree, e.g. flax params), reachable as ``ctx.hook_params``.

- ``hooks.combine_cost(D, det_feat, trk_feat, ctx) -> (D, dropped)``: D [N, M] raw cost of
  ``config.distance`` (before gating), det_feat leaves [N, ...], trk_feat leaves [M, ...], ctx a
  :class:`CostContext`. The returned cost is gated with the same rule (cost < threshold) and masked by
  validity and class; ``dropped`` is None or an [] int32 count of pairs the hook left out (a pair-list
  budget), reported per frame as ``TrackOutputs.pair_overflow``.
- ``hooks.birth_prob(det_feat, ctx) -> [N]``: probability that an unmatched active detection starts a
  track; a track is born iff P > :data:`BIRTH_PROB_THRESHOLD`. (ctx is passed so that traced network
  weights reach the hook; ctx.det_to_trk tells which detections were matched.) With
  ``hooks.birth_confirms`` (static) such a track is reported from its first frame: the decision
  replaces the min_hits probation (the paper's Track Initialization); without, it is a gate in front
  of the PT-2020 rule and the track still waits for min_hits.
- ``hooks.update_feature(trk_row, det_row) -> trk_row``: per-slot feature update on a match.

Hooks must be hashable (plain functions or frozen dataclasses) because they are static arguments.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import distances, kalman, kalman_axes, lifecycle, matching, pytree
from mmot_jax.errors import InputError
from mmot_jax.lifecycle import TrackState
from mmot_jax.types import BOX_DIM, NO_DET, NO_ID, Detections, TrackerConfig, TrackerParams, TrackOutputs

BIRTH_PROB_THRESHOLD = 0.5  # hooks.birth_prob > this starts a track

__all__ = [
    "BIRTH_PROB_THRESHOLD",
    "CostContext",
    "Hooks",
    "NO_HOOKS",
    "PackedOutputs",
    "TrackState",
    "init_state",
    "pack_outputs",
    "step",
    "track_batch",
    "track_lanes",
    "track_scene",
    "unpack_outputs",
    "validate_detections",
    "validate_params",
]


@dataclasses.dataclass(frozen=True)
class Hooks:
    """Static callables through which the learned modules plug in (see the module docstring)."""

    combine_cost: Callable | None = None  # (D[N,M], det_feat, trk_feat, ctx) -> (D[N,M], dropped or None)
    birth_prob: Callable | None = None  # (det_feat, ctx) -> [N] probability
    update_feature: Callable | None = None  # (trk_row, det_row) -> trk_row; default: replace
    birth_confirms: bool = False  # a birth_prob birth is reported at once (True) or after min_hits

    def __post_init__(self) -> None:
        if self.birth_confirms and self.birth_prob is None:
            raise ValueError("Hooks.birth_confirms needs a birth_prob hook (the decision that confirms)")


NO_HOOKS = Hooks()


@pytree.dataclass
class CostContext:
    """What a cost / birth hook may look at in one frame (one scene)."""

    det_obs: jax.Array  # [N, 9] detection observations
    det_score: jax.Array  # [N]
    det_label: jax.Array  # [N] int32
    det_active: jax.Array  # [N] bool valid and score >= min_score
    trk_mean: jax.Array  # [M, 11] predicted track means
    trk_cov: jax.Array  # [M, 11, 11] predicted track covariances
    o_hat: jax.Array  # [M, 9] predicted observations
    innovation_cov: jax.Array  # [M, 9, 9] S per track (masked rows identity-padded)
    trk_label: jax.Array  # [M] int32
    trk_valid: jax.Array  # [M] bool
    det_to_trk: jax.Array  # [N] int32 matches (UNMATCHED before matching)
    candidates: jax.Array  # [N, M] bool pairs that can be admissible (same class, active, live)
    gate: jax.Array  # [] or [M] the gate the cost is compared with (cost < gate is admissible)
    hook_params: Any  # traced weights of the learned modules


def _feature_rows(det_feat: Any, capacity: int) -> Any:
    """Zero track-feature table [M, ...] from a per-frame detection feature pytree [N, ...]."""
    if det_feat is None:
        return None
    return jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape[1:], x.dtype), det_feat)


def init_state(
    params: TrackerParams, config: TrackerConfig, feature_template: Any = None, hooks: Hooks = NO_HOOKS
) -> TrackState:
    """Empty track table of one scene.

    Args:
      params: tracker parameters (the float dtype of P0 sets the state dtype).
      config: static tracker config (capacity M).
      feature_template: optional per-frame detection feature pytree (leaves [N, ...]); tracks then
        store zero-initialised features of shape [M, ...].
      hooks: the hooks the table will be stepped with (``birth_confirms`` adds the ``confirmed`` flags).
    Returns:
      TrackState with capacity M and no live track.
    """
    return lifecycle.empty_state(
        config.capacity, params.P0.dtype, _feature_rows(feature_template, config.capacity),
        hooks.birth_confirms, axes=config.covariance == "axes",
    )


def _gather_rows(tree: Any, index: jax.Array) -> Any:
    """Rows of a pytree of [N, ...] leaves at index [M] (clipped; callers mask invalid rows)."""
    return jax.tree.map(lambda x: x[jnp.clip(index, 0, max(x.shape[0] - 1, 0))], tree)


def _frame_outputs(state: TrackState, report: jax.Array, det_index: jax.Array, overflow,
                   pair_overflow=None) -> TrackOutputs:
    live = state.valid
    box = jnp.where(live[:, None], state.mean[:BOX_DIM].T, 0.0)
    vel = jnp.where(live[:, None], state.mean[kalman.VEL : kalman.VEL + 2].T, 0.0)
    return TrackOutputs(
        box=box,
        vel=vel,
        track_id=jnp.where(live, state.track_id, NO_ID),
        score=jnp.where(live, state.score, 0.0),
        label=state.label,
        reported=report,
        det_index=det_index,
        overflow=overflow,
        pair_overflow=pair_overflow,
    )


def step(
    params: TrackerParams,
    state: TrackState,
    frame: Detections,
    config: TrackerConfig,
    hooks: Hooks = NO_HOOKS,
    det_feat: Any = None,
    hook_params: Any = None,
) -> tuple[TrackState, TrackOutputs]:
    """Track one frame of one scene (streaming use; ``track_scene`` scans it).

    A padded frame (``frame.frame_valid`` False) leaves the state unchanged and reports nothing. It is
    folded into the step (no prediction, no active detection, no frame count) instead of a select over
    the whole table afterwards, which cost as much as the prediction.

    Args:
      params: tracker parameters (traced).
      state: track table before the frame.
      frame: Detections of one frame, no T axis: box [N, 7], vel [N, 2], score [N], label [N],
        valid [N], frame_valid [].
      config: static tracker config.
      hooks: static learned-module hooks.
      det_feat: optional pytree of [N, ...] detection features.
      hook_params: optional traced weights for the hooks.
    Returns:
      (state after the frame, TrackOutputs of this frame without the T axis: box [M, 7], vel [M, 2],
       track_id [M], score [M], label [M], reported [M], det_index [M] (the detection that updated or
       created the track, NO_DET otherwise), overflow [] births that did not fit).
    """
    dtype = state.mean.dtype
    keep = frame.frame_valid
    obs_mask = params.obs_mask.astype(dtype)
    det_obs = jnp.concatenate([frame.box, frame.vel], axis=-1).astype(dtype)
    det_active = frame.valid & (frame.score >= params.min_score) & keep

    prev_xy = state.mean[:2]
    state = lifecycle.predict_tracks(state, params.Q, keep)
    o_hat, s, linv = lifecycle.innovation_factors(state, params.R, obs_mask)
    # Pairs that can be admissible: the IoU costs clip only these (most slots are empty or of another
    # class), and every other pair is masked below whatever its cost.
    candidates = distances.candidate_pairs(frame.label, det_active, state.label, state.valid)
    cost = jax.lax.optimization_barrier(
        distances.raw_cost_matrix(config.distance, det_obs, o_hat, linv, prev_xy, obs_mask, candidates))
    gate = distances.gate_for(config.distance, params.threshold, params.centre_gate, state.label)
    ctx = CostContext(
        det_obs=det_obs,
        det_score=frame.score,
        det_label=frame.label,
        det_active=det_active,
        trk_mean=state.mean.T,
        trk_cov=jnp.moveaxis(lifecycle.full_cov(state), -1, 0),
        o_hat=o_hat.T,
        innovation_cov=jnp.moveaxis(lifecycle.full_innovation_cov(s), -1, 0),
        trk_label=state.label,
        trk_valid=state.valid,
        det_to_trk=jnp.full(frame.valid.shape, matching.UNMATCHED, jnp.int32),
        candidates=candidates,
        gate=gate,
        hook_params=hook_params,
    )
    pair_overflow = None
    if hooks.combine_cost is not None:
        cost, pair_overflow = hooks.combine_cost(cost, det_feat, state.feature, ctx)
    admissible = distances.below_gate(cost, gate, candidates)
    # The matchers read the cost at admissible pairs only, so it is not masked: an [N, M] select
    # (INF_COST off the mask) was 11 % of a step at nuScenes size.
    admissible = jax.lax.optimization_barrier(admissible)
    det_to_trk, trk_to_det = matching.match(config.matcher, cost, admissible)

    state = lifecycle.update_matched(state, trk_to_det, det_obs, frame.score, linv, obs_mask)
    matched = trk_to_det != matching.UNMATCHED
    if state.feature is not None:
        det_rows = _gather_rows(det_feat, trk_to_det)
        upd = hooks.update_feature
        new_rows = det_rows if upd is None else jax.vmap(upd)(state.feature, det_rows)
        state = state.replace(feature=lifecycle._where_rows(matched, new_rows, state.feature))

    # A padded frame has no active detection, and the table was not advanced, so no track reaches
    # max_age now: the deletion and the births below are no-ops on it.
    state = lifecycle.delete_dead(state, params.max_age)
    want = det_active & (det_to_trk == matching.UNMATCHED)
    confirm = False
    if hooks.birth_prob is not None:
        want = want & (hooks.birth_prob(det_feat, ctx.replace(det_to_trk=det_to_trk)) > BIRTH_PROB_THRESHOLD)
        confirm = hooks.birth_confirms
    state, born, overflow = lifecycle.birth(
        state, want, det_obs, frame.score, frame.label, params.P0, obs_mask, confirm
    )
    if state.feature is not None:
        state = state.replace(
            feature=lifecycle._where_rows(born != NO_DET, _gather_rows(det_feat, born), state.feature)
        )
    report = lifecycle.reported(state, params.max_age, params.min_hits) & keep
    det_index = jnp.where(matched, trk_to_det, born)
    out = _frame_outputs(state, report, det_index, overflow, pair_overflow)
    return state.replace(frame_index=state.frame_index + keep.astype(jnp.int32)), out


def track_scene(
    params: TrackerParams,
    dets: Detections,
    config: TrackerConfig,
    hooks: Hooks = NO_HOOKS,
    det_feat: Any = None,
    hook_params: Any = None,
) -> TrackOutputs:
    """Track one padded scene: ``lax.scan`` of :func:`step` over its T frames (scenes laid end to end
    in lanes: :func:`track_lanes`).

    Args:
      params: tracker parameters.
      dets: Detections of one scene (box [T, N, 7], ...).
      config: static tracker config.
      hooks: static learned-module hooks.
      det_feat: optional pytree of [T, N, ...] detection features.
      hook_params: optional traced weights for the hooks.
    Returns:
      TrackOutputs [T, M, ...] (overflow [T]).
    """
    template = None if det_feat is None else jax.tree.map(lambda x: x[0], det_feat)
    empty = init_state(params, config, template, hooks)

    def body(state, xs):
        frame, feat = xs
        return step(params, state, frame, config, hooks, feat, hook_params)

    _, outs = jax.lax.scan(body, empty, (dets, det_feat))
    return outs


def _restart(state: TrackState, empty: TrackState, restart: jax.Array) -> TrackState:
    """The empty table where ``restart`` [] is True (a new scene starts in the lane), else ``state``."""
    return jax.tree.map(lambda e, s: jnp.where(restart, e, s), empty, state)


def track_lanes(
    params: TrackerParams,
    dets: Detections,
    config: TrackerConfig,
    reset: jax.Array,
    hooks: Hooks = NO_HOOKS,
    det_feat: Any = None,
    hook_params: Any = None,
    packed: bool = False,
) -> TrackOutputs | PackedOutputs:
    """Track K lanes laid out time-major (:mod:`mmot_jax.lanes`): ONE ``lax.scan`` over the T frames whose
    body is :func:`step` vmapped over the lanes, the lane's table emptied where a scene starts. Each
    scene's outputs equal those of :func:`track_scene` on the scene alone (tests/test_lanes.py).

    Why not ``vmap(track_scene)``: batching a scan moves the lane axis of every scanned input behind
    the time axis and every stacked output back in front, one transpose (a copy kernel) per leaf, 15
    of the ~175 kernels of the KITTI program. Taking and returning the time-major layout, which the
    host packs and unpacks directly (:func:`mmot_jax.lanes.pack` / :func:`mmot_jax.lanes.unpack`),
    leaves the scan nothing to transpose.

    Args:
      params: tracker parameters shared by the lanes.
      dets: Detections [T, K, N, ...] (box [T, K, N, 7], ..., frame_valid [T, K]).
      config: static tracker config.
      reset: [T, K] bool: the lane's table restarts empty before these frames.
      hooks: static learned-module hooks.
      det_feat: optional pytree of [T, K, N, ...] detection features.
      hook_params: optional traced weights for the hooks.
      packed: static; return the outputs as :class:`PackedOutputs` (:func:`unpack_outputs` on the
        host gives the TrackOutputs back): the per-slot fields of one dtype are scanned out as one
        array, one output buffer and one in-place write per frame instead of one per field.
    Returns:
      TrackOutputs [T, K, M, ...] (overflow [T, K]), or their PackedOutputs.
    """
    template = None if det_feat is None else jax.tree.map(lambda x: x[0, 0], det_feat)
    empty = init_state(params, config, template, hooks)
    num_lanes = reset.shape[1]

    def lane_step(state, frame, feat, restart):
        state = _restart(state, empty, restart)
        state, out = step(params, state, frame, config, hooks, feat, hook_params)
        return state, pack_outputs(out) if packed else out

    def body(states, xs):
        return jax.vmap(lane_step)(states, *xs)

    init = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_lanes,) + x.shape), empty)
    _, outs = jax.lax.scan(body, init, (dets, det_feat, reset))
    return outs


@pytree.dataclass
class PackedOutputs:
    """TrackOutputs with the per-slot fields of one dtype side by side: ``slots[g]`` [..., M, W_g]
    holds group g's fields (bool ones as int32), ``rest`` the other fields as they are (overflow).

    ``layout`` (static) tells where each field went: (name, group, first column, trailing shape,
    dtype name); group -1 is an index into ``rest``, -2 a field that is None.
    """

    slots: tuple
    rest: tuple
    layout: tuple = pytree.field(static=True)


def _slot_group(dtype) -> str:
    """The packed dtype of a per-slot field: its own, int32 for bool (an exact round trip)."""
    return "int32" if dtype == np.bool_ else np.dtype(dtype).name


def pack_outputs(out: TrackOutputs) -> PackedOutputs:
    """One frame's TrackOutputs (slot fields [M, ...], overflow []) -> PackedOutputs (slots [M, W])."""
    capacity = out.track_id.shape[-1]
    groups: dict[str, list[jax.Array]] = {}
    widths: dict[str, int] = {}
    rest: list[jax.Array] = []
    layout = []
    for f in dataclasses.fields(TrackOutputs):
        x = getattr(out, f.name)
        if x is None:
            layout.append((f.name, -2, 0, (), ""))
        elif x.ndim >= 1 and x.shape[0] == capacity:
            key = _slot_group(x.dtype)
            cols = x.reshape(capacity, -1).astype(key)
            layout.append((f.name, key, widths.get(key, 0), tuple(x.shape[1:]), np.dtype(x.dtype).name))
            groups.setdefault(key, []).append(cols)
            widths[key] = widths.get(key, 0) + cols.shape[1]
        else:
            layout.append((f.name, -1, len(rest), (), np.dtype(x.dtype).name))
            rest.append(x)
    keys = list(groups)
    layout = tuple((n, keys.index(g) if isinstance(g, str) else g, c, t, d) for n, g, c, t, d in layout)
    slots = tuple(jnp.concatenate(groups[k], axis=-1) for k in keys)
    return PackedOutputs(slots=slots, rest=tuple(rest), layout=layout)


def unpack_outputs(packed: PackedOutputs | TrackOutputs) -> TrackOutputs:
    """PackedOutputs with NumPy (or jax) leaves [..., M, W] -> TrackOutputs of NumPy arrays [..., M, ...]
    (host side; TrackOutputs pass through)."""
    if isinstance(packed, TrackOutputs):
        return packed
    fields = {}
    for name, group, col, trailing, dtype in packed.layout:
        if group == -2:
            fields[name] = None
        elif group == -1:
            fields[name] = np.asarray(packed.rest[col])
        else:
            x = np.asarray(packed.slots[group])
            width = int(np.prod(trailing, dtype=np.int64))
            fields[name] = x[..., col : col + width].reshape(x.shape[:-1] + trailing).astype(dtype)
    return TrackOutputs(**fields)


DEFAULT_SCENE_CHUNK = 16  # scenes vectorised together by track_batch (lax.map over the chunks)


def map_scenes(fn: Callable, xs: Any, scene_chunk: int | None) -> Any:
    """``fn`` over the leading axis of the pytree ``xs`` (scenes, or grid points), ``scene_chunk`` items
    vectorised together and the chunks one after the other (:func:`map_chunks` of ``vmap(fn)``, as
    ``lax.map`` with ``batch_size``): None (or a chunk at least the batch) vmaps all; 1 is a plain
    ``lax.map`` without vmap (a vmap of size-1 chunks would be a slower program). The result does not depend
    on the chunking; the peak memory is one chunk's."""
    if scene_chunk == 1 and jax.tree.leaves(xs)[0].shape[0] > 1:
        return jax.lax.map(fn, xs)
    return map_chunks(jax.vmap(fn), xs, scene_chunk)


def map_chunks(fn: Callable, xs: Any, chunk: int | None) -> Any:
    """``fn`` over consecutive groups of at most ``chunk`` items of the leading axis of ``xs``, one group
    after the other (``lax.map``): ``fn`` maps a pytree of [C, ...] leaves to [C, ...] leaves. None
    (or a chunk at least the batch): one group. For a whole-chunk step (the learned path encodes a
    chunk's detections together); per-item functions use :func:`map_scenes`.

    The groups are balanced: ceil(num / chunk) groups of C = ceil(num / groups) items, the last one
    filled up with copies of the last item (whose outputs are dropped; fewer than ``groups`` of them),
    so that ``fn`` is traced and compiled once. A smaller last group was a second copy of the whole
    program: 150 nuScenes scenes in chunks of 16 (9 x 16 + 6) compiled in 5.9 s, in groups of 15 in
    3 s, for the same work.
    """
    num = jax.tree.leaves(xs)[0].shape[0]
    if chunk is None or chunk >= num:
        return fn(xs)
    groups = -(-num // chunk)
    size = -(-num // groups)
    pad = groups * size - num

    def grouped(x):
        if pad:
            x = jnp.concatenate([x, jnp.broadcast_to(x[-1:], (pad,) + x.shape[1:])])
        return x.reshape(groups, size, *x.shape[1:])

    out = jax.lax.map(fn, jax.tree.map(grouped, xs))
    return jax.tree.map(lambda x: x.reshape(groups * size, *x.shape[2:])[:num], out)


@functools.partial(jax.jit, static_argnames=("config", "hooks", "scene_chunk"))
def _track_batch(params, dets, config, hooks, det_feat, hook_params, scene_chunk):
    fn = functools.partial(track_scene, config=config, hooks=hooks, hook_params=hook_params)
    return map_scenes(lambda xs: fn(params, xs[0], det_feat=xs[1]), (dets, det_feat), scene_chunk)


def track_batch(
    params: TrackerParams,
    dets: Detections,
    config: TrackerConfig,
    hooks: Hooks = NO_HOOKS,
    det_feat: Any = None,
    hook_params: Any = None,
    scene_chunk: int | None = DEFAULT_SCENE_CHUNK,
) -> TrackOutputs:
    """Track a padded batch of scenes in one compiled call (jit over vmap of :func:`track_scene`).

    Scenes are vectorised ``scene_chunk`` at a time, the chunks run one after the other (``lax.map``
    with ``batch_size``) inside the same compiled call: the working set of a 16-scene chunk (about
    2 MB per [S, 128, 256] matrix) stays in the core's cache, and a 150-scene batch ran 1.5x faster
    this way than fully vmapped (benchmarks/RESULTS.md). ``None`` vmaps the whole batch. Outputs do not
    depend on the chunking.

    Concrete (host or device) inputs are validated first (:func:`validate_detections`).

    Args:
      params: tracker parameters shared by all scenes.
      dets: Detections with a leading scene axis (box [S, T, N, 7], ..., frame_valid [S, T]).
      config: static tracker config.
      hooks: static learned-module hooks.
      det_feat: optional pytree of [S, T, N, ...] detection features.
      hook_params: optional traced weights for the hooks.
      scene_chunk: static; scenes per vectorised chunk (None: all).
    Returns:
      TrackOutputs [S, T, M, ...] (overflow [S, T]).
    """
    if not isinstance(dets.box, jax.core.Tracer):
        validate_detections(dets, config)
    validate_params(params, config)
    return _track_batch(params, dets, config, hooks, det_feat, hook_params, scene_chunk)


def validate_params(params: TrackerParams, config: TrackerConfig) -> None:
    """Host-side check that concrete params suit the static config: the axis-block covariance form
    (``config.covariance == "axes"``) is exact only for P0 / Q / R zero off the axis blocks
    (:func:`mmot_jax.kalman_axes.axis_structured`). Traced params are not checked (the caller that made
    the config from concrete ones vouches for them).

    Raises:
      InputError naming the setting.
    """
    traced = any(isinstance(x, jax.core.Tracer) for x in (params.P0, params.Q, params.R))
    if config.covariance != "axes" or traced:
        return
    if not kalman_axes.axis_structured(params.P0, params.Q, params.R):
        raise InputError(
            "TrackerConfig.covariance='axes' needs symmetric P0, Q, R that are zero off the per-axis blocks "
            "(x-dx, y-dy, z-dz, yaw-dyaw; l, w, h alone); these covariances are not: use covariance='full'"
        )


def validate_detections(dets: Detections, config: TrackerConfig, source: str = "detections") -> None:
    """Host-side checks of padded detections before they enter jit (errors there would be silent).

    Args:
      dets: Detections of one scene or a batch (any leading axes).
      config: tracker config (num_classes).
      source: name of the input (file) for the message.
    Raises:
      InputError naming the field and the first offending index.
    """
    valid = np.asarray(dets.valid, bool)
    fields = {"box": dets.box, "vel": dets.vel, "score": dets.score}
    for name, arr in fields.items():
        arr = np.asarray(arr)
        bad = ~np.isfinite(arr)
        if arr.ndim > valid.ndim:
            bad = bad.reshape(valid.shape + (-1,)).any(-1)
        bad &= valid
        if bad.any():
            raise InputError(f"{source}: field {name!r} is not finite at index {tuple(np.argwhere(bad)[0])}")
    label = np.asarray(dets.label)
    bad = valid & ((label < 0) | (label >= config.num_classes))
    if bad.any():
        idx = tuple(np.argwhere(bad)[0])
        raise InputError(
            f"{source}: field 'label' = {label[idx]} at index {idx} is outside [0, {config.num_classes})"
        )
    size = np.asarray(dets.box)[..., 4:7]
    bad = valid & (size <= 0).any(-1)
    if bad.any():
        idx = tuple(np.argwhere(bad)[0])
        raise InputError(f"{source}: field 'box' has a non-positive size (l, w, h) at index {idx}")
