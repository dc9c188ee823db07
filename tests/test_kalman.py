"""The track-table Kalman forms the tracker runs (predict, innovation, L^-1, update) against NumPy filters
written out by hand, and the yaw rules."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import geometry, kalman


def rand_spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.1 * np.eye(d))


def np_A():
    a = np.eye(11)
    a[0, 7] = a[1, 8] = a[2, 9] = a[3, 10] = 1.0
    return a


def np_kf_update(x, P, z, H, R):
    """Textbook (non-Joseph) Kalman update in float64."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ (z - H @ x), (np.eye(len(x)) - K @ H) @ P


def np_H():
    h = np.zeros((9, 11))
    h[np.arange(9), np.arange(9)] = 1.0
    return h


# jitted: run op by op, the unrolled 9 x 9 / 11 x 11 table code is hundreds of tiny compiles
@jax.jit
def table_predict(x, P, Q):
    """predict_table of one track ([11], [11, 11]) through the table layout."""
    m, c = kalman.predict_table(jnp.asarray(x)[:, None], jnp.asarray(P)[..., None], jnp.asarray(Q)[..., None])
    return m[:, 0], c[..., 0]


@jax.jit
def table_update(x, P, z, R, mask):
    """innovation_table -> inverse_cholesky_table -> update_table of one track (what the tracker runs)."""
    mean, cov = jnp.asarray(x)[:, None], jnp.asarray(P)[..., None]
    _, s = kalman.innovation_table(mean, cov, jnp.asarray(R)[..., None], jnp.asarray(mask))
    linv = kalman.inverse_cholesky_table(s)
    m, c = kalman.update_table(mean, cov, jnp.asarray(z)[:, None], linv, jnp.asarray(mask))
    return m[:, 0], c[..., 0]


def test_wrap_angle():
    a = jnp.array([math.pi, -math.pi, 3 * math.pi / 2, -3 * math.pi / 2, 0.3, 7.0])
    want = np.array([-math.pi, -math.pi, -math.pi / 2, math.pi / 2, 0.3, 7.0 - 2 * math.pi])
    np.testing.assert_allclose(np.asarray(geometry.wrap_angle(a)), want, atol=1e-6)
    w = np.asarray(geometry.wrap_angle(jnp.linspace(-20, 20, 10001, dtype=jnp.float32)))
    assert (w >= -math.pi).all() and (w < math.pi).all()


def test_predict_matches_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=11)
    x[3], x[10] = 3.0, 0.5  # heading crosses +pi: must come back wrapped
    P, Q = rand_spd(rng, 11), rand_spd(rng, 11, 0.1)
    with jax.enable_x64(True):
        m, c = table_predict(x, P, Q)
    want = np_A() @ x
    want[3] -= 2 * math.pi
    np.testing.assert_allclose(np.asarray(m), want, atol=1e-12)
    np.testing.assert_allclose(np.asarray(c), np_A() @ P @ np_A().T + Q, atol=1e-12)


def test_inverse_cholesky_matches_numpy():
    rng = np.random.default_rng(5)
    S = np.stack([rand_spd(rng, 9) for _ in range(6)], axis=-1)  # [9, 9, M]
    with jax.enable_x64(True):
        linv = np.asarray(jax.jit(kalman.inverse_cholesky_table)(jnp.asarray(S)))
    for j in range(S.shape[-1]):
        np.testing.assert_allclose(linv[..., j], np.linalg.inv(np.linalg.cholesky(S[..., j])), atol=1e-10)


def test_update_matches_textbook_filter():
    rng = np.random.default_rng(1)
    H = np_H()
    with jax.enable_x64(True):
        for _ in range(10):
            x, P, R = rng.normal(size=11), rand_spd(rng, 11), rand_spd(rng, 9, 0.3)
            x[3] = 0.2
            z = H @ x + rng.normal(size=9) * 0.3
            z[3] = 0.4  # small heading change: no alignment, no wrap
            m, c = table_update(x, P, z, R, np.ones(9))
            wx, wp = np_kf_update(x, P, z, H, R)
            np.testing.assert_allclose(np.asarray(m), wx, atol=1e-10)
            np.testing.assert_allclose(np.asarray(c), wp, atol=1e-10)


