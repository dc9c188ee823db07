"""Cost matrices against scipy / dense NumPy references and hand cases; gating and masking."""

from __future__ import annotations

import importlib.util
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.spatial.distance import mahalanobis as scipy_mahalanobis

from mmot_jax import distances
from tests.reference.layouts import mahalanobis_rows


def rand_spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.2 * np.eye(d))


def np_yaw_residual(det, trk):
    d = (det - trk + math.pi) % (2 * math.pi) - math.pi
    if abs(d) > math.pi / 2:
        d = (d + 2 * math.pi) % (2 * math.pi) - math.pi
    return d


@pytest.mark.parametrize(
    "det,trk,want",
    [(0.3, 0.1, 0.2), (3.1, -3.1, 6.2 - 2 * math.pi), (1.0, -1.0, 2.0 - math.pi), (-1.0, 1.0, math.pi - 2.0)],
)
def test_yaw_residual_mod_pi_hand_cases(det, trk, want):
    got = float(distances.yaw_residual_mod_pi(jnp.float32(det), jnp.float32(trk)))
    assert got == pytest.approx(want, abs=1e-5)
    assert abs(got) <= math.pi / 2 + 1e-6


@pytest.mark.parametrize("n,m", [(0, 3), (3, 0), (1, 1), (5, 7)])
@pytest.mark.parametrize("masked", [False, True])
def test_mahalanobis_matches_scipy(n, m, masked):
    rng = np.random.default_rng(n * 10 + m)
    det = rng.normal(size=(n, 9)) * 2
    det[:, 3] = rng.uniform(-math.pi, math.pi, n)
    o_hat = rng.normal(size=(m, 9)) * 2
    o_hat[:, 3] = rng.uniform(-math.pi, math.pi, m)
    S = np.array([rand_spd(rng, 9) for _ in range(m)]).reshape(m, 9, 9)
    mask = np.r_[np.ones(7), 0, 0] if masked else np.ones(9)
    rows = np.flatnonzero(mask)
    S_in = S.copy()
    if masked:  # what kalman.innovation hands over: identity-padded switched-off rows
        S_in[:, 7:, :] = 0
        S_in[:, :, 7:] = 0
        S_in[:, 7:, 7:] = np.eye(2)
    with jax.enable_x64(True):
        got = np.asarray(mahalanobis_rows(*map(jnp.asarray, (det, o_hat, S_in, mask))))
    assert got.shape == (n, m)
    for i in range(n):
        for j in range(m):
            y = det[i] - o_hat[j]
            y[3] = np_yaw_residual(det[i, 3], o_hat[j, 3])
            vi = np.linalg.inv(S[j][np.ix_(rows, rows)])
            assert got[i, j] == pytest.approx(scipy_mahalanobis(y[rows], np.zeros(len(rows)), vi), rel=1e-9)


def test_mahalanobis_float32_far_from_origin_keeps_gate_decisions():
    """Whitened form at a 2 km offset in float32 vs float64: no gate decision flips (STYLE.md)."""
    rng = np.random.default_rng(0)
    n, m, gate = 64, 64, 11.0
    centre = np.array([2000.0, -1500.0, 10.0])
    trk = rng.normal(size=(m, 9))
    trk[:, :3] = centre + rng.uniform(-50, 50, (m, 3))
    det = trk[rng.integers(0, m, n)] + rng.normal(size=(n, 9)) * 1.5
    S = np.stack([rand_spd(rng, 9, 0.5) for _ in range(m)])
    args = (det, trk, S, np.ones(9))
    d32 = np.asarray(mahalanobis_rows(*(jnp.asarray(a, jnp.float32) for a in args)))
    with jax.enable_x64(True):
        d64 = np.asarray(mahalanobis_rows(*map(jnp.asarray, args)))
    far = np.abs(d64 - gate) > 1e-3 * gate
    np.testing.assert_array_equal((d32 < gate)[far], (d64 < gate)[far])
    np.testing.assert_allclose(d32, d64, rtol=1e-3, atol=1e-3)


