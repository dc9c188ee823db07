"""Data association: greedy global-minimum-first (PT-2020) and Hungarian, both jit-able and vmappable.

Both take a cost matrix [N, M] (smaller is better) and its admissibility mask [N, M] and return the
assignment as two index arrays: ``det_to_trk`` [N] (track slot of each detection or :data:`UNMATCHED`)
and ``trk_to_det`` [M]. Only admissible pairs are ever returned.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

UNMATCHED = -1  # index of the partner of an unmatched detection or track
MATCHERS = ("greedy", "hungarian")
ROW_LIST = 8  # admissible pairs listed per detection row by the greedy (more: exact fallback)
PAIRS_PER_ROW = 2  # the greedy's pair list holds this many pairs per detection row (more: exact fallback)


def _empty(n: int, m: int) -> tuple[jax.Array, jax.Array]:
    return jnp.full((n,), UNMATCHED, jnp.int32), jnp.full((m,), UNMATCHED, jnp.int32)


def _free_pairs(admissible: jax.Array, det_to_trk: jax.Array, trk_to_det: jax.Array) -> jax.Array:
    return admissible & (det_to_trk[:, None] == UNMATCHED) & (trk_to_det[None, :] == UNMATCHED)


# bit j of a 32-bit word (NumPy, so a literal of the program rather than a kernel computing it)
BIT_WEIGHTS = np.left_shift(np.uint32(1), np.arange(32, dtype=np.uint32))


def pack_bits(mask: jax.Array) -> jax.Array:
    """A bool mask [..., L] as 32-bit words [..., W] (W = ceil(L / 32); bit j of word w = entry 32 w + j)."""
    length = mask.shape[-1]
    w = -(-length // 32)
    pad = [(0, 0)] * (mask.ndim - 1) + [(0, 32 * w - length)]
    bits = jnp.pad(mask.astype(bool), pad).reshape(mask.shape[:-1] + (w, 32))
    return jnp.sum(jnp.where(bits, BIT_WEIGHTS, np.uint32(0)), axis=-1, dtype=jnp.uint32)


def pack_bits_strided(mask: jax.Array) -> jax.Array:
    """A bool mask [..., L] as 32-bit words [..., W] with bit j of word w = entry j W + w (W = ceil(L /
    32)): the 32 entries of a word are W apart, so the packing reduces over a major axis, vectorised
    over the W words, where :func:`pack_bits` (bit j of word w = entry 32 w + j) reduces over the
    minor axis of 32."""
    length = mask.shape[-1]
    w = -(-length // 32)
    pad = [(0, 0)] * (mask.ndim - 1) + [(0, 32 * w - length)]
    bits = jnp.pad(mask.astype(bool), pad).reshape(mask.shape[:-1] + (32, w))
    return jnp.sum(jnp.where(bits, BIT_WEIGHTS[:, None], np.uint32(0)), axis=-2, dtype=jnp.uint32)


def count_before(count: jax.Array) -> jax.Array:
    """Exclusive running sum over the last axis of a few words' counts: [..., W] -> [..., W] int32.

    Summed over a NumPy [W, W] triangle (W is 1 to 8 words here): a cumsum is a reduce-window kernel
    of its own on CPU, the triangle fuses into its consumer."""
    w = count.shape[-1]
    earlier = np.arange(w)[None, :] < np.arange(w)[:, None]  # [W, W]: word v before word u
    return jnp.sum(jnp.where(earlier, count[..., None, :], 0), axis=-1, dtype=jnp.int32)


def _row_lists(admissible: jax.Array, k: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """k admissible track indices of every row (all of them when the row has <= k), from a bit-packed
    mask. The list order is the packing's (word by word), not the index order: the matching rounds
    break ties by the track index itself, so no order is needed.

    One pass packs each row into 32-bit words (:func:`pack_bits_strided`: bit j of word w = column
    j W + w, a packing vectorised over the words, 6 % faster tracker steps than 32 consecutive
    columns per word). Every word then
    gives up its k lowest set bits at once (k rounds of lowest-set-bit extraction, elementwise on the
    [N, W] words: one kernel), and the r-th bit of word w is the row's pair number (set bits in the
    words before w) + r: list entry j is read from the word whose pairs end past j (a comparison with
    the W word ends and a gather, where a one-hot sum over [N, k, W, k] took 4 % of the tracker step).
    Prefix sums or top_k over [N, M] would be the direct way, and both cost more than the whole rest
    of the tracker step on CPU; extracting across words one pair at a time (a reduction over the words
    per pair) compiled to 26 kernels.

    Returns:
      (trk [N, k] int32 column indices, valid [N, k] bool, more [N] bool: the row has > k pairs).
    """
    words = pack_bits_strided(admissible)  # [N, W]
    w = words.shape[1]
    pos, has, rest = [], [], words
    for _ in range(k):
        low = rest & (~rest + jnp.uint32(1))  # lowest set bit
        pos.append(31 - jax.lax.clz(low).astype(jnp.int32))
        has.append(rest != 0)
        rest = rest ^ low
    column = jnp.stack(pos, -1) * w + np.arange(w, dtype=np.int32)[:, None]  # [N, W, k]
    count = jax.lax.population_count(words).astype(jnp.int32)  # [N, W]
    before = count_before(count)  # pairs in the earlier words
    j = np.arange(k, dtype=np.int32)
    # entry j of a row's list is bit (j - before[w]) of the word w whose pairs end past j
    word = jnp.sum((before + count)[:, None, :] <= j[None, :, None], axis=2, dtype=jnp.int32)  # [N, k]
    total = jnp.sum(count, axis=1)
    valid = j[None, :] < total[:, None]
    safe = jnp.minimum(word, w - 1)
    r = jnp.clip(j[None, :] - jnp.take_along_axis(before, safe, axis=1), 0, k - 1)
    trk = jnp.take_along_axis(column.reshape(column.shape[0], -1), safe * k + r, axis=1)
    return jnp.where(valid, trk, 0), valid, total > k


def _pair_list(listed: jax.Array, budget: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The listed pairs of every row laid end to end in row order: a static ``budget`` of entries.

    Entry p belongs to the row whose segment [start, end) holds p, found by counting the segments that
    end at or before p (a comparison against the N segment ends, no prefix sum over pairs and no
    scatter).

    Args:
      listed: [N, K] bool, each row's valid entries first (:func:`_row_lists`).
      budget: static P.
    Returns:
      (flat [P] int32 index n * K + k of each entry's row-list slot, row [P] int32 its row (N past the
       last pair), over [] bool: the rows list more than P pairs).
    """
    n, k = listed.shape
    count = jnp.sum(listed, axis=1, dtype=jnp.int32)  # [N]
    end = jnp.cumsum(count)  # [N] exclusive end of each row's segment
    start = end - count
    p = np.arange(budget, dtype=np.int32)
    row = jnp.sum(end[None, :] <= p[:, None], axis=1, dtype=jnp.int32)  # [P]
    safe = jnp.minimum(row, n - 1)
    flat = safe * k + jnp.clip(p - start[safe], 0, k - 1)
    return flat, row, end[-1] > budget