def test_innovation_masks_rows_to_identity():
    rng = np.random.default_rng(2)
    x, P, R = rng.normal(size=11), rand_spd(rng, 11), rand_spd(rng, 9)
    mask = np.r_[np.ones(7), 0, 0]
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    o, S = kalman.innovation_table(f32(x)[:, None], f32(P)[..., None], f32(R)[..., None], f32(mask))
    o, S = np.asarray(o)[:, 0], np.asarray(S)[..., 0]
    Hn = np_H()
    want = Hn @ P @ Hn.T + R
    np.testing.assert_allclose(S[:7, :7], want[:7, :7], rtol=1e-5)
    np.testing.assert_array_equal(S[7:, 7:], np.eye(2))
    np.testing.assert_array_equal(S[:7, 7:], 0)
    np.testing.assert_allclose(o, Hn @ x, rtol=1e-6)


def test_masked_rows_equal_a_7d_filter():
    """9-D update with velocity rows off == the 7-D NumPy filter, whatever the masked obs values are."""
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        for _ in range(10):
            x, P, R = rng.normal(size=11), rand_spd(rng, 11), rand_spd(rng, 9, 0.3)
            x[3] = 0.1
            z = rng.normal(size=9) * 3  # junk in the masked rows 7, 8
            z[3] = 0.3
            m, c = table_update(x, P, z, R, np.r_[np.ones(7), 0, 0])
            H7 = np.eye(7, 11)
            wx, wp = np_kf_update(x, P, z[:7], H7, R[:7, :7])
            np.testing.assert_allclose(np.asarray(m), wx, atol=1e-10)
            np.testing.assert_allclose(np.asarray(c), wp, atol=1e-10)


def test_update_stays_symmetric_psd_in_float32():
    rng = np.random.default_rng(4)
    n = 256
    x = rng.normal(size=(n, 11)).astype(np.float32)
    x[:, 3] = 0.0
    # large state uncertainty, tiny observation noise: the regime where P - KHP loses PSD in float32
    P = np.stack([rand_spd(rng, 11, 100.0) for _ in range(n)]).astype(np.float32)
    R = np.stack([rand_spd(rng, 9, 1e-4) for _ in range(n)]).astype(np.float32)
    z = (x[:, :9] + rng.normal(size=(n, 9)) * 0.01).astype(np.float32)

    @jax.jit
    def update(x, P, z, R):  # the whole table at once, tracks last
        mean, cov, r = x.T, jnp.moveaxis(P, 0, -1), jnp.moveaxis(R, 0, -1)
        _, s = kalman.innovation_table(mean, cov, r, jnp.ones(9))
        return kalman.update_table(mean, cov, z.T, kalman.inverse_cholesky_table(s), jnp.ones(9))[1]

    c = np.moveaxis(np.asarray(update(*map(jnp.asarray, (x, P, z, R))), np.float64), -1, 0)
    np.testing.assert_array_equal(c, np.swapaxes(c, -1, -2))
    eig = np.linalg.eigvalsh(c)
    assert (eig > -1e-6 * np.abs(eig).max(-1, keepdims=True)).all()


@pytest.mark.parametrize(
    "trk,det,want",
    [
        (0.1, 0.4, 0.1),  # small difference: unchanged
        (3.0, -3.0, 3.0 - 2 * math.pi),  # across the seam: only the 2pi fix
        (0.1, 3.0, 0.1 + math.pi),  # pi flip (0.1 + pi wraps to -3.04), then the seam: +2pi
        (-0.2, -2.0, -0.2 - math.pi),  # pi flip to 2.94, then the seam: -2pi
        (1.0, 2.5, 1.0),  # 1.5 < pi/2 apart: unchanged
        (-1.0, 1.0, -1.0 + math.pi),  # 2 > pi/2 apart: pi flip, no seam
    ],
)
def test_align_yaw_hand_cases(trk, det, want):
    got = float(kalman.align_yaw(jnp.float32(trk), jnp.float32(det)))
    assert got == pytest.approx(want, abs=1e-5)
    assert abs(det - got) <= math.pi / 2 + 1e-5  # the update then sees the short residual


def test_update_with_yaw_alignment_residual_is_short():
    """A detection flipped by pi moves the heading by a small amount, as in PT-2020."""
    with jax.enable_x64(True):
        x = np.zeros(11)
        x[3] = 3.1
        P = np.eye(11)
        z = np.zeros(9)
        z[3] = geometry.wrap_angle(jnp.float64(3.1 + math.pi + 0.1))  # flipped and 0.1 further
        m, _ = table_update(x, P, z, np.eye(9), np.ones(9))
        # heading flipped to 3.1 + pi - 2pi, then moved half way (P = R = I) towards the detection
        want = ((3.1 - math.pi) + (3.1 - math.pi + 0.1)) / 2
        assert float(m[3]) == pytest.approx(want, abs=1e-9)
