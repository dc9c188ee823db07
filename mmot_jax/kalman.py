"""Linear Kalman filter of the PT-2020 tracker: constant-velocity predict, masked innovation, Joseph update.

State s = (x, y, z, yaw, l, w, h, dx, dy, dz, dyaw) [11]; observation o = (x, y, z, yaw, l, w, h, dx, dy)
[9]. Datasets without detector velocity switch observation rows off with ``obs_mask`` [9] (1 observed,
0 off). A switched-off row behaves exactly like an absent one: its residual is zero, its rows/columns of
the innovation covariance S are replaced by the identity and its column of the gain is zero, so a 9-D
filter with rows 7, 8 masked is the 7-D filter of the KITTI setting. One code path for both.

All functions are written for ONE track (mean [11], cov [11, 11]); ``jax.vmap`` them over tracks.
All linear algebra goes through one symmetrised Cholesky factor and its inverse L^-1
(:func:`inverse_cholesky_factor`), written as plain jnp code: jaxlib 0.10.2's LAPACK kernels deadlock inside
vmapped/scanned jit on CPU (docs/DESIGN.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mmot_jax.geometry import wrap_angle
from mmot_jax.types import OBS_DIM, STATE_DIM

YAW = 3  # index of the heading in both the state and the observation vector
POS_DIMS = 3  # x, y, z: the dimensions with a linear velocity in the state (dx, dy, dz)
VEL = 7  # index of dx in the state; dx, dy, dz, dyaw follow
OBS_STATE_INDEX = (0, 1, 2, 3, 4, 5, 6, 7, 8)  # state index observed by each observation row (H)
PI = jnp.pi


def transition_matrix(dtype=jnp.float32) -> jax.Array:
    """Constant-velocity transition A [11, 11]: x += dx, y += dy, z += dz, yaw += dyaw (per frame)."""
    a = jnp.eye(STATE_DIM, dtype=dtype)
    a = a.at[jnp.arange(POS_DIMS), VEL + jnp.arange(POS_DIMS)].set(1.0)
    return a.at[YAW, VEL + POS_DIMS].set(1.0)


def observation_matrix(dtype=jnp.float32) -> jax.Array:
    """Observation matrix H [9, 11] selecting state indices 0..6 (the box) and 7, 8 (dx, dy)."""
    return jnp.zeros((OBS_DIM, STATE_DIM), dtype).at[jnp.arange(OBS_DIM), jnp.array(OBS_STATE_INDEX)].set(1.0)


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Small-matrix product as broadcast multiply + sum: [..., i, k] x [..., k, j] -> [..., i, j].

    Why: vmapped over thousands of tracks, XLA on CPU lowers ``@`` of 11x11 matrices to one tiny GEMM
    per matrix, several times slower than this fused elementwise form. Also accepts a vector b [..., k].
    """
    if b.ndim == a.ndim - 1:
        return jnp.sum(a * b[..., None, :], axis=-1)
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def symmetrise(a: jax.Array) -> jax.Array:
    """(A + A^T) / 2 over the last two axes: [..., d, d] -> [..., d, d]."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _cholesky_columns(sym: jax.Array) -> list[jax.Array]:
    """Lower Cholesky factor of table-layout matrices, column by column: [d, d, ...] -> d columns.

    Column j is ``L[j:, j]`` [d - j, ...], computed as one vector over its rows from the earlier
    columns (Cholesky-Crout), so every entry is a contiguous batch row and XLA vectorises over the
    batch (the 9 / 11 matrix dims never sit in the SIMD lanes). An optimisation barrier closes each
    column: left to fuse, XLA inlined every entry into each entry that reads it, one huge expression
    per output that took seconds to compile; closed, a column is one small loop over the batch, and
    each entry is the same scalar formula (same operand order) as the textbook recurrence.
    """
    d = sym.shape[0]
    cols: list[jax.Array] = []
    for j in range(d):
        t = sym[j:, j]
        if j:
            acc = cols[0][j:] * cols[0][j]
            for k in range(1, j):
                acc = acc + cols[k][j - k :] * cols[k][j - k]
            t = t - acc
        diag = jnp.sqrt(t[0])
        # one division per row: XLA rewrites a division by a broadcast into a product with the
        # reciprocal, which rounds differently
        col = jnp.stack([diag] + [t[r] / diag for r in range(1, d - j)])
        cols.append(jax.lax.optimization_barrier(col))
    return cols


def _inverse_lower_rows(cols: list[jax.Array]) -> list[jax.Array]:
    """L^-1 row by row from the columns of L (:func:`_cholesky_columns`): row i is ``L^-1[i, :i + 1]``.

    Forward substitution on the identity, one vector over the row per step:
    L^-1[i, j] = -(sum_{k=j}^{i-1} L[i, k] L^-1[k, j]) / L[i, i]. Earlier rows are zero-padded to
    length i, so the terms k < j add exact zeros ahead of the textbook sum and every entry is the
    same scalar formula as the unvectorised recurrence.
    """
    d = len(cols)
    rows: list[jax.Array] = []
    for i in range(d):
        rdiag = 1.0 / cols[i][0]
        if i == 0:
            rows.append(jax.lax.optimization_barrier(rdiag[None]))
            continue
        acc = None
        for k in range(i):
            prev = rows[k]
            if k + 1 < i:
                prev = jnp.concatenate([prev, jnp.zeros((i - k - 1,) + prev.shape[1:], prev.dtype)])
            term = cols[k][i - k] * prev
            acc = term if acc is None else acc + term
        rows.append(jax.lax.optimization_barrier(jnp.concatenate([-acc * rdiag, rdiag[None]])))
    return rows


def _lower_from_columns(cols: list[jax.Array]) -> jax.Array:
    """Columns ``L[j:, j]`` -> the lower-triangular table [d, d, ...] (zeros above the diagonal)."""
    d = len(cols)
    pad = lambda c: jnp.concatenate([jnp.zeros((d - c.shape[0],) + c.shape[1:], c.dtype), c])
    return jnp.stack([pad(c) for c in cols], axis=1)


def _lower_from_rows(rows: list[jax.Array]) -> jax.Array:
    """Rows ``A[i, :i + 1]`` -> the lower-triangular table [d, d, ...] (zeros above the diagonal)."""
    d = len(rows)
    pad = lambda r: jnp.concatenate([r, jnp.zeros((d - r.shape[0],) + r.shape[1:], r.dtype)])
    return jnp.stack([pad(r) for r in rows])


def cholesky(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of small symmetric positive-definite matrices, unrolled in plain jnp ops.

    Why not ``jnp.linalg.cholesky`` / ``solve_triangular``: on CPU they are LAPACK custom calls that
    split their batch over XLA's own thread pool and wait for it; two of them running at once on a
    2-thread pool deadlock (jaxlib 0.10.2, seen in the batched tracker). The column form used here
    (:func:`_cholesky_columns`) runs as d small loops over the batch, much faster than per-matrix calls.

    Args:
      a: [..., d, d] symmetric positive-definite (only the lower triangle is read).
    Returns:
      [..., d, d] lower-triangular L with L L^T = a.
    """
    table = jnp.moveaxis(a, (-2, -1), (0, 1))
    return jnp.moveaxis(_lower_from_columns(_cholesky_columns(table)), (0, 1), (-2, -1))


