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
# The greedy's pair list holds P = this many pairs per detection row (more in a frame: the exact matrix
# rounds). A round's work grows with P: on the nuScenes-density batch (75.8 admissible pairs per frame
# on average, at most 145 for N = 128) the tracker ran 7 % faster with 1.5 than with 2 and 20 % slower
# with 4 (in one process).
PAIRS_PER_ROW = 1.5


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


def _select_bit(word: jax.Array, r: jax.Array) -> jax.Array:
    """Position of the r-th (0-based) set bit of each 32-bit word (r < popcount): a binary search on the
    popcounts of the lower halves, five elementwise steps."""
    pos = jnp.zeros(r.shape, jnp.int32)
    for half in (16, 8, 4, 2, 1):
        low = jax.lax.population_count(word & np.uint32((1 << half) - 1)).astype(jnp.int32)
        up = r >= low
        r = jnp.where(up, r - low, r)
        word = jnp.where(up, word >> np.uint32(half), word)
        pos = pos + jnp.where(up, half, 0)
    return pos


def _pairs_from_words(words: jax.Array, budget: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The admissible pairs of a packed mask (:func:`pack_bits_strided`) as one list of ``budget``
    entries, row by row: entry p is in the row whose segment of the list holds p (a comparison with
    the N row ends), in that row's word whose pairs end past p (with the W word ends), at that word's
    r-th set bit (:func:`_select_bit`). Gathers and compares on [P] only: no [N, M] pass, no scatter.

    Returns:
      (row [P] int32 (N past the last pair), trk [P] int32 (32 W >= M past the last pair), over []
       bool: more than P pairs).
    """
    n, w = words.shape
    count_w = jax.lax.population_count(words).astype(jnp.int32)  # [N, W]
    before_w = count_before(count_w)  # [N, W] pairs in the row's earlier words
    count = jnp.sum(count_w, axis=1)  # [N]
    end = jnp.cumsum(count)  # [N] exclusive end of each row's segment
    p = np.arange(budget, dtype=np.int32)
    row = jnp.sum(end[None, :] <= p[:, None], axis=1, dtype=jnp.int32)  # [P]
    safe = jnp.minimum(row, n - 1)
    within = p - (end - count)[safe]  # the entry's rank in its row
    word = jnp.sum((before_w + count_w)[safe] <= within[:, None], axis=1, dtype=jnp.int32)  # [P]
    word = jnp.minimum(word, w - 1)
    r = within - before_w[safe, word]
    bit = _select_bit(words[safe, word], jnp.clip(r, 0, 31))
    m = 32 * w
    listed = row < n
    return jnp.where(listed, row, n), jnp.where(listed, bit * w + word, m), end[-1] > budget


def _pair_round(row, trk, c, d2t, t2d):
    """One round of mutual minima over the pair list (:func:`_pairs_from_words`).

    Order the pairs by (cost, detection, track). A free pair that is first in that order within its row
    and within its column is accepted by the sorted-list greedy: every pair before it has an end that
    is already matched. All such pairs share no end, so a round accepts them together.

    The rows' and the columns' minima are scatters over the P entries of the list (ties broken by the
    index of the other end, so the list's order within a row does not matter); the tracks' partners
    follow from the column side by gathers. Scatters over [N, K] per-row list slots, mostly empty,
    had been the costliest part of the tracker step.

    Args:
      row, trk: [P] int32 the list's pairs (N, M past its end); c: [P] their costs (+inf past the end).
      d2t: [N] int32, t2d: [M] int32 the matches so far.
    Returns:
      (d2t, t2d, [] bool whether the round accepted a pair).
    """
    n, m = d2t.shape[0], t2d.shape[0]
    listed = row < n
    safe_r, safe_t = jnp.minimum(row, n - 1), jnp.minimum(trk, m - 1)
    free = listed & (d2t[safe_r] == UNMATCHED) & (t2d[safe_t] == UNMATCHED)
    cf = jnp.where(free, c, jnp.inf)
    row_min = jnp.full((n,), jnp.inf, c.dtype).at[row].min(cf, mode="drop")
    at_row = free & (cf == row_min[safe_r])
    row_first = jnp.full((n,), m, jnp.int32).at[row].min(jnp.where(at_row, trk, m), mode="drop")
    col_min = jnp.full((m,), jnp.inf, c.dtype).at[trk].min(cf, mode="drop")
    at_col = free & (cf == col_min[safe_t])
    col_first = jnp.full((m,), n, jnp.int32).at[trk].min(jnp.where(at_col, row, n), mode="drop")
    best = jnp.minimum(row_first, m - 1)
    det = jnp.arange(n, dtype=jnp.int32)
    accept = (row_min < jnp.inf) & (col_first[best] == det)
    d2t = jnp.where(accept, best, d2t)
    partner = jnp.minimum(col_first, n - 1)
    took = (col_first < n) & accept[partner] & (best[partner] == np.arange(m, dtype=np.int32))
    t2d = jnp.where(took, col_first, t2d)
    return d2t, t2d, jnp.any(accept)


def greedy_match(cost: jax.Array, admissible: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Greedy global-minimum-first matching (PT-2020 ``greedy_match`` restricted to admissible pairs).

    Equivalent to: sort all admissible pairs by cost (ties by detection, then track index), walk the
    list and accept a pair iff neither end is matched yet. Implemented as rounds of mutual minima
    (:func:`_pair_round`; the global minimum is always accepted, so rounds <= min(N, M), about 3.6 per
    frame on nuScenes-like scenes) over a list of the admissible pairs (:func:`_pairs_from_words`):
    gated matrices are sparse (77 admissible pairs of 128 x 256 per frame on average, at most 131), so
    a round costs a few [P] operations instead of passes over [N, M]. A frame with more than
    :data:`PAIRS_PER_ROW` N pairs runs the same rounds on the whole matrix instead, inside a while loop
    that runs zero times when no frame of the batch needs it, so the result is exact in every case.

    Args:
      cost: [N, M] costs, smaller is better (values at non-admissible pairs are ignored).
      admissible: [N, M] bool.
    Returns:
      (det_to_trk [N] int32, trk_to_det [M] int32), UNMATCHED where unmatched.
    """
    n, m = cost.shape
    if n == 0 or m == 0:
        return _empty(n, m)
    # Pairs over the list's budget: the matrix rounds below run instead, from scratch.
    row, trk, redo = _pairs_from_words(pack_bits_strided(admissible), int(PAIRS_PER_ROW * n))
    c = jnp.where(row < n, cost[jnp.minimum(row, n - 1), jnp.minimum(trk, m - 1)], jnp.inf)

    def body(carry):
        return _pair_round(row, trk, c, carry[0], carry[1])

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
