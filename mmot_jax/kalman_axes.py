"""The tracker's Kalman filter factored by axis, for covariances with the per-axis block pattern.

Every covariance the project builds — the PT-2020 presets, the PT estimate, the maximum-likelihood
fit, a covariance file — is diagonal. The constant-velocity transition couples each of x, y, z, yaw
only with its own rate (dx, dy, dz, dyaw) and H observes x..h, dx, dy, so from a P0, Q and R that are
zero outside the AXIS BLOCKS

    state: {x, dx}, {y, dy}, {z, dz}, {yaw, dyaw}, {l}, {w}, {h}      observation: {x, dx}, {y, dy},
    {z}, {yaw}, {l}, {w}, {h}

the predicted and updated covariances, S = H P H^T + R, its Cholesky factor and L^-1 stay zero outside
them: the entries off the blocks are sums of products that each hold an exact zero. The filter then
needs 15 of the 121 covariance entries and 11 of the 81 entries of S and of L^-1:

- state covariance, ``cov`` [15, M]: rows 0..10 the diagonal in state order, rows 11..14 the
  cross terms P[i, i + 7] of x, y, z, yaw with their rates (:data:`STATE_CROSS`);
- S and L^-1, [11, M]: rows 0..8 the diagonal in observation order, rows 9, 10 the entries
  (7, 0) and (8, 1) (dx with x, dy with y; :data:`OBS_CROSS`).

Each function here is the full-matrix one of :mod:`mmot_jax.kalman` (and
:func:`mmot_jax.distances.mahalanobis_matrix_table`) with the exact-zero terms left out and the others
added in the textbook order. The results equal the full form's up to float rounding: XLA reorders some
of the full form's sums, so the two differ in the last bits (boxes by <= 3e-5 m in float32 on the
nuScenes-sized benchmark, ids and matches equal); both are checked against the float64 oracle
(tests/test_tracker.py, tests/test_kalman_axes.py). Whitening a pair's residual takes 11 products instead of
45, and the per-track stages do a tenth of the full form's work. :func:`axis_structured` tells
on the host whether a set of P0 / Q / R qualifies; ``TrackerConfig.covariance = "axes"`` selects this
form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax.geometry import wrap_angle
from mmot_jax.kalman import POS_DIMS, VEL, YAW, align_yaw
from mmot_jax.types import OBS_DIM, STATE_DIM

MOVING = POS_DIMS + 1  # x, y, z, yaw: the state entries with a rate
STATE_CROSS = tuple((i, VEL + i) for i in range(MOVING))  # rows 11..14 of the compact state covariance
OBS_CROSS = ((VEL, 0), (VEL + 1, 1))  # rows 9, 10 of compact S and L^-1: (dx, x), (dy, y)
STATE_ROWS = STATE_DIM + len(STATE_CROSS)  # 15
OBS_ROWS = OBS_DIM + len(OBS_CROSS)  # 11


def _pattern(dim: int, cross) -> np.ndarray:
    """[dim, dim] bool: the entries the axis blocks allow (diagonal and the symmetric cross pairs)."""
    allowed = np.eye(dim, dtype=bool)
    for i, j in cross:
        allowed[i, j] = allowed[j, i] = True
    return allowed


STATE_PATTERN = _pattern(STATE_DIM, STATE_CROSS)
OBS_PATTERN = _pattern(OBS_DIM, OBS_CROSS)


def axis_structured(P0, Q, R) -> bool:
    """Host check: are the per-class P0, Q [C, 11, 11] and R [C, 9, 9] symmetric and zero off the axis
    blocks (so that the factored filter is exact)? Non-finite or traced inputs answer False."""
    try:
        p0, q, r = (np.asarray(x, np.float64) for x in (P0, Q, R))
    except (TypeError, jax.errors.TracerArrayConversionError):
        return False
    ok = True
    for x, allowed in ((p0, STATE_PATTERN), (q, STATE_PATTERN), (r, OBS_PATTERN)):
        ok &= bool(np.isfinite(x).all() and (x[..., ~allowed] == 0).all())
        ok &= bool((x == np.swapaxes(x, -1, -2)).all())
    return ok


def _compact(table: jax.Array, cross) -> jax.Array:
    """[..., d, d] -> the diagonal then the ``cross`` entries [..., d + len(cross)]."""
    entries = jnp.stack([table[..., i, j] for i, j in cross], axis=-1)
    return jnp.concatenate([jnp.diagonal(table, axis1=-2, axis2=-1), entries], axis=-1)


def compact_state(table: jax.Array) -> jax.Array:
    """Per-class state covariances [C, 11, 11] -> their axis-block entries [C, 15]."""
    return _compact(table, STATE_CROSS)


def compact_obs(table: jax.Array) -> jax.Array:
    """Per-class observation covariances [C, 9, 9] -> their axis-block entries [C, 11]."""
    return _compact(table, OBS_CROSS)


def per_track(table: jax.Array, label: jax.Array) -> jax.Array:
    """Compact per-class entries [C, K] gathered by label [M] -> table layout [K, M]."""
    return table.T[:, jnp.clip(label, 0, table.shape[0] - 1)]


def _expand(compact: jax.Array, dim: int, cross) -> jax.Array:
    """[dim + len(cross), M] -> [dim, dim, M] with zeros off the blocks."""
    full = jnp.zeros((dim, dim) + compact.shape[1:], compact.dtype)
    full = full.at[jnp.arange(dim), jnp.arange(dim)].set(compact[:dim])
    for k, (i, j) in enumerate(cross):
        full = full.at[i, j].set(compact[dim + k]).at[j, i].set(compact[dim + k])
    return full


def full_state_cov(cov: jax.Array) -> jax.Array:
    """Compact state covariances [15, M] -> [11, 11, M] (for hooks and checks)."""
    return _expand(cov, STATE_DIM, STATE_CROSS)


def full_obs_cov(s: jax.Array) -> jax.Array:
    """Compact S [11, M] -> [9, 9, M]."""
    return _expand(s, OBS_DIM, OBS_CROSS)


def predict(mean: jax.Array, cov: jax.Array, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Constant-velocity predict, the factored :func:`mmot_jax.kalman.predict_table`.

    Args:
      mean: [11, M] state means.
      cov: [15, M] compact state covariances.
      q: [15, M] compact process noise of each track.
    Returns:
      (mean [11, M], cov [15, M]); the heading wrapped.
    """
    rates = slice(VEL, VEL + MOVING)
    mean = mean.at[:MOVING].add(mean[rates])
    mean = mean.at[YAW].set(wrap_angle(mean[YAW]))
    pp, vv, c = cov[:MOVING], cov[rates], cov[STATE_DIM:]
    # A P A^T with A = [[1, 1], [0, 1]] per axis: rows first, then columns, then Q
    diag = jnp.concatenate([(pp + c) + (c + vv), cov[MOVING:VEL], vv]) + q[:STATE_DIM]
    return mean, jnp.concatenate([diag, (c + vv) + q[STATE_DIM:]])


