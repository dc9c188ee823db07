"""Training losses of the two stages (paper §III-D), over padded frame batches with masks.

Conventions (the issue's): D_feat is a *distance*, so its BCE target is K = 0 for a positive pair
(same object) and K = 1 for a negative one. G4's target is 1 iff the unmatched detection is a real
object (a GT box of its class within the match radius).

Every loss is a masked mean: padded entries (mask False) contribute nothing, and an empty mask gives 0
(not NaN), so a batch without positives or negatives still yields finite gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mmot_jax import pytree


@pytree.dataclass
class CoefficientMargins:
    """The traced margins of the stage-2 loss (sweepable without recompiling)."""

    threshold: jax.Array  # [] T, the match threshold the combined distance is judged against (11)
    c_contr: jax.Array  # [] C_contr (6)
    c_pos: jax.Array  # [] C_pos (3)
    c_neg: jax.Array  # [] C_neg (3)
    # Static bound on the negatives of one contrast row (0: none). Set from the whole training set
    # (:func:`max_negatives_per_row`), so it is exact for every batch of it; see contrastive_terms.
    max_negatives: int = pytree.field(static=True, default=0)

    @classmethod
    def create(
        cls, threshold: float, c_contr: float, c_pos: float, c_neg: float, max_negatives: int = 0
    ) -> CoefficientMargins:
        as_f32 = lambda v: jnp.asarray(v, jnp.float32)
        return cls(as_f32(threshold), as_f32(c_contr), as_f32(c_pos), as_f32(c_neg), int(max_negatives))


def masked_mean(values: jax.Array, mask: jax.Array, weights: jax.Array | None = None) -> jax.Array:
    """sum(w * v over mask) / sum(w over mask); 0 for an empty mask."""
    w = mask.astype(values.dtype) if weights is None else jnp.where(mask, weights, 0.0).astype(values.dtype)
    total = jnp.sum(w)
    return jnp.sum(jnp.where(mask, values, 0.0) * w) / jnp.maximum(total, jnp.finfo(values.dtype).tiny)


def weighted_bce(logits: jax.Array, targets: jax.Array, mask: jax.Array, pos_weight: jax.Array) -> jax.Array:
    """Class-balanced binary cross-entropy on logits, masked mean.

    Entries with target 1 weigh ``pos_weight``, those with target 0 weigh 1; the mean is normalised by
    the total weight, so ``pos_weight = n_neg / n_pos`` gives both classes equal total influence.

    Args:
      logits: [...] pre-sigmoid scores.
      targets: [...] in {0, 1}.
      mask: [...] bool, True = real entry.
      pos_weight: [] weight of the target-1 entries.
    Returns:
      [] loss.
    """
    targets = targets.astype(logits.dtype)
    loss = optax.sigmoid_binary_cross_entropy(logits, targets)
    weights = jnp.where(targets > 0.5, pos_weight, 1.0)
    return masked_mean(loss, mask, weights)


def feature_distance_loss(
    logits: jax.Array, positive: jax.Array, pair_mask: jax.Array, pos_weight: jax.Array
) -> jax.Array:
    """Stage 1, G1+G2: BCE(D_feat, K) with K = 0 for positive (same-object) pairs.

    Positives are the rare class; ``pos_weight`` weighs them (K = 0 entries) against the negatives.

    Args:
      logits: [B, N, M] G2 logits (D_feat = sigmoid).
      positive: [B, N, M] bool.
      pair_mask: [B, N, M] bool, recorded pairs.
      pos_weight: [] weight of the positive pairs.
    Returns:
      [] loss.
    """
    # BCE(sigmoid(x), K=0) = BCE(sigmoid(-x), 1): flip the logit so the weighted class is the positive.
    return weighted_bce(-logits, positive, pair_mask, pos_weight)


def init_prob_loss(logits: jax.Array, target: jax.Array, mask: jax.Array, pos_weight: jax.Array) -> jax.Array:
    """Stage 1, G1+G4: BCE(P, P_target) over the unmatched detections.

    Args:
      logits: [B, N] G4 logits (P = sigmoid).
      target: [B, N] in {0, 1}: 1 iff a GT box of the class lies within the radius.
      mask: [B, N] bool, the unmatched real detections.
      pos_weight: [] weight of the target-1 entries.
    Returns:
      [] loss.
    """
    return weighted_bce(logits, target, mask, pos_weight)


def dense_contrastive_terms(
    d: jax.Array, pos: jax.Array, neg: jax.Array, margin: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Sum and count of max(0, margin - (d_j - d_i)) over (pos i, neg j) sharing the last-but-one axis.

    The direct form: materialises the [..., R, L, L] hinge tensor. Kept as the reference of
    :func:`contrastive_terms` (tests) — at L = 128 its [B, N, M, M] tensors made a stage-2 step ~12-25x
    slower than the rest of the step.

    Args:
      d: [..., R, L] distances; pairs are contrasted along L within each row R.
      pos, neg: [..., R, L] bool.
    Returns:
      ([] sum, [] count).
    """
    hinge = jax.nn.relu(margin - (d[..., None, :] - d[..., :, None]))  # [..., R, L_i, L_j]
    both = pos[..., :, None] & neg[..., None, :]
    return jnp.sum(jnp.where(both, hinge, 0.0)), jnp.sum(both)


