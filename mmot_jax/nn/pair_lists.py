"""Candidate-pair lists of the learned distance: G2 / G3 evaluated only where a match is possible.

The combined distance D = D_mah + alpha (D_feat - (0.5 + beta)) is only ever compared with the gate
on admissible pairs: same class, an active detection and a live track (``tracker.CostContext
.candidates``). Per frame the cost hook lists those pairs, at most a static ``budget`` P of them
(optionally only those with D_mah below a wide gate, ``gate_scale`` x the tracker's gate), evaluates
the two pairwise MLPs on the used prefix of the [P, K] list, block by block (:func:`map_prefix`: the
budget bounds the worst frame, a typical frame fills half of it; the scenes of a vectorised chunk
pool their used prefixes into one list, :func:`map_gathered_prefix`), and scatters the result into an
[N, M] cost whose other entries are +inf (never admissible). The dense form evaluates all N x M
pairs, ~10x more at nuScenes density (7 classes, half the slots padding).

Exactness. Without a D_mah gate the list holds every admissible pair as long as it fits the budget,
and :func:`class_pair_bound` gives a budget no frame can exceed (from the detections alone, like
:func:`mmot_jax.lifecycle.live_track_bound`): then the admissible set and its costs are those of the
dense form. Pairs that do not fit a smaller budget are counted per frame
(``TrackOutputs.pair_overflow``), never dropped silently. A D_mah gate is an approximation: a pair
outside it cannot match, whatever G3 says; the benchmark counts the admissible pairs it loses.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import pytree

BUDGET_MULTIPLE = 64  # budgets are rounded up to this (fewer distinct compiled shapes)
PAIR_BLOCK = 256  # listed pairs per trip of the pairwise MLPs (4 % faster than 512, with ENCODE_BLOCK 128)


@dataclasses.dataclass(frozen=True)
class PairPlan:
    """Static plan of the learned cost's pair list.

    Attributes:
      budget: P, the most pairs listed per frame and scene (None: the dense [N, M] form).
      gate_scale: list only pairs with D_mah < gate_scale x the tracker's gate (None: every admissible
        pair; the exact form).
      block: listed pairs per trip of the pairwise MLPs (:func:`map_prefix`: only the trips the
        frame's pairs fill run).
      audit: a check, not for speed: the hook also computes the dense form and counts, instead of the
        pairs over budget, the pairs admissible in the dense form that the list loses (over budget or
        outside the gate). Zero in every frame: the outputs are those of the dense form.
    """

    budget: int | None = None
    gate_scale: float | None = None
    audit: bool = False
    block: int = PAIR_BLOCK

    def __post_init__(self) -> None:
        if self.budget is not None and self.budget < 1:
            raise ValueError(f"PairPlan.budget must be a positive pair count or None, got {self.budget}")
        if self.gate_scale is not None and not self.gate_scale > 0:
            raise ValueError(f"PairPlan.gate_scale must be > 0 or None, got {self.gate_scale}")
        if self.block < 1:
            raise ValueError(f"PairPlan.block must be a positive row count, got {self.block}")
        if self.audit and self.budget is None:
            raise ValueError("PairPlan.audit compares a pair list with the dense form: set a budget")


DENSE = PairPlan()


@pytree.dataclass
class PairList:
    """A static-length list of (detection, track) pairs of one frame."""

    det: jax.Array  # [P] int32 detection index (0 where not valid)
    trk: jax.Array  # [P] int32 track slot (0 where not valid)
    valid: jax.Array  # [P] bool real entries (a prefix of the list)


def select_pairs(mask: jax.Array, budget: int) -> tuple[PairList, jax.Array]:
    """The first ``budget`` True entries of ``mask`` in row-major order.

    Args:
      mask: [N, M] bool pairs to list.
      budget: static P.
    Returns:
      (PairList [P], dropped [] int32: True entries that did not fit).
    """
    det, trk = jnp.nonzero(mask, size=budget, fill_value=0)
    total = jnp.sum(mask, dtype=jnp.int32)
    valid = jnp.arange(budget) < total
    return PairList(det.astype(jnp.int32), trk.astype(jnp.int32), valid), jnp.maximum(total - budget, 0)


def map_prefix(fn: Callable, rows: Any, count: jax.Array, block: int) -> Any:
    """``fn`` over the first ``count`` rows of a static-length list, block by block.

    The list is static (a budget), its used prefix is not: a frame lists a few thousand candidate
    pairs, the sized budget bounds the worst frame, and computing the whole budget did 2x the
    pairwise work on the benchmark workload. So the blocks run in a loop of ceil(count / block)
    trips (under vmap: the batch's largest count), and the rows past the last block come back zero.
    The last block starts at P - block, overlapping its neighbour: overlapping rows get the same
    values (``fn`` is row-wise), so no padding of the list is needed.

    Args:
      fn: row-wise function of a pytree of [B, ...] leaves -> pytree of [B, ...] leaves.
      rows: pytree of [P, ...] leaves, the list.
      count: [] int32 rows in use (a prefix).
      block: static rows per trip (capped at P).
    Returns:
      fn(rows) on rows [0, ceil(count / block) * block) (clipped to P), zeros past them.
    """
    size = jax.tree.leaves(rows)[0].shape[0]
    block = max(1, min(block, size))

    def start(i):
        return jnp.minimum(i * block, size - block)

    def take(i):
        return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, start(i), block), rows)

    shapes = jax.eval_shape(fn, take(0))
    out = jax.tree.map(lambda a: jnp.zeros((size,) + a.shape[1:], a.dtype), shapes)

    def body(i, acc):
        part = fn(take(i))
        return jax.tree.map(lambda o, v: jax.lax.dynamic_update_slice_in_dim(o, v, start(i), 0), acc, part)

    trips = (jnp.asarray(count, jnp.int32) + block - 1) // block
    return jax.lax.fori_loop(0, trips, body, out)


def map_gathered_prefix(fn: Callable, params: Any, tables: dict, rows: dict, count: jax.Array,
                        block: int) -> Any:
    """:func:`map_prefix` of ``fn(params, {k: tables[k][rows[k]]})`` over a list of row indices; under
    ``jax.vmap`` the batch's lists are pooled into one list of their used prefixes.

    Each scene of a vectorised chunk lists its own pairs, and its used prefix varies (the benchmark's
    scenes list 1,000-6,000 pairs a frame). Vectorised scene by scene, every scene runs as many blocks
    as the fullest one; pooled, the chunk runs ceil(sum of counts / block) blocks, each ``block`` rows of
    any scenes (the tables flattened over the batch, each scene's indices offset into them). ``fn`` is
    row-wise, so every listed row gets the arithmetic it gets alone. A tracking-time function: like
    :func:`map_prefix`'s loop of traced length it has no reverse-mode derivative (training evaluates
    pairs with ``nn.pairs``).

    Args:
      fn: ``(params, gathered) -> pytree of [B, ...]``: gathered = {k: leaves [B, ...]} for blocks of B rows.
      params: pytree passed to ``fn`` whole (weights; a batched one is not pooled, plain vmap).
      tables: {k: pytree of [R_k, ...] leaves} the rows are gathered from.
      rows: {k: [P] int32} row indices into ``tables[k]`` (the same keys), or a tuple of [P] indices
        into its leading axes (a [N, M] table by (det, trk): no flattening of the table, which cost
        more than the gather); the first ``count`` are used.
      count: [] int32 rows in use (a prefix).
      block: static rows per trip.
    Returns:
      fn's values [P, ...] on the first ``count`` rows; the rows past them are zero or hold values of
      unused entries (callers mask them).
    """
    return _pooled(fn, block)(params, tables, rows, count)


def _gather_tables(tables: dict, index: dict) -> dict:
    return {k: jax.tree.map(lambda t, i=index[k]: t[i], tables[k]) for k in tables}


def _offset(idx, scene: jax.Array, local: jax.Array, span: int):
    """Pooled row indices of list entries (scene, local): the first index shifted to the scene's rows of
    the flattened table (``idx`` [B, P], or a tuple of them indexing leading axes jointly)."""
    if isinstance(idx, tuple):
        return (scene * span + idx[0][scene, local],) + tuple(i[scene, local] for i in idx[1:])
    return scene * span + idx[scene, local]


def _one_list(fn: Callable, block: int, params, tables, rows, count):
    return map_prefix(lambda idx: fn(params, _gather_tables(tables, idx)), rows, count, block)


def _pooled(fn: Callable, block: int) -> Callable:
    """The list function of one scene, with a vmap rule that pools the batch's lists (custom_vmap: the
    rule sees the whole batch, which a function vmapped scene by scene never does)."""
    one = jax.custom_batching.custom_vmap(lambda p, t, r, c: _one_list(fn, block, p, t, r, c))

    @one.def_vmap
    def rule(axis_size, in_batched, params, tables, rows, count):
        # The pooled list holds the scenes' used prefixes end to end: scene b's rows at
        # [start_b, end_b). A block of pooled positions finds each row's scene by a search of the B
        # ends, then its entry in that scene's list; rows past sum(count) are never computed.
        if any(jax.tree.leaves(in_batched[0])):  # per-scene weights: no pooling
            args = (params, tables, rows, count)
            axes = jax.tree.map(lambda b: 0 if b else None, tuple(in_batched))
            return jax.vmap(functools.partial(_one_list, fn, block), in_axes=axes)(*args), True
        widen = lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))  # noqa: E731
        tables, rows, count = (jax.tree.map(widen, x, b)
                               for x, b in zip((tables, rows, count), in_batched[1:], strict=True))
        size = jax.tree.leaves(rows)[0].shape[1]
        count = jnp.asarray(count, jnp.int32)
        end = jnp.cumsum(count)  # [B] end of each scene's prefix in the pooled list
        start = end - count
        flat = {k: jax.tree.map(lambda t: t.reshape(-1, *t.shape[2:]), v) for k, v in tables.items()}
        span = {k: jax.tree.leaves(v)[0].shape[1] for k, v in tables.items()}

        def block_fn(pos):  # pooled positions [B'] -> fn's values: scene and row found per block only
            scene = jnp.minimum(jnp.searchsorted(end, pos, side="right"), axis_size - 1).astype(jnp.int32)
            local = jnp.clip(pos - start[scene], 0, size - 1)
            index = {k: _offset(idx, scene, local, span[k]) for k, idx in rows.items()}
            return fn(params, _gather_tables(flat, index))

        values = map_prefix(block_fn, jnp.arange(axis_size * size, dtype=jnp.int32), end[-1], block)
        used = jnp.arange(size)[None, :] < count[:, None]  # [B, P]
        back = jnp.clip(start[:, None] + jnp.arange(size)[None, :], 0, axis_size * size - 1)

        def unpool(v):
            out = v[back]  # [B, P, ...]
            return jnp.where(used.reshape(used.shape + (1,) * (out.ndim - 2)), out, jnp.zeros((), v.dtype))

        return jax.tree.map(unpool, values), True

    return one


def scatter_costs(values: jax.Array, pairs: PairList, shape: tuple[int, int]) -> jax.Array:
    """[P] pair costs -> [N, M] cost, +inf off the list (so never admissible)."""
    n = shape[0]
    det = jnp.where(pairs.valid, pairs.det, n)  # out of bounds: dropped by the scatter
    full = jnp.full(shape, jnp.inf, values.dtype)
    return full.at[det, pairs.trk].set(values, mode="drop", unique_indices=True)


# ---------------------------------------------------------------------------------------------
# Host side: a budget no frame can exceed.


def class_pair_bound(
    active: np.ndarray, label: np.ndarray, frame_valid: np.ndarray, max_age: int, capacity: int
) -> int:
    """The most same-class (active detection, live track) pairs any frame of these scenes can have.

    Before frame t the table holds only tracks matched or born in one of the last ``max_age`` valid
    frames, one per active detection (:func:`mmot_jax.lifecycle.live_track_bound`), and a track keeps
    its birth class (it only matches detections of its class). So at most W_c(t) = the class-c active
    detections of those frames are live class-c tracks, and at most ``capacity`` in all: the pairs of
    frame t are at most max sum_c n_c(t) L_c over L_c <= W_c(t), sum_c L_c <= capacity, which the
    classes with the most detections of frame t filled first attain. The bound holds for every matcher,
    cost and birth rule (a learned birth gate only removes births).

    Args:
      active: [S, T, N] bool detections that can match or start a track.
      label: [S, T, N] int class of each detection.
      frame_valid: [S, T] bool real frames.
      max_age: the largest max_age the tracker runs with.
      capacity: M, track slots.
    Returns:
      The bound (0 without active detections).
    """
    active = np.asarray(active, bool)
    label = np.asarray(label)
    frame_valid = np.asarray(frame_valid, bool)
    classes = int(label[active].max(initial=-1)) + 1
    if classes == 0:
        return 0
    best = 0
    for s in range(active.shape[0]):
        keep = frame_valid[s]
        act, lab = active[s][keep], label[s][keep]  # [T', N]
        counts = np.stack([(act & (lab == c)).sum(axis=1) for c in range(classes)], axis=1)  # [T', C]
        cum = np.concatenate([np.zeros((1, classes), np.int64), np.cumsum(counts, axis=0)])
        width = max(int(max_age), 0)
        start = np.maximum(np.arange(len(counts)) - width, 0)
        window = cum[np.arange(len(counts))] - cum[start]  # [T', C] class-c dets of the previous frames
        order = np.argsort(-counts, axis=1, kind="stable")
        n_sorted = np.take_along_axis(counts, order, axis=1)
        w_sorted = np.minimum(np.take_along_axis(window, order, axis=1), capacity)
        # fill the classes with the most detections first, up to capacity slots in all
        before = np.concatenate([np.zeros((len(counts), 1), np.int64), np.cumsum(w_sorted, axis=1)[:, :-1]],
                                axis=1)
        live = np.clip(capacity - before, 0, w_sorted)
        if len(counts):
            best = max(best, int((n_sorted * live).sum(axis=1).max()))
    return best


def sized_budget(bound: int, n: int, m: int) -> int | None:
    """The pair budget of a bound: rounded up to :data:`BUDGET_MULTIPLE`; None (dense) when the list
    would not be smaller than the N x M grid."""
    budget = max(BUDGET_MULTIPLE, -(-int(bound) // BUDGET_MULTIPLE) * BUDGET_MULTIPLE)
    return None if budget >= n * m else budget


def overflow_total(outputs) -> int | None:
    """Candidate pairs of TrackOutputs that did not fit the pair budget, over all frames (None: dense)."""
    counts = getattr(outputs, "pair_overflow", None)
    return None if counts is None else int(np.asarray(counts).sum())
