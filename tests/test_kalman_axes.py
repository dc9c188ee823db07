"""The axis-block Kalman forms (mmot_jax.kalman_axes) against NumPy filters written out by hand with full
11 x 11 matrices, on batches of random tracks whose covariances have the axis-block pattern."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import distances
from mmot_jax import kalman_axes as ka
from tests.test_kalman import np_A, np_H, np_kf_update

M = 12


def block_spd(rng, dim: int, scale: float = 1.0) -> np.ndarray:
    """[M, dim, dim] random SPD matrices zero off the axis blocks (a principal block of a PSD matrix is
    PSD: the masked product plus a diagonal stays SPD)."""
    pattern = ka.STATE_PATTERN if dim == 11 else ka.OBS_PATTERN
    a = rng.normal(size=(M, dim, dim))
    return scale * ((a @ np.swapaxes(a, 1, 2)) / dim * pattern + 0.1 * np.eye(dim))


def compact(full: np.ndarray) -> jax.Array:
    """[M, 11, 11] or [M, 9, 9] -> the compact table layout [15, M] or [11, M]."""
    fn = ka.compact_state if full.shape[-1] == 11 else ka.compact_obs
    return jnp.asarray(np.asarray(fn(jnp.asarray(full))).T)


def expand_lower(linv) -> np.ndarray:
    """Compact lower-triangular L^-1 [11, M] -> [M, 9, 9] (zero above the diagonal)."""
    linv = np.asarray(linv)
    full = np.zeros((linv.shape[1], 9, 9), linv.dtype)
    full[:, np.arange(9), np.arange(9)] = linv[:9].T
    for k, (i, j) in enumerate(ka.OBS_CROSS):
        full[:, i, j] = linv[9 + k]
    return full


def expand_state(c) -> np.ndarray:
    return np.moveaxis(np.asarray(ka.full_state_cov(c)), -1, 0)


def test_axis_structured_hand_cases():
    eye = lambda d: np.stack([np.eye(d)] * 2)  # noqa: E731
    assert ka.axis_structured(eye(11), eye(11), eye(9))
    p0 = eye(11)
    p0[:, 0, 7] = p0[:, 7, 0] = 0.3  # x with dx: inside a block
    assert ka.axis_structured(p0, eye(11), eye(9))
    off = eye(11)
    off[1, 0, 1] = off[1, 1, 0] = 1e-9  # x with y: off the blocks
    assert not ka.axis_structured(off, eye(11), eye(9))
    asym = eye(11)
    asym[0, 0, 7] = 0.3  # in the block but not symmetric
    assert not ka.axis_structured(asym, eye(11), eye(9))
    r = eye(9)
    r[0, 2, 7] = r[0, 7, 2] = 0.1  # z with dx
    assert not ka.axis_structured(eye(11), eye(11), r)
    nan = eye(9)
    nan[0, 4, 4] = np.nan
    assert not ka.axis_structured(eye(11), eye(11), nan)


def test_predict_matches_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(M, 11))
    x[:, 3], x[:, 10] = 3.0, 0.5  # heading crosses +pi: must come back wrapped
    P, Q = block_spd(rng, 11), block_spd(rng, 11, 0.1)
    with jax.enable_x64(True):
        m, c = jax.jit(ka.predict)(jnp.asarray(x.T), compact(P), compact(Q))
        m, c = np.asarray(m).T, expand_state(c)
    want = x @ np_A().T
    want[:, 3] -= 2 * math.pi
    np.testing.assert_allclose(m, want, atol=1e-12)
    np.testing.assert_allclose(c, np_A() @ P @ np_A().T + Q, atol=1e-12)


@pytest.mark.parametrize("masked", [False, True])
def test_innovation_and_inverse_factor_match_numpy(masked):
    rng = np.random.default_rng(1)
    x, P, R = rng.normal(size=(M, 11)), block_spd(rng, 11), block_spd(rng, 9, 0.3)
    mask = np.r_[np.ones(7), 0, 0] if masked else np.ones(9)
    with jax.enable_x64(True):
        o, s = jax.jit(ka.innovation)(jnp.asarray(x.T), compact(P), compact(R), jnp.asarray(mask))
        linv = jax.jit(ka.inverse_cholesky)(s)
        s_full = np.moveaxis(np.asarray(ka.full_obs_cov(s)), -1, 0)
        l_full = expand_lower(linv)
    H = np_H()
    want = H @ P @ H.T + R
    keep = mask.astype(bool)
    want[:, ~keep, :] = 0.0
    want[:, :, ~keep] = 0.0
    want[:, ~keep, ~keep] = 1.0  # switched-off rows: identity
    np.testing.assert_allclose(np.asarray(o).T, x[:, :9], atol=1e-12)
    np.testing.assert_allclose(s_full, want, atol=1e-12)
    np.testing.assert_allclose(l_full, np.linalg.inv(np.linalg.cholesky(want)), atol=1e-10)


@pytest.mark.parametrize("masked", [False, True])
def test_update_matches_textbook_filter(masked):
    """The factored update == the full-matrix textbook filter (7-D with the velocity rows off,
    whatever the masked observation values are)."""
    rng = np.random.default_rng(2)
    x, P, R = rng.normal(size=(M, 11)), block_spd(rng, 11), block_spd(rng, 9, 0.3)
    x[:, 3] = 0.2
    z = x[:, :9] + rng.normal(size=(M, 9)) * 0.3
    z[:, 3] = 0.4  # small heading change: no alignment, no wrap
    mask = np.r_[np.ones(7), 0, 0] if masked else np.ones(9)
    if masked:
        z[:, 7:] = rng.normal(size=(M, 2)) * 3  # junk in the switched-off rows
    with jax.enable_x64(True):
        mk = jnp.asarray(mask)
        _, s = ka.innovation(jnp.asarray(x.T), compact(P), compact(R), mk)
        m, c = jax.jit(ka.update)(jnp.asarray(x.T), compact(P), jnp.asarray(z.T), ka.inverse_cholesky(s), mk)
        m, c = np.asarray(m).T, expand_state(c)
    rows = 7 if masked else 9
    for k in range(M):
        wx, wp = np_kf_update(x[k], P[k], z[k, :rows], np.eye(rows, 11), R[k, :rows, :rows])
        np.testing.assert_allclose(m[k], wx, atol=1e-10)
        np.testing.assert_allclose(c[k], wp, atol=1e-10)


def test_mahalanobis_matches_numpy_solve():
    """D[n, m] from the compact L^-1 == sqrt(y^T S^-1 y) with the heading residual reduced mod pi."""
    rng = np.random.default_rng(3)
    n = 7
    P, R = block_spd(rng, 11), block_spd(rng, 9, 0.3)
    o_hat = rng.normal(size=(M, 9))
    det = o_hat[rng.integers(0, M, n)] + rng.normal(size=(n, 9))
    det[:2, 3] += math.pi  # a front / back flip: the residual is reduced modulo pi
    mask = np.ones(9)
    with jax.enable_x64(True):
        mean = jnp.asarray(np.concatenate([o_hat, np.zeros((M, 2))], axis=1).T)
        _, s = ka.innovation(mean, compact(P), compact(R), jnp.asarray(mask))
        got = np.asarray(jax.jit(distances.mahalanobis_matrix_table)(
            jnp.asarray(det), jnp.asarray(o_hat.T), ka.inverse_cholesky(s), jnp.asarray(mask)))
    S = np_H() @ P @ np_H().T + R
    for i in range(n):
        for j in range(M):
            y = det[i] - o_hat[j]
            y[3] -= math.pi * np.round(y[3] / math.pi)
            want = math.sqrt(y @ np.linalg.solve(S[j], y))
            assert got[i, j] == pytest.approx(want, rel=1e-10)


def test_update_stays_symmetric_psd_in_float32():
    """Large state uncertainty, tiny observation noise (where P - KHP loses PSD in float32)."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(M, 11)).astype(np.float32)
    x[:, 3] = 0.0
    P, R = block_spd(rng, 11, 100.0).astype(np.float32), block_spd(rng, 9, 1e-4).astype(np.float32)
    z = (x[:, :9] + rng.normal(size=(M, 9)) * 0.01).astype(np.float32)
    ones = jnp.ones(9)

    @jax.jit
    def update(x, P, z, R):
        _, s = ka.innovation(x, P, R, ones)
        return ka.update(x, P, z, ka.inverse_cholesky(s), ones)[1]

    c = expand_state(update(jnp.asarray(x.T), compact(P), jnp.asarray(z.T), compact(R))).astype(np.float64)
    eig = np.linalg.eigvalsh(c)
    assert (eig > -1e-6 * np.abs(eig).max(-1, keepdims=True)).all()
