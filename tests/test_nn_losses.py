"""Each loss against a hand-computed case."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax.nn import losses as L


def _bce(p, y):
    return -(y * math.log(p) + (1 - y) * math.log(1 - p))


def _sig(x):
    return 1 / (1 + math.exp(-x))


def test_feature_distance_bce_hand_case():
    # Two recorded pairs: a positive (K = 0) with logit 1 and a negative (K = 1) with logit -2;
    # a third pair is padding. pos_weight 3 weighs the positive three times.
    logits = jnp.array([[[1.0, -2.0, 5.0]]])
    positive = jnp.array([[[True, False, False]]])
    mask = jnp.array([[[True, True, False]]])
    got = L.feature_distance_loss(logits, positive, mask, jnp.float32(3.0))
    want = (3 * _bce(_sig(1.0), 0) + _bce(_sig(-2.0), 1)) / 4
    assert float(got) == pytest.approx(want, rel=1e-5)


def test_init_prob_bce_hand_case():
    logits = jnp.array([[0.5, -1.0, 2.0]])
    target = jnp.array([[1.0, 0.0, 1.0]])
    mask = jnp.array([[True, True, False]])
    got = L.init_prob_loss(logits, target, mask, jnp.float32(2.0))
    want = (2 * _bce(_sig(0.5), 1) + _bce(_sig(-1.0), 0)) / 3
    assert float(got) == pytest.approx(want, rel=1e-5)


def test_empty_masks_give_zero():
    z = jnp.zeros((1, 2, 2))
    m = jnp.zeros((1, 2, 2), bool)
    assert float(L.feature_distance_loss(z, m, m, jnp.float32(1.0))) == 0.0
    out = L.coefficient_loss(z, m, m, L.CoefficientMargins.create(11, 6, 3, 3))
    assert all(float(v) == 0.0 for v in out.values())


def test_coefficient_loss_hand_case():
    # One frame, 2 detections x 2 tracks. Positives: (0,0) d=7 and (1,1) d=9.
    # Negatives: (0,1) d=10, (1,0) d=16. T=11, C_contr=6, C_pos=C_neg=3.
    d = jnp.array([[[7.0, 10.0], [16.0, 9.0]]])
    positive = jnp.array([[[True, False], [False, True]]])
    mask = jnp.ones((1, 2, 2), bool)
    out = L.coefficient_loss(d, positive, mask, L.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0))
    # Shared detection rows: det0: (pos 7, neg 10) -> max(0, 6-3)=3; det1: (pos 9, neg 16) -> 0.
    # Shared track columns: trk0: (pos 7, neg 16) -> 0; trk1: (pos 9, neg 10) -> 5.  Mean (3+0+0+5)/4.
    assert float(out["contr"]) == pytest.approx(2.0)
    # L_pos: max(0, 3-(11-7))=0, max(0, 3-(11-9))=1 -> 0.5.
    assert float(out["pos"]) == pytest.approx(0.5)
    # L_neg: max(0, 3-(10-11))=4, max(0, 3-(16-11))=0 -> 2.
    assert float(out["neg"]) == pytest.approx(2.0)
    assert float(out["total"]) == pytest.approx(4.5)


def test_coefficient_loss_ignores_unrecorded_pairs():
    d = jnp.array([[[7.0, 10.0], [16.0, 9.0]]])
    positive = jnp.array([[[True, False], [False, True]]])
    mask = jnp.array([[[True, True], [False, False]]])  # only row 0 recorded
    out = L.coefficient_loss(d, positive, mask, L.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0))
    assert float(out["contr"]) == pytest.approx(3.0)
    assert float(out["pos"]) == pytest.approx(0.0)
    assert float(out["neg"]) == pytest.approx(4.0)


def test_balanced_pos_weight():
    assert L.balanced_pos_weight(10, 90, 100.0) == pytest.approx(9.0)
    assert L.balanced_pos_weight(1, 10_000, 50.0) == 50.0
    assert L.balanced_pos_weight(0, 5, 50.0) == 1.0


def _contrastive_oracle(d, pos, neg, margin):
    """Plain loops over (row, positive i, negative j): sum and count of max(0, m - (d_j - d_i))."""
    d, pos, neg = (np.asarray(x) for x in (d, pos, neg))
    total, count = 0.0, 0
    for r in np.ndindex(d.shape[:-1]):
        for i in range(d.shape[-1]):
            for j in range(d.shape[-1]):
                if pos[r][i] and neg[r][j]:
                    total += max(0.0, margin - (float(d[r][j]) - float(d[r][i])))
                    count += 1
    return total, count


def _random_case(seed, shape, integer=False):
    rng = np.random.default_rng(seed)
    d = rng.integers(0, 25, shape) if integer else rng.uniform(0, 25, shape)
    d = d.astype(np.float32)
    recorded = rng.random(shape) < 0.4
    positive = rng.random(shape) < 0.3
    return d, positive & recorded, ~positive & recorded


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 3, 1), (2, 1, 5), (3, 7, 9), (2, 16, 32), (1, 0, 4)])
@pytest.mark.parametrize("integer", [False, True])  # integer distances: exact ties at the hinge kink
def test_fast_contrastive_equals_loops_and_dense(shape, integer):
    d, pos, neg = _random_case(sum(shape) + integer, shape, integer)
    margin = 6.0
    want_sum, want_count = _contrastive_oracle(d, pos, neg, margin)
    args = (jnp.asarray(d), jnp.asarray(pos), jnp.asarray(neg), jnp.float32(margin))
    fast = jax.jit(L.contrastive_terms)(*args)
    dense = L.dense_contrastive_terms(*args)
    assert int(fast[1]) == want_count == int(dense[1])
    assert float(fast[0]) == pytest.approx(want_sum, rel=1e-5, abs=1e-3)
    assert float(dense[0]) == pytest.approx(want_sum, rel=1e-5, abs=1e-3)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("integer", [False, True])
def test_fast_contrastive_gradient_equals_dense(seed, integer):
    d, pos, neg = _random_case(seed, (3, 12, 20), integer)
    args = (jnp.asarray(pos), jnp.asarray(neg), jnp.float32(6.0))
    g_fast = jax.jit(jax.grad(lambda x: L.contrastive_terms(x, *args)[0]))(jnp.asarray(d))
    g_dense = jax.grad(lambda x: L.dense_contrastive_terms(x, *args)[0])(jnp.asarray(d))
    np.testing.assert_allclose(np.asarray(g_fast), np.asarray(g_dense), atol=1e-4)


def test_coefficient_loss_matches_dense_form_under_vmap():
    # The whole L_coef (both contrast directions) equals the dense-hinge formula, batched with vmap.
    d, pos, neg = _random_case(7, (4, 2, 10, 12))
    positive, mask = pos, pos | neg
    margins = L.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0)

    def dense_contr(d, positive, mask):
        p, n = positive & mask, ~positive & mask
        s1, c1 = L.dense_contrastive_terms(d, p, n, margins.c_contr)
        s2, c2 = L.dense_contrastive_terms(*(jnp.swapaxes(x, -1, -2) for x in (d, p, n)), margins.c_contr)
        return (s1 + s2) / jnp.maximum(c1 + c2, 1)

    got = jax.vmap(lambda *a: L.coefficient_loss(*a, margins)["contr"])(d, positive, mask)
    want = jax.vmap(dense_contr)(d, positive, mask)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5)


def test_max_negatives_per_row_by_hand():
    # Example 0: detection 0 has negatives at tracks 0, 1, 2; track 3 has negatives at detections 0..4.
    mask = np.zeros((2, 5, 4), bool)
    mask[0, 0, :3] = True
    mask[0, :, 3] = True
    positive = np.zeros_like(mask)
    positive[0, 1, 3] = True  # one of track 3's pairs is a positive: 4 negatives in that column
    assert L.max_negatives_per_row(positive, mask, multiple=1) == 4
    assert L.max_negatives_per_row(positive, mask, multiple=8) == 8
    assert L.max_negatives_per_row(positive[:, :0], mask[:, :0]) == 0


@pytest.mark.parametrize("seed", range(3))
def test_bounded_contrastive_equals_dense(seed):
    # With the static bound K >= the negatives of every row, the top_k form is the dense form
    # (value and gradient); the bound comes from max_negatives_per_row of the same data.
    d, pos, neg = _random_case(100 + seed, (2, 12, 40))
    k = L.max_negatives_per_row(pos, pos | neg, multiple=1)
    assert 0 < k < 40
    args = (jnp.asarray(pos), jnp.asarray(neg), jnp.float32(6.0))
    fast = jax.jit(jax.value_and_grad(lambda x: L.contrastive_terms(x, *args, max_negatives=k)[0]))
    dense = jax.value_and_grad(lambda x: L.dense_contrastive_terms(x, *args)[0])
    (v_fast, g_fast), (v_dense, g_dense) = fast(jnp.asarray(d)), dense(jnp.asarray(d))
    assert float(v_fast) == pytest.approx(float(v_dense), rel=1e-5)
    np.testing.assert_allclose(np.asarray(g_fast), np.asarray(g_dense), atol=1e-4)
    bound = L.max_negatives_per_row(pos, pos | neg)
    margins = L.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0, max_negatives=bound)
    unbounded = L.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0)
    got = L.coefficient_loss(jnp.asarray(d), jnp.asarray(pos), jnp.asarray(pos | neg), margins)
    want = L.coefficient_loss(jnp.asarray(d), jnp.asarray(pos), jnp.asarray(pos | neg), unbounded)
    assert float(got["total"]) == pytest.approx(float(want["total"]), rel=1e-5)