def innovation(mean: jax.Array, cov: jax.Array, r: jax.Array, obs_mask: jax.Array
               ) -> tuple[jax.Array, jax.Array]:
    """o_hat = H s and the compact S = H P H^T + R, masked rows identity-padded
    (the factored :func:`mmot_jax.kalman.innovation_table`).

    Args:
      mean: [11, M]; cov: [15, M]; r: [11, M] compact observation noise; obs_mask: [9].
    Returns:
      (o_hat [9, M], S [11, M]).
    """
    m = obs_mask.astype(cov.dtype)
    diag = (cov[:OBS_DIM] + r[:OBS_DIM]) * (m * m)[:, None] + (1.0 - m)[:, None]
    # (dx, x) is the state's (x, dx) cross term, (dy, y) that of y
    both = jnp.stack([m[0] * m[VEL], m[1] * m[VEL + 1]])  # each cross pair is observed iff both rows are
    cross = (cov[STATE_DIM : STATE_DIM + 2] + r[OBS_DIM:]) * both[:, None]
    return mean[:OBS_DIM], jnp.concatenate([diag, cross])


def inverse_cholesky(s: jax.Array) -> jax.Array:
    """Compact L^-1 [11, M] of the compact S [11, M] (the factored
    :func:`mmot_jax.kalman.inverse_cholesky_table`: Cholesky, then forward substitution)."""
    d = jnp.sqrt(s[:OBS_DIM])  # L[i, i] for the rows without an earlier partner
    l70 = s[OBS_DIM] / d[0]
    l81 = s[OBS_DIM + 1] / d[1]
    l77 = jnp.sqrt(s[VEL] - l70 * l70)
    l88 = jnp.sqrt(s[VEL + 1] - l81 * l81)
    diag = jnp.concatenate([d[:VEL], l77[None], l88[None]])
    inv = 1.0 / diag
    cross = jnp.stack([-(l70 * inv[0]) * inv[VEL], -(l81 * inv[1]) * inv[VEL + 1]])
    return jnp.concatenate([inv, cross])