def _list_round(trk, c, pairs, d2t, t2d):
    """One round of mutual minima over per-row pair lists.

    Order the pairs by (cost, detection, track). A free pair that is first in that order within its row
    and within its column is accepted by the sorted-list greedy: every pair before it has an end that
    is already matched. All such pairs share no end, so a round accepts them together.

    The rows' minima are reductions over their lists; the columns' need a segment minimum, which is
    two scatters over the P entries of the pair list (the N K row-list slots, mostly empty, made the
    scatters the costliest part of the tracker step); the tracks' partners then follow from the
    column side by gathers.

    Args:
      trk: [N, K] int32 listed columns of each row; c: [N, K] their costs (+inf: none).
      pairs: (flat [P], row [P]) the pair list (:func:`_pair_list`).
      d2t: [N] int32, t2d: [M] int32 the matches so far.
    Returns:
      (d2t, t2d, [] bool whether the round accepted a pair).
    """
    n, m = d2t.shape[0], t2d.shape[0]
    flat, row = pairs
    free = (c < jnp.inf) & (d2t[:, None] == UNMATCHED) & (t2d[trk] == UNMATCHED)
    cf = jnp.where(free, c, jnp.inf)
    row_min = jnp.min(cf, axis=1)
    row_first = jnp.min(jnp.where(free & (cf == row_min[:, None]), trk, m), axis=1)  # [N]
    listed = row < n
    cf_p = jnp.where(listed, cf.reshape(-1)[flat], jnp.inf)  # [P]
    trk_p = jnp.where(listed, trk.reshape(-1)[flat], m)
    col_min = jnp.full((m,), jnp.inf, c.dtype).at[trk_p].min(cf_p, mode="drop")
    at_col_min = (cf_p < jnp.inf) & (cf_p == col_min[jnp.minimum(trk_p, m - 1)])
    col_first = jnp.full((m,), n, jnp.int32).at[trk_p].min(jnp.where(at_col_min, row, n), mode="drop")
    best = jnp.minimum(row_first, m - 1)
    det = jnp.arange(n, dtype=jnp.int32)
    accept = (row_min < jnp.inf) & (col_first[best] == det)
    d2t = jnp.where(accept, best, d2t)
    # track m's partner is its column's first row, when that row took m
    partner = jnp.minimum(col_first, n - 1)
    took = (col_first < n) & accept[partner] & (best[partner] == np.arange(m, dtype=np.int32))
    t2d = jnp.where(took, col_first, t2d)
    return d2t, t2d, jnp.any(accept)