def test_centre_distance_is_velocity_compensated():
    det = np.zeros((2, 9), np.float32)
    det[0, :2], det[0, 7:9] = (3.0, 4.0), (1.0, 1.0)  # moved back one frame: (2, 3)
    det[1, :2] = (0.0, 0.0)
    prev = np.array([[2.0, 3.0], [5.0, 3.0]], np.float32)
    got = np.asarray(distances.centre_matrix(jnp.asarray(det), jnp.asarray(prev), jnp.ones(9)))
    np.testing.assert_allclose(got, [[0.0, 3.0], [math.hypot(2, 3), math.hypot(5, 3)]], atol=1e-6)
    # without detector velocity (masked rows) the raw centre is compared
    got = np.asarray(
        distances.centre_matrix(jnp.asarray(det), jnp.asarray(prev), jnp.asarray([1.0] * 7 + [0, 0]))
    )
    assert got[0, 0] == pytest.approx(math.hypot(1, 1))


def test_admissible_masks_class_validity_and_gate():
    cost = jnp.array([[1.0, 20.0, 1.0], [5.0, 1.0, 1.0]])
    det_label, trk_label = jnp.array([0, 1]), jnp.array([0, 1, 1])
    adm = distances.admissible_pairs(
        cost, jnp.float32(11.0), det_label, jnp.array([True, True]), trk_label, jnp.array([True, True, False])
    )
    np.testing.assert_array_equal(np.asarray(adm), [[True, False, False], [False, True, False]])
    masked = np.asarray(distances.mask_costs(cost, adm))
    assert masked[0, 0] == 1.0 and (masked[~np.asarray(adm)] == distances.INF_COST).all()
    # per-class centre gates
    gate = distances.gate_for("centre", jnp.float32(11.0), jnp.array([0.5, 2.0]), trk_label)
    np.testing.assert_array_equal(np.asarray(gate), [0.5, 2.0, 2.0])
    nan = distances.admissible_pairs(
        jnp.array([[jnp.nan]]),
        jnp.float32(11.0),
        det_label[:1],
        jnp.array([True]),
        trk_label[:1],
        jnp.array([True]),
    )
    assert not bool(nan[0, 0])


def test_unknown_distance_is_a_clear_error():
    z = jnp.zeros((1, 9))  # one detection, one track slot (table layout: track axis last)
    with pytest.raises(ValueError, match="distance"):
        distances.raw_cost_matrix("euclid", z, z.T, jnp.eye(9)[..., None], z[:, :2].T, jnp.ones(9))


@pytest.mark.skipif(importlib.util.find_spec("mmot_jax.geometry") is None, reason="geometry.py not there yet")
def test_iou_costs_hand_cases():
    box = np.array([[0, 0, 0, 0.3, 4, 2, 1.5], [10, 0, 0, 0, 4, 2, 1.5]], np.float32)
    a = np.array([[0, 0, 0, 0, 4, 2, 1.5]], np.float32)
    b = np.array([[2, 0, 0, 0, 4, 2, 1.5]], np.float32)  # half overlap: IoU = 1/3
    for name in ("iou", "giou"):
        obs = jnp.asarray(np.c_[box, np.zeros((2, 2))])
        c = np.asarray(distances.raw_cost_matrix(name, obs, obs.T, None, None, jnp.ones(9)))
        assert c[0, 0] == pytest.approx(-1.0, abs=1e-5) and c[1, 1] == pytest.approx(-1.0, abs=1e-5)
        half = float(distances.iou_cost_matrix(jnp.asarray(a), jnp.asarray(b), name == "giou")[0, 0])
        assert half == pytest.approx(-1.0 / 3.0, abs=1e-5)
    far = float(distances.iou_cost_matrix(jnp.asarray(box[:1]), jnp.asarray(box[1:]), False)[0, 0])
    assert far == pytest.approx(0.0, abs=1e-6)


def test_dist3d_is_the_centre_distance_of_scipy():
    rng = np.random.default_rng(5)
    det = rng.normal(0, 10, (7, 9))
    o_hat = rng.normal(0, 10, (9, 4))
    got = distances.raw_cost_matrix("dist3d", jnp.asarray(det), jnp.asarray(o_hat), None, None, jnp.ones(9))
    np.testing.assert_allclose(np.asarray(got), cdist(det[:, :3], o_hat[:3].T), rtol=1e-5)
    gate = distances.gate_for("dist3d", jnp.float32(6.0), jnp.array([0.5, 2.0]), jnp.zeros(4, jnp.int32))
    assert float(gate) == 6.0
