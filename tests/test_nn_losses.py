"""Each loss against a hand-computed case."""

import math

import jax.numpy as jnp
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