def contrastive_terms(
    d: jax.Array, pos: jax.Array, neg: jax.Array, margin: jax.Array, max_negatives: int = 0
) -> tuple[jax.Array, jax.Array]:
    """Exactly :func:`dense_contrastive_terms`, in O(L log L) per row instead of O(L^2).

    For a positive i, max(0, m - (d_j - d_i)) > 0 iff d_j < d_i + m, so its row sum is
    k_i (m + d_i) - sum of the k_i smallest negative d_j, with k_i = #{neg j : d_j < d_i + m}: sort the
    row's negatives once, prefix-sum them, and find k_i by binary search. The gradient is the dense
    one (piecewise linear; at a kink d_j = d_i + m both forms take the zero side).

    Recorded pairs are sparse (only pairs inside the record gate): with ``max_negatives`` = K > 0, a
    static bound on the negatives of any row, the K smallest come from ``lax.top_k`` instead of a full
    sort (~7x faster at L = 128, K = 32 on CPU). Exact iff no row holds more than K negatives — the
    caller guarantees it (:func:`max_negatives_per_row` over the whole training set).

    Args / Returns: as :func:`dense_contrastive_terms`; ``max_negatives`` static (0: full sort).
    """
    length = d.shape[-1]
    if d.size == 0:
        return jnp.zeros((), d.dtype), jnp.zeros((), jnp.int32)
    rows = d.reshape(-1, length)
    pos_r, neg_r = pos.reshape(-1, length), neg.reshape(-1, length)
    # non-negatives sort to the end (+inf) and never satisfy d_j < d_i + m
    if 0 < max_negatives < length:
        sorted_neg = -jax.lax.top_k(jnp.where(neg_r, -rows, -jnp.inf), max_negatives)[0]
    else:
        sorted_neg = jnp.sort(jnp.where(neg_r, rows, jnp.inf), axis=-1)
    finite = jnp.isfinite(sorted_neg)
    prefix = jnp.cumsum(jnp.where(finite, sorted_neg, 0.0), axis=-1)
    prefix = jnp.concatenate([jnp.zeros_like(prefix[:, :1]), prefix], axis=-1)  # [R, L + 1]
    query = rows + margin
    k = jax.vmap(lambda a, v: jnp.searchsorted(a, v, side="left", method="scan"))(sorted_neg, query)
    below = jnp.take_along_axis(prefix, k, axis=-1)
    per_pos = k.astype(d.dtype) * query - below  # [R, L] row sum of each (would-be) positive i
    total = jnp.sum(jnp.where(pos_r, per_pos, 0.0))
    count = jnp.sum(jnp.sum(pos_r, axis=-1) * jnp.sum(neg_r, axis=-1))
    return total, count


def coefficient_loss(
    d: jax.Array, positive: jax.Array, pair_mask: jax.Array, margins: CoefficientMargins
) -> dict[str, jax.Array]:
    """Stage 2, G3: L_coef = L_contr + L_pos + L_neg on the combined distance d.

    - L_contr = mean over (positive i, negative j) of max(0, C_contr - (d_j - d_i)): a positive must be
      closer than a negative by the margin. The paper's printed formula has the difference the other
      way round (d_i - d_j), which would push positives *above* negatives and contradicts its own
      stated intent; the intent is implemented.
      Which (i, j) are contrasted: pairs of the same frame that share a detection (one detection, a
      positive track and a negative track: the matching decision of that row) or share a track (one
      track, a positive detection and a negative detection: the decision of that column). The mean is
      over the union of both sets.
    - L_pos = mean over positives of max(0, C_pos - (T - d_i)): positives at least C_pos below T.
    - L_neg = mean over negatives of max(0, C_neg - (d_j - T)): negatives at least C_neg above T.

    Args:
      d: [B, N, M] combined distances.
      positive: [B, N, M] bool.
      pair_mask: [B, N, M] bool, recorded pairs.
      margins: the traced T and margins.
    Returns:
      dict(total, contr, pos, neg) of [] losses.
    """
    pos = positive & pair_mask
    neg = ~positive & pair_mask
    # Shared detection: rows n, contrast over tracks m. Shared track: transpose, contrast over n.
    s_row, n_row = contrastive_terms(d, pos, neg, margins.c_contr, margins.max_negatives)
    d_t, pos_t, neg_t = (jnp.swapaxes(x, -1, -2) for x in (d, pos, neg))
    s_col, n_col = contrastive_terms(d_t, pos_t, neg_t, margins.c_contr, margins.max_negatives)
    contr = (s_row + s_col) / jnp.maximum(n_row + n_col, 1).astype(d.dtype)
    l_pos = masked_mean(jax.nn.relu(margins.c_pos - (margins.threshold - d)), pos)
    l_neg = masked_mean(jax.nn.relu(margins.c_neg - (d - margins.threshold)), neg)
    return {"total": contr + l_pos + l_neg, "contr": contr, "pos": l_pos, "neg": l_neg}


def max_negatives_per_row(positive: np.ndarray, pair_mask: np.ndarray, multiple: int = 8) -> int:
    """The largest number of negatives sharing a detection or a track in one example, rounded up to
    ``multiple`` (fewer distinct compiled shapes): a bound for ``CoefficientMargins.max_negatives``.

    Args:
      positive, pair_mask: [E, N, M] bool (host arrays of the whole training set).
    Returns:
      The bound (0 for no negatives).
    """
    neg = np.asarray(pair_mask) & ~np.asarray(positive)
    if neg.size == 0:
        return 0
    most = int(max(neg.sum(axis=-1).max(initial=0), neg.sum(axis=-2).max(initial=0)))
    return -(-most // multiple) * multiple


def balanced_pos_weight(num_pos: int, num_neg: int, max_weight: float) -> float:
    """n_neg / n_pos clipped to [1 / max_weight, max_weight] (1 when a class is absent)."""
    if num_pos == 0 or num_neg == 0:
        return 1.0
    return float(min(max(num_neg / num_pos, 1.0 / max_weight), max_weight))
