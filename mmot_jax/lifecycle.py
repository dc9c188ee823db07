"""Track life cycle of the PT-2020 tracker on a static-capacity track table.

Per frame: predict every live track (age + 1, time_since_update + 1), match, update the matched ones
(hits + 1, time_since_update = 0, score = detection score), delete tracks with
time_since_update >= max_age, give every unmatched active detection a new track (lowest free slots,
detections in index order, new ids from a per-scene counter, never reused; births that do not fit are
counted, never silently lost), and report a track iff time_since_update < max_age and
(hits >= min_hits or frame_index < min_hits or the track is ``confirmed``) (frame_index 0-based: PT's
1-based frame_count <= min_hits). A track is ``confirmed`` from birth when the birth decision itself
confirmed it (the paper's Track Initialization: G4's P > 0.5 replaces the min_hits probation); the
baseline never confirms at birth, so its rule is exactly PT-2020's.

Deletion happens before birth so that the slot of a track that dies this frame can host a newborn: a
dying track is never reported (its time_since_update >= max_age), so this only differs from PT-2020
(which has no capacity) in the number of births that fit.

Functions are written for ONE scene (M track slots, N detections).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import kalman, kalman_axes, pytree
from mmot_jax.geometry import wrap_angle
from mmot_jax.matching import UNMATCHED, count_before, pack_bits
from mmot_jax.types import BOX_DIM, NO_DET, NO_ID, OBS_DIM, STATE_DIM

VEL_OBS = slice(BOX_DIM, OBS_DIM)  # dx, dy in the observation vector


@pytree.dataclass
class TrackState:
    """The track table of one scene (static capacity M; ``valid`` marks live slots).

    Means and covariances are stored track axis last (structure of arrays, see the table forms in
    :mod:`mmot_jax.kalman`): ``mean[:, k]`` is the state of slot k and ``cov[:, :, k]`` its covariance.
    """

    mean: jax.Array  # [11, M] state means, one column per slot
    # [11, 11, M] state covariances, or [15, M] their axis-block entries (mmot_jax.kalman_axes: a table
    # made with axes=True; every function here follows the form of the table it is given)
    cov: jax.Array
    label: jax.Array  # [M] int32 class index
    track_id: jax.Array  # [M] int32, NO_ID for empty slots
    hits: jax.Array  # [M] int32 number of detections assigned (birth counts as 1)
    time_since_update: jax.Array  # [M] int32 frames since the last assigned detection
    age: jax.Array  # [M] int32 frames since birth
    score: jax.Array  # [M] score of the last assigned detection
    valid: jax.Array  # [M] bool live slot
    # [M] bool reported from birth on, whatever min_hits (births confirmed by G4); None in a table whose
    # births are never confirmed (the baseline), so its program is exactly the PT-2020 one
    confirmed: Any
    next_id: jax.Array  # [] int32 next unused track id of this scene
    frame_index: jax.Array  # [] int32 0-based index of the next valid frame
    feature: Any  # pytree of [M, ...] per-track features for the learned hooks (None when unused)


def empty_state(capacity: int, dtype, feature: Any = None, confirmable: bool = False,
                axes: bool = False) -> TrackState:
    """An empty track table.

    Args:
      capacity: static M.
      dtype: float dtype of means, covariances and scores.
      feature: optional pytree of [M, ...] initial per-track features (zeros of the right shape).
      confirmable: static; whether births may be confirmed (the table then has ``confirmed`` [M]).
      axes: static; store the covariances in the axis-block form (:mod:`mmot_jax.kalman_axes`, exact
        for P0 / Q / R zero off the axis blocks), else as full matrices.
    Returns:
      TrackState with no live track.
    """
    zeros_i = jnp.zeros((capacity,), jnp.int32)
    return TrackState(
        mean=jnp.zeros((STATE_DIM, capacity), dtype),
        cov=jnp.zeros(((kalman_axes.STATE_ROWS,) if axes else (STATE_DIM, STATE_DIM)) + (capacity,), dtype),
        label=zeros_i,
        track_id=jnp.full((capacity,), NO_ID, jnp.int32),
        hits=zeros_i,
        time_since_update=zeros_i,
        age=zeros_i,
        score=jnp.zeros((capacity,), dtype),
        valid=jnp.zeros((capacity,), bool),
        confirmed=jnp.zeros((capacity,), bool) if confirmable else None,
        next_id=jnp.zeros((), jnp.int32),
        frame_index=jnp.zeros((), jnp.int32),
        feature=feature,
    )


def _is_axes(state: TrackState) -> bool:
    """Static: the table stores its covariances in the axis-block form ([15, M])?"""
    return state.cov.ndim == 2


def full_cov(state: TrackState) -> jax.Array:
    """The state covariances as full matrices [11, 11, M], whichever form the table stores."""
    return kalman_axes.full_state_cov(state.cov) if _is_axes(state) else state.cov


def full_innovation_cov(s: jax.Array) -> jax.Array:
    """S of :func:`innovation_factors` as full matrices [9, 9, M], whichever form it came in."""
    return kalman_axes.full_obs_cov(s) if s.ndim == 2 else s


def _initial_cov(state: TrackState, P0: jax.Array, label: jax.Array) -> jax.Array:
    """P0 [C, 11, 11] of each slot's class label [M], in the form of the table."""
    if _is_axes(state):
        return kalman_axes.per_track(kalman_axes.compact_state(P0), label)
    return kalman.per_track(P0, label)