def greedy_match(cost: jax.Array, admissible: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Greedy global-minimum-first matching (PT-2020 ``greedy_match`` restricted to admissible pairs).

    Equivalent to: sort all admissible pairs by cost (ties by detection, then track index), walk the
    list and accept a pair iff neither end is matched yet. Implemented as rounds of mutual minima
    (:func:`_list_round`; the global minimum is always accepted, so rounds <= min(N, M), about 3 per
    frame on nuScenes-like scenes) over per-row lists of the admissible pairs: gated matrices are sparse
    (~80 admissible pairs of 128 x 256 per frame, at most 6 in a row), so a round costs a few [N, K]
    and [P] operations instead of passes over [N, M]. A frame with a row of more than :data:`ROW_LIST`
    pairs, or more than :data:`PAIRS_PER_ROW` N pairs in all, runs the same rounds on the whole matrix
    instead, inside a while loop that runs zero times when no frame of the batch needs it, so the
    result is exact in every case.

    Args:
      cost: [N, M] costs, smaller is better (values at non-admissible pairs are ignored).
      admissible: [N, M] bool.
    Returns:
      (det_to_trk [N] int32, trk_to_det [M] int32), UNMATCHED where unmatched.
    """
    n, m = cost.shape
    if n == 0 or m == 0:
        return _empty(n, m)
    k = min(ROW_LIST, m)
    trk, listed, more = _row_lists(admissible, k)
    c = jnp.where(listed, jnp.take_along_axis(cost, trk, axis=1), jnp.inf)
    flat, row, over = _pair_list(listed, min(n * k, PAIRS_PER_ROW * n))

    def body(carry):
        return _list_round(trk, c, (flat, row), carry[0], carry[1])

    # A frame with a longer row skips the list rounds: the matrix rounds below redo it from scratch.
    redo = jnp.any(more) | over
    d2t, t2d = _empty(n, m)
    d2t, t2d, _ = jax.lax.while_loop(lambda carry: carry[2], body, (d2t, t2d, ~redo))

    def full(carry):
        return _matrix_round(cost, admissible, carry[0], carry[1])

    d2t, t2d, _ = jax.lax.while_loop(lambda carry: carry[2], full, (d2t, t2d, redo))
    return d2t, t2d


def _first_min(c: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
    """Minimum of c along axis and the first index where it is reached (size of the axis if none)."""
    size = c.shape[axis]
    low = jax.lax.optimization_barrier(jnp.min(c, axis=axis))
    idx = jax.lax.broadcasted_iota(jnp.int32, c.shape, axis)
    at = jnp.expand_dims(low, axis)
    return low, jnp.min(jnp.where(c == at, idx, size), axis=axis)


def _matrix_round(cost, admissible, d2t, t2d):
    n, m = cost.shape
    c = jnp.where(_free_pairs(admissible, d2t, t2d), cost, jnp.inf)
    row_min, row_first = _first_min(c, 1)
    _, col_first = _first_min(c, 0)
    trk = jnp.minimum(row_first, m - 1)
    det = jnp.arange(n, dtype=jnp.int32)
    accept = (row_min < jnp.inf) & (col_first[trk] == det)
    d2t = jnp.where(accept, trk, d2t)
    t2d = t2d.at[jnp.where(accept, trk, m)].set(det, mode="drop")
    return d2t, t2d, jnp.any(accept)


def hungarian_match(cost: jax.Array, admissible: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Optimal assignment over admissible pairs, non-admissible pairs dropped.

    Non-admissible entries get a big cost B larger than any difference of admissible totals, so the
    solver first maximises the number of admissible pairs, then minimises their total cost (as scipy's
    linear_sum_assignment does on the same matrix). Costs are shifted to start at zero first to keep B
    small, which keeps float32 rounding of the solver's potentials small too.

    The solver: on the CPU backend scipy's ``linear_sum_assignment`` through a host callback
    (:func:`_scipy_assignment`: the exact optimum in float64, and 8x faster end to end than optax's
    in-graph solver on the AB3DMOT-style small/val run, 8.7 -> 1.1 s: the in-graph solver's
    augmenting-path while loops dominate); on an accelerator optax's ``hungarian_algorithm``, which stays
    on the device.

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
    if assignment_solver() == "scipy":
        rows, cols = _scipy_assignment(shifted)
    else:
        # optax (with its contrib optimisers) costs ~0.4 s of import: only this path needs it
        from optax.assignment import hungarian_algorithm

        rows, cols = hungarian_algorithm(shifted)
    keep = admissible[rows, cols]
    d2t, t2d = _empty(n, m)
    # Dropped pairs are routed to an out-of-range index, which ``mode="drop"`` discards.
    d2t = d2t.at[jnp.where(keep, rows, n)].set(cols.astype(jnp.int32), mode="drop")
    t2d = t2d.at[jnp.where(keep, cols, m)].set(rows.astype(jnp.int32), mode="drop")
    return d2t, t2d


def assignment_solver() -> str:
    """The Hungarian matcher's solver at trace time: "scipy" on the CPU backend, else "optax"."""
    return "scipy" if jax.default_backend() == "cpu" else "optax"


def _lsa_host(mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy's assignment of every [N, M] matrix of a [..., N, M] batch -> rows, cols [..., min(N, M)]."""
    from scipy.optimize import linear_sum_assignment

    mat = np.asarray(mat)
    lead, (n, m) = mat.shape[:-2], mat.shape[-2:]
    flat = mat.reshape(-1, n, m)
    rows = np.empty((flat.shape[0], min(n, m)), np.int32)
    cols = np.empty_like(rows)
    for i, one in enumerate(flat):
        rows[i], cols[i] = linear_sum_assignment(one)
    return rows.reshape(*lead, -1), cols.reshape(*lead, -1)


def _scipy_assignment(mat: jax.Array) -> tuple[jax.Array, jax.Array]:
    """[N, M] -> (rows, cols) [min(N, M)] int32 of scipy's linear_sum_assignment, callable under jit.

    Under vmap the callback receives the whole batch at once (``vmap_method="expand_dims"``) and loops
    over it on the host: one callback per frame of a batched scan, not one per scene."""
    k = min(mat.shape)
    out = (jax.ShapeDtypeStruct((k,), jnp.int32), jax.ShapeDtypeStruct((k,), jnp.int32))
    return jax.pure_callback(_lsa_host, out, mat, vmap_method="expand_dims")


def match(matcher: str, cost: jax.Array, admissible: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Dispatch on the static matcher name ("greedy" | "hungarian"); see :func:`greedy_match`."""
    if matcher == "greedy":
        return greedy_match(cost, admissible)
    if matcher == "hungarian":
        return hungarian_match(cost, admissible)
    raise ValueError(f"TrackerConfig.matcher must be one of {MATCHERS}, got {matcher!r}")