def inverse_cholesky_factor(a: jax.Array) -> jax.Array:
    """L^-1 for A = L L^T, A symmetric positive-definite (symmetrised first).

    Args:
      a: [..., d, d] symmetric positive-definite matrices.
    Returns:
      [..., d, d] lower-triangular L^-1 (so A^-1 = L^-T L^-1).
    """
    table = jnp.moveaxis(a, (-2, -1), (0, 1))
    return jnp.moveaxis(inverse_cholesky_table(table), (0, 1), (-2, -1))


def mask_observation_cov(s: jax.Array, obs_mask: jax.Array) -> jax.Array:
    """Replace switched-off rows/columns of an observation-space covariance by the identity.

    Args:
      s: [..., 9, 9] covariance in observation space.
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      [..., 9, 9] (m m^T) * s + diag(1 - m): block-diagonal between observed and switched-off rows.
    """
    m = obs_mask.astype(s.dtype)
    return s * (m[:, None] * m[None, :]) + jnp.diag(1.0 - m)


def predict(mean: jax.Array, cov: jax.Array, A: jax.Array, Q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Kalman predict s' = A s, P' = A P A^T + Q; the heading is wrapped to [-pi, pi).

    Args:
      mean: [11] state mean.
      cov: [11, 11] state covariance.
      A: [11, 11] transition matrix.
      Q: [11, 11] process noise.
    Returns:
      (mean [11], cov [11, 11]) predicted.
    """
    mean = matmul(A, mean)
    mean = mean.at[YAW].set(wrap_angle(mean[YAW]))
    return mean, symmetrise(matmul(matmul(A, cov), A.T) + Q)


def innovation(
    mean: jax.Array, cov: jax.Array, H: jax.Array, R: jax.Array, obs_mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Predicted observation and innovation covariance S = H P H^T + R, masked rows identity-padded.

    Args:
      mean: [11] state mean.
      cov: [11, 11] state covariance.
      H: [9, 11] observation matrix.
      R: [9, 9] observation noise.
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      (o_hat [9], S [9, 9]); S is symmetric positive-definite and block-diagonal between observed and
      switched-off rows (identity on the latter).
    """
    s = matmul(matmul(H, cov), H.T) + R
    return matmul(H, mean), mask_observation_cov(symmetrise(s), obs_mask)


def align_yaw(trk_yaw: jax.Array, det_yaw: jax.Array) -> jax.Array:
    """PT-2020 orientation correction of the track heading before an update.

    Both angles are wrapped; if they differ by more than pi/2 (and less than 3pi/2) the track heading
    is flipped by pi (the detector confused front and back), then the +-2pi seam is fixed so the plain
    residual det - trk is the short way round.

    Args:
      trk_yaw: [...] predicted track heading.
      det_yaw: [...] detection heading.
    Returns:
      [...] the corrected track heading (not wrapped: it may leave [-pi, pi) to straddle the seam).
    """
    trk = wrap_angle(trk_yaw)
    det = wrap_angle(det_yaw)
    diff = jnp.abs(det - trk)
    flip = (diff > 0.5 * PI) & (diff < 1.5 * PI)
    trk = jnp.where(flip, wrap_angle(trk + PI), trk)
    seam = jnp.abs(det - trk) >= 1.5 * PI
    return jnp.where(seam, jnp.where(det > 0, trk + 2.0 * PI, trk - 2.0 * PI), trk)


def update(
    mean: jax.Array,
    cov: jax.Array,
    obs: jax.Array,
    H: jax.Array,
    R: jax.Array,
    obs_mask: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Kalman update in Joseph form with switched-off observation rows; heading wrapped afterwards.

    The residual is the plain difference obs - H mean (the PT code applies no angle reduction here:
    call :func:`align_yaw` on the track heading first, as :func:`update_with_yaw_alignment` does).
    Joseph form (I - K H) P (I - K H)^T + K R K^T keeps the covariance symmetric PSD in float32.

    Args:
      mean: [11] state mean.
      cov: [11, 11] state covariance.
      obs: [9] observation.
      H: [9, 11] observation matrix.
      R: [9, 9] observation noise.
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      (mean [11], cov [11, 11]) posterior.
    """
    m = obs_mask.astype(mean.dtype)
    h = H * m[:, None]  # switched-off rows observe nothing
    r = mask_observation_cov(R, obs_mask)
    hp = matmul(h, cov)  # [9, 11]
    hpht = matmul(hp, h.T)  # [9, 9]
    linv = inverse_cholesky_factor(hpht + r)  # S = L L^T, S block-diagonal (masked rows identity)
    # K = P H^T S^-1 = (L^-1 H P)^T L^-1: [11, 9], zero masked columns (S, P symmetric).
    gain = matmul(jnp.swapaxes(matmul(linv, hp), -1, -2), linv)
    resid = m * (obs - matmul(h, mean))
    mean = mean + matmul(gain, resid)
    mean = mean.at[YAW].set(wrap_angle(mean[YAW]))
    # Joseph form (I - KH) P (I - KH)^T + K R K^T, expanded as P1 = P - K (H P), P1 - (P1 H^T) K^T:
    # the same products with the inner dimension 9 instead of 11 (H P = hp, P1 H^T = P1[:, :9] m).
    p1 = cov - matmul(gain, hp)
    r_obs = r * (m[:, None] * m[None, :])
    cov = p1 - matmul(matmul(p1, h.T), gain.T) + matmul(matmul(gain, r_obs), gain.T)
    return mean, symmetrise(cov)


def update_with_yaw_alignment(
    mean: jax.Array,
    cov: jax.Array,
    obs: jax.Array,
    H: jax.Array,
    R: jax.Array,
    obs_mask: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """PT-2020 update: wrap the detection heading, :func:`align_yaw` the track heading, then :func:`update`.

    Args:
      mean: [11] predicted state mean.
      cov: [11, 11] predicted state covariance.
      obs: [9] observation (detection box and velocity).
      H: [9, 11] observation matrix.
      R: [9, 9] observation noise.
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      (mean [11], cov [11, 11]) posterior, heading in [-pi, pi).
    """
    det_yaw = wrap_angle(obs[YAW])
    obs = obs.at[YAW].set(det_yaw)
    mean = mean.at[YAW].set(align_yaw(mean[YAW], det_yaw))
    return update(mean, cov, obs, H, R, obs_mask)


# ---------------------------------------------------------------------------------------------
# Track-table forms (structure of arrays): the tracker's working layout.
#
# The tracker keeps its M tracks as mean [11, M] and cov [11, 11, M], the track axis LAST: every
# matrix entry is then one contiguous [M] row, and XLA's CPU loops vectorise over the tracks (and the
# scenes, under vmap) instead of over the 9- or 11-wide matrix dimensions. Measured on the 2-core dev
# machine (16 scenes x 128 detections x 256 tracks): the Mahalanobis matrix took 14.8 ms per batch
# with [M, 9, 9] factors and 3.2 ms with [9, 9, M] ones. H selects state rows 0..8 and A adds the
# velocities to x, y, z, yaw, so H P, P H^T and A P A^T are slices and adds, never products.


def per_track(table: jax.Array, label: jax.Array) -> jax.Array:
    """Per-class matrices in table layout: table [C, d, d] gathered by label [M] -> [d, d, M]."""
    num_classes = table.shape[0]
    return jnp.moveaxis(table, 0, -1)[..., jnp.clip(label, 0, num_classes - 1)]


def symmetrise_table(a: jax.Array) -> jax.Array:
    """(A + A^T) / 2 of table-layout matrices: [d, d, M] -> [d, d, M]."""
    return 0.5 * (a + jnp.swapaxes(a, 0, 1))


def predict_table(mean: jax.Array, cov: jax.Array, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`predict` of every track of a table: s' = A s, P' = A P A^T + Q, heading wrapped.

    A = I + E with E copying (dx, dy, dz, dyaw) onto (x, y, z, yaw), so A P = P with rows 7..10 added
    to rows 0..3, and (A P) A^T the same on columns.

    Args:
      mean: [11, M] state means.
      cov: [11, 11, M] state covariances.
      q: [11, 11, M] process noise of each track (:func:`per_track`).
    Returns:
      (mean [11, M], cov [11, 11, M]) predicted (every column; callers mask the empty slots).
    """
    moved = slice(0, POS_DIMS + 1)  # x, y, z, yaw
    rates = slice(VEL, VEL + POS_DIMS + 1)  # dx, dy, dz, dyaw
    mean = mean.at[moved].add(mean[rates])
    mean = mean.at[YAW].set(wrap_angle(mean[YAW]))
    ap = cov.at[moved].add(cov[rates])
    apat = ap.at[:, moved].add(ap[:, rates])
    return mean, symmetrise_table(apat + q)


def innovation_table(
    mean: jax.Array, cov: jax.Array, r: jax.Array, obs_mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """:func:`innovation` of every track: o_hat = H s and S = H P H^T + R, masked rows identity-padded.

    Args:
      mean: [11, M] state means.
      cov: [11, 11, M] state covariances.
      r: [9, 9, M] observation noise of each track (:func:`per_track`).
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      (o_hat [9, M], S [9, 9, M]).
    """
    m = obs_mask.astype(cov.dtype)
    s = symmetrise_table(cov[:OBS_DIM, :OBS_DIM] + r)
    s = s * (m[:, None] * m[None, :])[..., None] + jnp.diag(1.0 - m)[..., None]
    return mean[:OBS_DIM], s


def inverse_cholesky_table(s: jax.Array) -> jax.Array:
    """L^-1 with S = L L^T for table-layout matrices (symmetrised first): [d, d, ...] -> [d, d, ...] lower.

    Column-wise Cholesky then row-wise forward substitution (:func:`_cholesky_columns`,
    :func:`_inverse_lower_rows`), each entry a contiguous batch row.
    """
    return _lower_from_rows(_inverse_lower_rows(_cholesky_columns(symmetrise_table(s))))


def update_table(
    mean: jax.Array, cov: jax.Array, obs: jax.Array, linv: jax.Array, obs_mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """:func:`update_with_yaw_alignment` of every track of a table, reusing the innovation factor.

    With U = L^-1 H P (9 x 11) and z = L^-1 (o - H s): K = U^T L^-1, the mean becomes s + U^T z and the
    covariance P - K S K^T = P - U^T U. For the optimal gain this equals the Joseph form of
    :func:`update`; written as a sum of outer products it is symmetric by construction, and L^-1 is the
    factor the distance stage already computed from the same predicted covariance (S does not depend
    on the mean, so the heading alignment does not change it). PSD in float32 is checked by the
    property tests (tests/test_properties.py) and by the soak runs.

    Args:
      mean: [11, M] predicted means.
      cov: [11, 11, M] predicted covariances.
      obs: [9, M] the observation of each track (its matched detection; anything for the others).
      linv: [9, 9, M] L^-1 of each track's innovation covariance (:func:`inverse_cholesky_table` of
        :func:`innovation_table`).
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      (mean [11, M], cov [11, 11, M]) posterior for every column, heading in [-pi, pi).
    """
    m = obs_mask.astype(cov.dtype)
    det_yaw = wrap_angle(obs[YAW])
    obs = obs.at[YAW].set(det_yaw)
    mean = mean.at[YAW].set(align_yaw(mean[YAW], det_yaw))
    hp = cov[:OBS_DIM] * m[:, None, None]  # [9, 11, M]: switched-off rows observe nothing
    resid = m[:, None] * (obs - mean[:OBS_DIM])  # [9, M]
    # L^-1 is lower triangular: row a of U and z sums b <= a only.
    u = jnp.stack([sum(linv[a, b] * hp[b] for b in range(a + 1)) for a in range(OBS_DIM)])  # [9, 11, M]
    z = jnp.stack([sum(linv[a, b] * resid[b] for b in range(a + 1)) for a in range(OBS_DIM)])  # [9, M]
    # Materialise U and z: fused into the [11, 11, M] outer-product loop, XLA recomputed every U entry
    # once per output entry (the profile's largest fusion: 55 % of the tracker step).
    u, z = jax.lax.optimization_barrier((u, z))
    # Unrolled sums over the 9 rows: jnp.sum over a leading axis of 9 became a slow library reduction.
    mean = mean + sum(u[a] * z[a] for a in range(OBS_DIM))
    mean = mean.at[YAW].set(wrap_angle(mean[YAW]))
    # P - U^T U on the lower triangle only, mirrored: symmetric by construction, half the products.
    # Row i holds columns j <= i, one vector op per term (few ops to trace and compile).
    d = cov.shape[0]
    low = [cov[i, : i + 1] - sum(u[a, i] * u[a, : i + 1] for a in range(OBS_DIM)) for i in range(d)]
    cov = jnp.stack([jnp.concatenate([low[i], jnp.stack([low[j][i] for j in range(i + 1, d)])])
                     if i + 1 < d else low[i] for i in range(d)])
    return mean, cov
