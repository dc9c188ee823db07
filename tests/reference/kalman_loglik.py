"""Independent NumPy reference of the marginal log-likelihood of one detection sequence under the
PT-2020 tracker's 11-D filter (float64, dense matrices, no code shared with mmot_jax).

The track is born from the first detection (box, observed velocity rows, zero otherwise; covariance
P0); every later frame is a constant-velocity predict with Q and, where a detection is present, the
PT heading correction, the innovation log N(z - H x; 0, S) over the observed rows and a Kalman update.
Switched-off observation rows are left out (the genuine 7-D filter on KITTI).
"""

from __future__ import annotations

import math

import numpy as np

from tests.reference.numpy_tracker import observation, transition, wrap


def sequence_loglik(
    obs: np.ndarray, present: np.ndarray, P0: np.ndarray, Q: np.ndarray, R: np.ndarray, rows: list[int]
) -> float:
    """log p(o_2..o_n | o_1) of one sequence (:func:`sequence_terms`)."""
    return sequence_terms(obs, present, P0, Q, R, rows)[0]


def sequence_terms(
    obs: np.ndarray, present: np.ndarray, P0: np.ndarray, Q: np.ndarray, R: np.ndarray, rows: list[int]
) -> tuple[float, list[float]]:
    """log p(o_2..o_n | o_1) of one sequence and the Mahalanobis distance of each later detection.

    Args:
      obs: [n, 9] detections (box, velocity per frame); present: [n] bool, present[0] True.
      P0, Q: [11, 11]; R: [9, 9] (rows/columns ``rows`` used).
      rows: observed observation rows (0..8).
    Returns:
      (the log-likelihood, [one distance per present frame after the first]).
    """
    A, H = transition(), observation(rows)
    Rr = R[np.ix_(rows, rows)]
    x = np.zeros(11)
    x[:7] = obs[0, :7]
    x[3] = wrap(x[3])
    for r in (7, 8):
        if r in rows:
            x[r] = obs[0, r]
    P = np.array(P0, float)
    total, dists = 0.0, []
    for t in range(1, len(obs)):
        x = A @ x
        x[3] = wrap(x[3])
        P = A @ P @ A.T + Q
        if not present[t]:
            continue
        z = np.array([obs[t, r] for r in rows], float)
        theta = wrap(obs[t, 3])
        z[rows.index(3)] = theta
        if math.pi / 2 < abs(theta - x[3]) < 3 * math.pi / 2:
            x[3] = wrap(x[3] + math.pi)
        if abs(theta - x[3]) >= 3 * math.pi / 2:
            x[3] += 2 * math.pi if theta > 0 else -2 * math.pi
        S = H @ P @ H.T + Rr
        y = z - H @ x
        sign, logdet = np.linalg.slogdet(S)
        assert sign > 0
        quad = y @ np.linalg.solve(S, y)
        dists.append(math.sqrt(quad))
        total += -0.5 * (quad + logdet + len(rows) * math.log(2 * math.pi))
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ y
        x[3] = wrap(x[3])
        ikh = np.eye(11) - K @ H
        P = ikh @ P @ ikh.T + K @ Rr @ K.T
    return total, dists
