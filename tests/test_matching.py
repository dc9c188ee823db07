"""Greedy matching vs a NumPy sorted-list greedy, Hungarian vs scipy.optimize.linear_sum_assignment."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mmot_jax import matching

SIZES = [(0, 0), (0, 4), (4, 0), (1, 1), (1, 5), (5, 1), (6, 9), (9, 6), (20, 20)]


def np_greedy(cost, adm):
    """PT-2020 greedy: walk all admissible pairs in ascending (cost, det, trk) order."""
    n, m = cost.shape
    d2t, t2d = -np.ones(n, int), -np.ones(m, int)
    for _, d, t in sorted((cost[d, t], d, t) for d, t in zip(*np.nonzero(adm), strict=True)):
        if d2t[d] < 0 and t2d[t] < 0:
            d2t[d], t2d[t] = t, d
    return d2t, t2d


def assert_batch_equals_numpy_greedy(costs, adm):
    """The vmapped greedy on a batch [B, N, M] equals the NumPy sorted-list greedy scene by scene."""
    d2t, t2d = jax.jit(jax.vmap(matching.greedy_match))(jnp.asarray(costs), jnp.asarray(adm))
    for b in range(costs.shape[0]):
        want_d, want_t = np_greedy(costs[b], adm[b])
        np.testing.assert_array_equal(np.asarray(d2t[b]), want_d)
        np.testing.assert_array_equal(np.asarray(t2d[b]), want_t)


def check_consistent(d2t, t2d, adm):
    for d, t in enumerate(d2t):
        if t >= 0:
            assert t2d[t] == d and adm[d, t]
    assert (d2t >= 0).sum() == (t2d >= 0).sum()


@pytest.mark.parametrize("n,m", SIZES)
@pytest.mark.parametrize("density", [0.0, 0.3, 1.0])
def test_greedy_matches_numpy(n, m, density):
    rng = np.random.default_rng(n * 100 + m + int(density * 10))
    for trial in range(5):
        # integer costs on odd trials: many ties, broken by (det, trk) index like a stable sort
        cost = rng.integers(0, 4, (n, m)).astype(np.float32) if trial % 2 else rng.random((n, m), np.float32)
        adm = rng.random((n, m)) < density
        d2t, t2d = jax.jit(matching.greedy_match)(jnp.asarray(cost), jnp.asarray(adm))
        want_d, want_t = np_greedy(cost, adm)
        np.testing.assert_array_equal(np.asarray(d2t), want_d)
        np.testing.assert_array_equal(np.asarray(t2d), want_t)
        check_consistent(np.asarray(d2t), np.asarray(t2d), adm)


def test_greedy_dense_rows_take_the_whole_matrix_path():
    """Dense scenes (more admissible pairs than the pair list holds): the whole-matrix rounds run.

    The batch mixes such scenes with sparse ones (which stay on the list path), and the adversarial
    costs make every round accept a single pair: both paths must still equal the sorted-list greedy.
    """
    rng = np.random.default_rng(7)
    n, m = 30, 12
    assert m > matching.PAIRS_PER_ROW
    costs = rng.random((16, n, m), np.float32)
    # adversarial: the cheapest pairs all share one track, so one round accepts a single match
    costs[:, :, 0] -= 1.0
    adm = np.ones((16, n, m), bool)
    adm[8:] = rng.random((8, n, m)) < 0.06  # sparse scenes: ~0.7 pairs per row, within the list
    assert (adm[8:].sum(axis=(1, 2)) <= matching.PAIRS_PER_ROW * n).all()
    assert_batch_equals_numpy_greedy(costs, adm)


def test_greedy_pair_list_overflow_takes_the_whole_matrix_path():
    """More pairs in all than the pair list holds (PAIRS_PER_ROW per row): the whole-matrix rounds run
    for those scenes, the others stay on the list; all equal the sorted-list greedy, ties included."""
    rng = np.random.default_rng(11)
    n, m, b = 10, 40, 8
    per_row = math.ceil(matching.PAIRS_PER_ROW) + 1
    adm = np.zeros((b, n, m), bool)
    for s in range(b):
        for d in range(n):
            adm[s, d, rng.choice(m, per_row if s < b // 2 else 1, replace=False)] = True
    costs = rng.integers(0, 3, (b, n, m)).astype(np.float32)
    assert_batch_equals_numpy_greedy(costs, adm)


def test_greedy_long_rows_within_the_budget_stay_on_the_list():
    """A few rows with up to 40 pairs (across several packed words, bits in every position) and the
    total within the list: equal to the sorted-list greedy, ties included."""
    rng = np.random.default_rng(13)
    n, m, b = 60, 70, 6
    adm = np.zeros((b, n, m), bool)
    for s in range(b):
        for d in rng.choice(n, 2, replace=False):
            adm[s, d, rng.choice(m, 40, replace=False)] = True
    assert (adm.sum(axis=(1, 2)) <= matching.PAIRS_PER_ROW * n).all()
    costs = rng.integers(0, 4, (b, n, m)).astype(np.float32)
    assert_batch_equals_numpy_greedy(costs, adm)


@pytest.mark.parametrize("n,m", SIZES)
@pytest.mark.parametrize("density", [0.3, 1.0])
def test_hungarian_matches_scipy(n, m, density):
    rng = np.random.default_rng(n * 7 + m)
    for _ in range(4):
        cost = rng.random((n, m)) * 10
        adm = rng.random((n, m)) < density
        with jax.enable_x64(True):
            d2t, t2d = jax.jit(matching.hungarian_match)(jnp.asarray(cost), jnp.asarray(adm))
        d2t, t2d = np.asarray(d2t), np.asarray(t2d)
        check_consistent(d2t, t2d, adm)
        # scipy on the admissible pairs only: forbidden pairs infinite, maximum-cardinality matching
        if n and m:
            big = np.where(adm, cost, np.inf)
            rows, cols = linear_sum_assignment_maxcard(big)
        else:
            rows, cols = np.zeros(0, int), np.zeros(0, int)
        assert (d2t >= 0).sum() == len(rows)
        got = cost[np.nonzero(d2t >= 0)[0], d2t[d2t >= 0]].sum()
        assert got == pytest.approx(cost[rows, cols].sum(), abs=1e-9)
        # random continuous costs: the optimum is unique, so the assignment itself must agree
        want = -np.ones(n, int)
        want[rows] = cols
        np.testing.assert_array_equal(d2t, want)


def linear_sum_assignment_maxcard(cost_inf):
    """scipy LSA of a matrix with forbidden (inf) pairs: the largest admissible matching of least cost."""
    finite = np.isfinite(cost_inf)
    if not finite.any():
        return np.zeros(0, int), np.zeros(0, int)
    # forbidden pairs: a cost larger than any admissible total, then drop them from the answer
    big = (np.abs(cost_inf[finite]).sum() + 1.0) * 2
    rows, cols = linear_sum_assignment(np.where(finite, cost_inf, big))
    keep = finite[rows, cols]
    return rows[keep], cols[keep]


@pytest.mark.parametrize("solver", ["scipy", "optax"])
def test_hungarian_batched_equals_one_matrix_at_a_time_and_both_solvers_agree(solver, monkeypatch):
    # The CPU solver is scipy through a host callback that receives a whole vmapped batch (two nested
    # vmaps here: grid points x scenes); the accelerator solver is optax's, in the graph.
    monkeypatch.setattr(matching, "assignment_solver", lambda: solver)
    rng = np.random.default_rng(19)
    cost = rng.random((2, 3, 6, 9)) * 10
    adm = rng.random((2, 3, 6, 9)) < 0.4
    with jax.enable_x64(True):
        batched = jax.jit(jax.vmap(jax.vmap(matching.hungarian_match)))(jnp.asarray(cost), jnp.asarray(adm))
        for i in range(2):
            for j in range(3):
                rows, cols = linear_sum_assignment_maxcard(np.where(adm[i, j], cost[i, j], np.inf))
                want = -np.ones(6, int)
                want[rows] = cols
                np.testing.assert_array_equal(np.asarray(batched[0][i, j]), want)


def test_hungarian_float32_close_to_scipy():
    rng = np.random.default_rng(3)
    cost = rng.random((64, 64)).astype(np.float32) * 11
    adm = rng.random((64, 64)) < 0.2
    d2t, _ = jax.jit(matching.hungarian_match)(jnp.asarray(cost), jnp.asarray(adm))
    d2t = np.asarray(d2t)
    rows, cols = linear_sum_assignment_maxcard(np.where(adm, cost.astype(np.float64), np.inf))
    assert (d2t >= 0).sum() == len(rows)
    got = cost[np.nonzero(d2t >= 0)[0], d2t[d2t >= 0]].astype(np.float64).sum()
    assert got == pytest.approx(cost[rows, cols].astype(np.float64).sum(), rel=1e-4)


def test_unknown_matcher_is_a_clear_error():
    with pytest.raises(ValueError, match="matcher"):
        matching.match("auction", jnp.zeros((2, 2)), jnp.ones((2, 2), bool))
