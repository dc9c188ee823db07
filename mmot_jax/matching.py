"""Data association: greedy global-minimum-first (PT-2020) and Hungarian, both jit-able and vmappable.

Both take a cost matrix [N, M] (smaller is better) and its admissibility mask [N, M] and return the
assignment as two index arrays: ``det_to_trk`` [N] (track slot of each detection or :data:`UNMATCHED`)
and ``trk_to_det`` [M]. Only admissible pairs are ever returned.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from optax.assignment import hungarian_algorithm

UNMATCHED = -1  # index of the partner of an unmatched detection or track
MATCHERS = ("greedy", "hungarian")
TOPK_FACTOR = 2  # candidates per greedy round: TOPK_FACTOR * min(N, M) (FACTS.md: fastest on CPU)


def _empty(n: int, m: int) -> tuple[jax.Array, jax.Array]:
    return jnp.full((n,), UNMATCHED, jnp.int32), jnp.full((m,), UNMATCHED, jnp.int32)


def greedy_candidates(n: int, m: int) -> int:
    """Static number k of candidate pairs taken per greedy round for an [n, m] matrix (n, m >= 1)."""
    return min(n * m, TOPK_FACTOR * min(n, m))


def _free_pairs(admissible: jax.Array, det_to_trk: jax.Array, trk_to_det: jax.Array) -> jax.Array:
    return admissible & (det_to_trk[:, None] == UNMATCHED) & (trk_to_det[None, :] == UNMATCHED)


def _greedy_round(
    cost: jax.Array, free: jax.Array, det_to_trk: jax.Array, trk_to_det: jax.Array, k: int
) -> tuple[jax.Array, jax.Array]:
    """One round: the k cheapest free pairs in ascending order, accepted first-come if both ends are free.

    Exact continuation of the greedy: any pair not among the free ones has a matched end and would be
    rejected by the sorted-list greedy anyway.
    """
    m = cost.shape[1]
    neg = jnp.where(free, -cost, -jnp.inf).reshape(-1)
    # top_k breaks ties by lower flat index (detection-major), the oracle's stable sort order.
    vals, flat = jax.lax.top_k(neg, k)
    dets, trks = flat // m, flat % m
    candidate = vals > -jnp.inf

    def walk(i, carry):
        d2t, t2d = carry
        d, t = dets[i], trks[i]
        ok = candidate[i] & (d2t[d] == UNMATCHED) & (t2d[t] == UNMATCHED)
        d2t = d2t.at[d].set(jnp.where(ok, t, d2t[d]))
        t2d = t2d.at[t].set(jnp.where(ok, d, t2d[t]))
        return d2t, t2d

    return jax.lax.fori_loop(0, k, walk, (det_to_trk, trk_to_det))


def greedy_match(cost: jax.Array, admissible: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Greedy global-minimum-first matching (PT-2020 ``greedy_match`` restricted to admissible pairs).

    Equivalent to: sort all admissible pairs by cost (ties by detection, then track index), walk the
    list and accept a pair iff neither end is matched yet. Implemented as rounds of ``lax.top_k`` over
    the still-free admissible pairs (k = 2 min(N, M)) with a first-come walk; one round is exact while
    at most k pairs are admissible (the common case), further rounds run only when more were.

    Args:
      cost: [N, M] costs, smaller is better (values at non-admissible pairs are ignored).
      admissible: [N, M] bool.
    Returns:
      (det_to_trk [N] int32, trk_to_det [M] int32), UNMATCHED where unmatched.
    """
    n, m = cost.shape
    if n == 0 or m == 0:
        return _empty(n, m)
    k = greedy_candidates(n, m)

    def cond(carry):
        d2t, t2d = carry
        return jnp.any(_free_pairs(admissible, d2t, t2d))

    def body(carry):
        d2t, t2d = carry
        return _greedy_round(cost, _free_pairs(admissible, d2t, t2d), d2t, t2d, k)

    d2t, t2d = _empty(n, m)
    # The first round always runs (it is a no-op on an empty mask): saves one reduction per frame.
    d2t, t2d = body((d2t, t2d))
    return jax.lax.while_loop(cond, body, (d2t, t2d))


def hungarian_match(cost: jax.Array, admissible: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Optimal assignment over admissible pairs (optax Hungarian), non-admissible pairs dropped.

    Non-admissible entries get a big cost B larger than any difference of admissible totals, so the
    solver first maximises the number of admissible pairs, then minimises their total cost (as scipy's
    linear_sum_assignment does on the same matrix). Costs are shifted to start at zero first to keep B
    small, which keeps float32 rounding of the solver's potentials small too.

    Args:
      cost: [N, M] costs, smaller is better.
      admissible: [N, M] bool.
    Returns:
      (det_to_trk [N] int32, trk_to_det [M] int32), UNMATCHED where unmatched.
    """
    n, m = cost.shape
    if n == 0 or m == 0:
        return _empty(n, m)
    lo = jnp.min(jnp.where(admissible, cost, jnp.inf))
    hi = jnp.max(jnp.where(admissible, cost, -jnp.inf))
    any_adm = jnp.any(admissible)
    lo, hi = jnp.where(any_adm, lo, 0.0), jnp.where(any_adm, hi, 0.0)
    big = (hi - lo + 1.0) * (min(n, m) + 1)
    shifted = jnp.where(admissible, cost - lo, big).astype(cost.dtype)
    rows, cols = hungarian_algorithm(shifted)
    keep = admissible[rows, cols]
    d2t, t2d = _empty(n, m)
    # Dropped pairs are routed to an out-of-range index, which ``mode="drop"`` discards.
    d2t = d2t.at[jnp.where(keep, rows, n)].set(cols.astype(jnp.int32), mode="drop")
    t2d = t2d.at[jnp.where(keep, cols, m)].set(rows.astype(jnp.int32), mode="drop")
    return d2t, t2d


def match(matcher: str, cost: jax.Array, admissible: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Dispatch on the static matcher name ("greedy" | "hungarian"); see :func:`greedy_match`."""
    if matcher == "greedy":
        return greedy_match(cost, admissible)
    if matcher == "hungarian":
        return hungarian_match(cost, admissible)
    raise ValueError(f"TrackerConfig.matcher must be one of {MATCHERS}, got {matcher!r}")