def _where_rows(mask: jax.Array, new: Any, old: Any) -> Any:
    """Row-wise select of two pytrees with leaves [M, ...] by mask [M]."""

    def sel(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(sel, new, old)


def _where_cols(mask: jax.Array, new: jax.Array, old: jax.Array) -> jax.Array:
    """Column-wise select of table-layout arrays [..., M] by mask [M]."""
    return jnp.where(mask, new, old)


def predict_tracks(state: TrackState, Q: jax.Array, advance: jax.Array | bool = True) -> TrackState:
    """Kalman-predict every live track; age and time_since_update + 1.

    Args:
      state: track table.
      Q: [C, 11, 11] per-class process noise (indexed by the track label).
      advance: [] bool; False leaves the table unchanged (a padded frame), at no extra cost.
    Returns:
      The predicted track table (empty slots unchanged).
    """
    if _is_axes(state):
        q = kalman_axes.per_track(kalman_axes.compact_state(Q), state.label)
        mean, cov = kalman_axes.predict(state.mean, state.cov, q)
    else:
        mean, cov = kalman.predict_table(state.mean, state.cov, kalman.per_track(Q, state.label))
    live = state.valid & advance
    step = live.astype(jnp.int32)
    return state.replace(
        mean=_where_cols(live, mean, state.mean),
        cov=_where_cols(live, cov, state.cov),
        age=state.age + step,
        time_since_update=state.time_since_update + step,
    )


def innovation_factors(
    state: TrackState, R: jax.Array, obs_mask: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Predicted observations and innovation covariances of every slot, with their L^-1.

    Args:
      state: predicted track table.
      R: [C, 9, 9] per-class observation noise.
      obs_mask: [9] observation mask.
    Returns:
      (o_hat [9, M], S [9, 9, M], L^-1 [9, 9, M]), or S and L^-1 [11, M] in the axis-block form of
      the table (:mod:`mmot_jax.kalman_axes`); L^-1 serves both the distance and the update.
    """
    if _is_axes(state):
        r = kalman_axes.per_track(kalman_axes.compact_obs(R), state.label)
        o_hat, s = kalman_axes.innovation(state.mean, state.cov, r, obs_mask)
        return o_hat, s, kalman_axes.inverse_cholesky(s)
    o_hat, s = kalman.innovation_table(state.mean, state.cov, kalman.per_track(R, state.label), obs_mask)
    return o_hat, s, kalman.inverse_cholesky_table(s)


def update_matched(
    state: TrackState,
    trk_to_det: jax.Array,
    det_obs: jax.Array,
    det_score: jax.Array,
    linv: jax.Array,
    obs_mask: jax.Array,
) -> TrackState:
    """PT-2020 update of the matched tracks (heading alignment + Kalman update); hits, score, tsu.

    Args:
      state: predicted track table.
      trk_to_det: [M] int32 detection matched to each slot, UNMATCHED otherwise.
      det_obs: [N, 9] detection observations.
      det_score: [N] detection scores.
      linv: [9, 9, M] (or [11, M]) L^-1 of the predicted innovation covariances
        (:func:`innovation_factors`).
      obs_mask: [9] observation mask.
    Returns:
      Track table with matched rows updated (features are handled by the caller).
    """
    matched = trk_to_det != UNMATCHED
    safe = jnp.where(matched, trk_to_det, 0)
    m = trk_to_det.shape[0]
    obs = det_obs[safe].T if det_obs.shape[0] else jnp.zeros((OBS_DIM, m), det_obs.dtype)
    score = det_score[safe] if det_score.shape[0] else jnp.zeros(trk_to_det.shape, det_score.dtype)
    update = kalman_axes.update if _is_axes(state) else kalman.update_table
    mean, cov = update(state.mean, state.cov, obs, linv, obs_mask)
    return state.replace(
        mean=_where_cols(matched, mean, state.mean),
        cov=_where_cols(matched, cov, state.cov),
        hits=state.hits + matched.astype(jnp.int32),
        time_since_update=jnp.where(matched, 0, state.time_since_update),
        score=jnp.where(matched, score, state.score),
    )


def delete_dead(state: TrackState, max_age: jax.Array) -> TrackState:
    """Free the slots of tracks with time_since_update >= max_age (they are not reported this frame)."""
    alive = state.valid & (state.time_since_update < max_age)
    return state.replace(valid=alive, track_id=jnp.where(alive, state.track_id, NO_ID))


def prefix_count(mask: jax.Array) -> jax.Array:
    """Inclusive running count of a bool vector: [L] -> [L] int32 (any leading axes).

    Bit-packed (:func:`mmot_jax.matching.pack_bits`): the count at entry j of word w is the set bits
    of w up to bit j plus those of the words before w, all exact integers. ``jnp.cumsum`` gave the
    same numbers in about five kernels per call (XLA's CPU backend splits a running sum into blocks,
    their totals and a second running sum); this is two or three, on [S, 24] to [S, 256] masks.
    """
    length = mask.shape[-1]
    words = pack_bits(mask)  # [..., W]
    within = jax.lax.population_count(words[..., None] & _BITS_UP_TO).astype(jnp.int32)  # [..., W, 32]
    before = count_before(jax.lax.population_count(words).astype(jnp.int32))  # [..., W]
    count = within + before[..., None]
    return count.reshape(mask.shape[:-1] + (count.shape[-2] * 32,))[..., :length]


# bits 0..j set, for j = 0..31 (NumPy: a literal of the program)
_BITS_UP_TO = np.right_shift(np.uint32(0xFFFFFFFF), np.uint32(31) - np.arange(32, dtype=np.uint32))


def allocate_slots(free: jax.Array, want: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Deterministic slot allocation: the r-th requesting detection gets the r-th lowest free slot.

    Args:
      free: [M] bool free slots.
      want: [N] bool detections that request a new track.
    Returns:
      (slot [N] int32 assigned slot or M where none, rank [N] int32 0-based rank among requesters,
       overflow [] int32 number of requests that did not fit).
    """
    m = free.shape[0]
    if m == 0 or want.shape[0] == 0:
        none = jnp.full(want.shape, m, jnp.int32)
        return none, jnp.zeros(want.shape, jnp.int32), jnp.sum(want, dtype=jnp.int32)
    free_rank = prefix_count(free) - 1  # rank of each free slot among the free ones
    n_free = free_rank[-1] + 1
    # free_slots[r] = the r-th lowest free slot (m past the last one)
    free_slots = jnp.full((m,), m, jnp.int32).at[jnp.where(free, free_rank, m)].set(
        jnp.arange(m, dtype=jnp.int32), mode="drop"
    )
    rank = prefix_count(want) - 1
    fits = want & (rank < n_free)
    slot = jnp.where(fits, free_slots[jnp.clip(rank, 0, m - 1)], m)
    overflow = jnp.sum(want, dtype=jnp.int32) - jnp.sum(fits, dtype=jnp.int32)
    return slot.astype(jnp.int32), rank, overflow


def birth(
    state: TrackState,
    want: jax.Array,
    det_obs: jax.Array,
    det_score: jax.Array,
    det_label: jax.Array,
    P0: jax.Array,
    obs_mask: jax.Array,
    confirm: jax.Array | bool = False,
) -> tuple[TrackState, jax.Array, jax.Array]:
    """New tracks for the requesting detections: mean (box, dx, dy, 0, 0), cov P0[label], hits 1.

    The initial velocity is the detector velocity on observed rows and zero on switched-off ones, so a
    masked dataset starts from rest exactly like the 7-D PT filter. Written as a gather per slot (the
    detection born into it) rather than a scatter per detection: one vectorised select per table row.

    Args:
      state: track table after deletion.
      want: [N] bool detections that get a new track.
      det_obs: [N, 9] detection observations.
      det_score: [N] scores.
      det_label: [N] int32 classes.
      P0: [C, 11, 11] per-class initial covariance.
      obs_mask: [9] observation mask.
      confirm: [N] bool (or a scalar for all): the new track is reported from its first frame, without
        the min_hits probation (:func:`reported`).
    Returns:
      (state, born [M] int32 detection born into each slot or NO_DET, overflow [] int32).
    """
    m = state.valid.shape[0]
    n = det_obs.shape[0]
    slot, rank, overflow = allocate_slots(~state.valid, want)
    born = born_from(slot, m)  # [M] detection born into each slot, NO_DET elsewhere
    if n == 0 or m == 0:
        return state, born, overflow
    dtype = state.mean.dtype
    vel = det_obs[:, VEL_OBS] * obs_mask[VEL_OBS].astype(dtype)
    box = det_obs[:, :BOX_DIM].at[:, kalman.YAW].set(wrap_angle(det_obs[:, kalman.YAW]))
    new = born != NO_DET
    src = jnp.clip(born, 0, n - 1)
    label = det_label[src]
    mean = jnp.concatenate([box[src].T, vel[src].T, jnp.zeros((STATE_DIM - OBS_DIM, m), dtype)], axis=0)
    new_id = state.next_id + rank[src]
    if state.confirmed is None and confirm is not False:
        raise ValueError("birth: confirm needs a table made with confirmable=True")

    state = state.replace(
        mean=_where_cols(new, mean, state.mean),
        cov=_where_cols(new, _initial_cov(state, P0, label).astype(dtype), state.cov),
        label=jnp.where(new, label, state.label),
        track_id=jnp.where(new, new_id, state.track_id),
        hits=jnp.where(new, 1, state.hits),
        time_since_update=jnp.where(new, 0, state.time_since_update),
        age=jnp.where(new, 0, state.age),
        score=jnp.where(new, det_score[src].astype(state.score.dtype), state.score),
        valid=state.valid | new,
        confirmed=None if state.confirmed is None else jnp.where(
            new, jnp.broadcast_to(jnp.asarray(confirm, bool), (n,))[src], state.confirmed),
        next_id=state.next_id + jnp.sum(new, dtype=jnp.int32),
    )
    return state, born, overflow


def reported(state: TrackState, max_age: jax.Array, min_hits: jax.Array) -> jax.Array:
    """PT-2020 reporting rule: [M] bool, tsu < max_age and (hits >= min_hits or frame_index < min_hits
    or confirmed at birth)."""
    confirmed = (state.hits >= min_hits) | (state.frame_index < min_hits)
    if state.confirmed is not None:
        confirmed = confirmed | state.confirmed
    return state.valid & (state.time_since_update < max_age) & confirmed


def born_from(slot: jax.Array, capacity: int) -> jax.Array:
    """Inverse of the birth slot map: [N] slot per detection -> [M] int32 detection per slot or NO_DET."""
    n = slot.shape[0]
    out = jnp.full((capacity,), NO_DET, jnp.int32)
    return out.at[slot].set(jnp.arange(n, dtype=jnp.int32), mode="drop")


CAPACITY_MULTIPLE = 32  # a sized track table is a whole number of the greedy matcher's 32-slot words


def active_detections(dets: Any, min_score: float | None) -> np.ndarray:
    """[S, T, N] (host) bool: valid detections with score >= ``min_score`` (None: every valid one), in
    the tracker's float32 comparison — the detections that can match or start a track."""
    active = np.asarray(dets.valid, bool)
    if min_score is not None:
        active = active & (np.asarray(dets.score) >= np.float32(min_score))
    return active


def live_track_bound(active: np.ndarray, frame_valid: np.ndarray, max_age: int) -> int:
    """The most slots a track table of these detections can ever need (host side, NumPy).

    A slot is taken after frame t only by a track matched or born in one of the last ``max_age`` valid
    frames (a track with time_since_update >= max_age is deleted before the births), and each active
    detection updates or starts at most one track. So at most ``sum_{k < max_age} n_active(t - k)``
    slots are in use after frame t, counting valid frames only (a padded frame does not age the
    table). The bound holds for every matcher, cost and birth rule (a learned birth gate only removes
    births), so a table of this size never overflows.

    Args:
      active: [S, T, N] (or [T, N]) bool detections that can match or start a track.
      frame_valid: [S, T] (or [T]) bool real frames.
      max_age: the largest max_age the table is stepped with.
    Returns:
      The bound (0 for no detection).
    """
    active = np.asarray(active, bool)
    frame_valid = np.asarray(frame_valid, bool)
    if active.ndim == 2:
        active, frame_valid = active[None], frame_valid[None]
    counts = active.sum(axis=-1)  # [S, T]
    best = 0
    for scene_counts, valid in zip(counts, frame_valid, strict=True):
        c = np.concatenate([[0], np.cumsum(scene_counts[valid])])
        width = min(int(max_age), len(c) - 1)
        if width > 0:
            best = max(best, int((c[width:] - c[:-width]).max()))
    return best


def sized_capacity(active: np.ndarray, frame_valid: np.ndarray, max_age: int) -> int:
    """:func:`live_track_bound` rounded up to a multiple of :data:`CAPACITY_MULTIPLE` (at least one)."""
    bound = live_track_bound(active, frame_valid, max_age)
    return max(CAPACITY_MULTIPLE, -(-bound // CAPACITY_MULTIPLE) * CAPACITY_MULTIPLE)