def obs_rows(obs_mask: jax.Array) -> jax.Array:
    """The observation mask [9] per compact L^-1 row [11]: a cross term (i, j) multiplies residual j."""
    return jnp.concatenate([obs_mask, jnp.stack([obs_mask[j] for _, j in OBS_CROSS])])


def whitened(resid: list[jax.Array], linv: jax.Array) -> list[jax.Array]:
    """z = L^-1 y for residual rows y_0..y_8 (each [...]) and a compact L^-1 [11, ...] broadcast
    against them: 9 rows [...]."""
    z = [linv[i] * resid[i] for i in range(OBS_DIM)]
    for k, (i, j) in enumerate(OBS_CROSS):
        z[i] = linv[OBS_DIM + k] * resid[j] + z[i]
    return z


def update(mean: jax.Array, cov: jax.Array, obs: jax.Array, linv: jax.Array, obs_mask: jax.Array
           ) -> tuple[jax.Array, jax.Array]:
    """Kalman update after PT's heading alignment, the factored :func:`mmot_jax.kalman.update_table`.

    Args:
      mean: [11, M] predicted means.
      cov: [15, M] compact predicted covariances.
      obs: [9, M] the observation of each track (its matched detection; anything for the others).
      linv: [11, M] compact L^-1 (:func:`inverse_cholesky` of :func:`innovation`).
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      (mean [11, M], cov [15, M]) posterior for every column, heading in [-pi, pi).
    """
    m = obs_mask.astype(cov.dtype)
    det_yaw = wrap_angle(obs[YAW])
    obs = obs.at[YAW].set(det_yaw)
    mean = mean.at[YAW].set(align_yaw(mean[YAW], det_yaw))
    resid = m[:, None] * (obs - mean[:OBS_DIM])
    z = whitened(list(resid), linv)
    # H P restricted to the blocks: observation row b sees state b and b's partner
    hp_diag = cov[:OBS_DIM] * m[:, None]  # (b, b)
    cross = cov[STATE_DIM:]  # (i, i + 7) for i < 4
    hp_fwd = cross * m[:MOVING, None]  # (b, b + 7), b < 4
    hp_back = cross[:2] * m[VEL : VEL + 2, None]  # (b, b - 7), b = 7, 8
    # U = L^-1 H P: row a has the entries (a, a) and (a, a + 7) for a < 4, (a, a) for l, w, h, and
    # (a, a - 7), (a, a) for a = 7, 8 (plus the L^-1 cross term's row of the partner)
    u_aa = linv[:OBS_DIM] * hp_diag
    u_fwd = linv[:MOVING] * hp_fwd  # (a, a + 7)
    # (7 + k, k) and (7 + k, 7 + k) for k = 0, 1
    u_vel_pos = [linv[OBS_DIM + k] * hp_diag[k] + linv[VEL + k] * hp_back[k] for k in range(2)]
    u_vel_vel = [linv[OBS_DIM + k] * hp_fwd[k] + u_aa[VEL + k] for k in range(2)]
    d_mean = [u_aa[i] * z[i] for i in range(STATE_DIM - MOVING)]  # x .. h (x, y corrected below)
    d_cov = [u_aa[i] * u_aa[i] for i in range(STATE_DIM - MOVING)]
    d_rate = [u_fwd[i] * z[i] for i in range(MOVING)]  # dx .. dyaw
    d_rate_cov = [u_fwd[i] * u_fwd[i] for i in range(MOVING)]
    d_cross = [u_aa[i] * u_fwd[i] for i in range(MOVING)]
    for k in range(2):  # x, y: their rates are observed too (rows 7, 8 of U)
        d_mean[k] = d_mean[k] + u_vel_pos[k] * z[VEL + k]
        d_cov[k] = d_cov[k] + u_vel_pos[k] * u_vel_pos[k]
        d_rate[k] = d_rate[k] + u_vel_vel[k] * z[VEL + k]
        d_rate_cov[k] = d_rate_cov[k] + u_vel_vel[k] * u_vel_vel[k]
        d_cross[k] = d_cross[k] + u_vel_pos[k] * u_vel_vel[k]
    mean = mean + jnp.stack(d_mean + d_rate)
    mean = mean.at[YAW].set(wrap_angle(mean[YAW]))
    cov = cov - jnp.stack(d_cov + d_rate_cov + d_cross)
    return mean, cov
