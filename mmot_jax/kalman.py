"""Linear Kalman filter of the PT-2020 tracker: constant-velocity predict, masked innovation, Joseph update.

State s = (x, y, z, yaw, l, w, h, dx, dy, dz, dyaw) [11]; observation o = (x, y, z, yaw, l, w, h, dx, dy)
[9]. Datasets without detector velocity switch observation rows off with ``obs_mask`` [9] (1 observed,
0 off). A switched-off row behaves exactly like an absent one: its residual is zero, its rows/columns of
the innovation covariance S are replaced by the identity and its column of the gain is zero, so a 9-D
filter with rows 7, 8 masked is the 7-D filter of the KITTI setting. One code path for both.

The functions work on the tracker's track table, tracks last (mean [11, M], cov [11, 11, M]), every
matrix entry a contiguous [M] row that XLA fuses into one loop over the tracks. All linear algebra goes
through one symmetrised Cholesky factor and its inverse L^-1 (:func:`inverse_cholesky_table`), written as
plain jnp code: the CPU LAPACK kernels deadlocked inside vmapped / scanned jit here (docs/DESIGN.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mmot_jax.geometry import wrap_angle
from mmot_jax.types import OBS_DIM

YAW = 3  # index of the heading in both the state and the observation vector
POS_DIMS = 3  # x, y, z: the dimensions with a linear velocity in the state (dx, dy, dz)
VEL = 7  # index of dx in the state; dx, dy, dz, dyaw follow
OBS_STATE_INDEX = (0, 1, 2, 3, 4, 5, 6, 7, 8)  # state index observed by each observation row (H)
PI = jnp.pi


def _cholesky_columns(sym: jax.Array) -> tuple[list[jax.Array], list[jax.Array]]:
    """Lower Cholesky factor of table-layout matrices, column by column: [d, d, ...] -> (d columns,
    the d reciprocals 1 / L[j, j] [...]).

    Column j is ``L[j:, j]`` [d - j, ...], computed as one vector over its rows from the earlier
    columns (Cholesky-Crout), so every entry is a contiguous batch row and XLA vectorises over the
    batch (the 9 / 11 matrix dims never sit in the SIMD lanes). An optimisation barrier closes each
    column: left to fuse, XLA inlined every entry into each entry that reads it, one huge expression
    per output that took seconds to compile; closed, a column is one small loop over the batch, and
    each entry is the same scalar formula (same operand order) as the textbook recurrence.
    """
    d = sym.shape[0]
    cols: list[jax.Array] = []
    recips: list[jax.Array] = []
    for j in range(d):
        t = sym[j:, j]
        if j:
            acc = cols[0][j:] * cols[0][j]
            for k in range(1, j):
                acc = acc + cols[k][j - k :] * cols[k][j - k]
            t = t - acc
        diag = jnp.sqrt(t[0])
        # one division per entry, by a concatenated divisor: XLA rewrites a division by a broadcast
        # into a product with the reciprocal, which rounds differently
        col = diag[None]
        if j + 1 < d:
            col = jnp.concatenate([col, t[1:] / jnp.stack([diag] * (d - j - 1))])
        # 1 / L[j, j] (the forward substitution's) rides in the column's kernel as one more entry:
        # computed alone, each of the d reciprocals was a kernel of its own
        with_recip = jax.lax.optimization_barrier(jnp.concatenate([col, (1.0 / diag)[None]]))
        cols.append(with_recip[:-1])
        recips.append(with_recip[-1])
    return cols, recips


def _inverse_lower_rows(cols: list[jax.Array], recips: list[jax.Array]) -> list[jax.Array]:
    """L^-1 row by row from the columns of L (:func:`_cholesky_columns`): row i is ``L^-1[i, :]``
    [d, ...], zero right of the diagonal.

    Forward substitution on the identity, one vector over the row per step:
    L^-1[i, j] = -(sum_{k=j}^{i-1} L[i, k] L^-1[k, j]) / L[i, i]. The earlier rows are zero right of
    their diagonal, so the terms k < j add exact zeros ahead of the textbook sum and every entry is the
    same scalar formula as the unvectorised recurrence. Rows are stored zero-padded once (a slice per
    term, not a padding per term: fewer kernels for XLA).
    """
    d = len(cols)
    rows: list[jax.Array] = []
    for i in range(d):
        rdiag = recips[i]  # 1.0 / cols[i][0]
        if i == 0:
            head = rdiag[None]
        else:
            acc = None
            for k in range(i):
                term = cols[k][i - k] * rows[k][:i]
                acc = term if acc is None else acc + term
            head = jnp.concatenate([-acc * rdiag, rdiag[None]])
        pad = jnp.zeros((d - i - 1,) + head.shape[1:], head.dtype)
        rows.append(jax.lax.optimization_barrier(jnp.concatenate([head, pad]) if i + 1 < d else head))
    return rows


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
    """Constant-velocity predict of every track of a table: s' = A s, P' = A P A^T + Q, heading wrapped.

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
    """Innovation of every track: o_hat = H s and S = H P H^T + R, masked rows identity-padded.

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
    return jnp.stack(_inverse_lower_rows(*_cholesky_columns(symmetrise_table(s))))


def update_table(
    mean: jax.Array, cov: jax.Array, obs: jax.Array, linv: jax.Array, obs_mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Kalman update of every track of a table after PT's heading alignment, reusing the innovation factor.

    With U = L^-1 H P (9 x 11) and z = L^-1 (o - H s): K = U^T L^-1, the mean becomes s + U^T z and the
    covariance P - K S K^T = P - U^T U. For the optimal gain this equals the Joseph-form update
    P' = (I - KH) P (I - KH)^T + K R K^T; written as a sum of outer products it is exactly symmetric
    for a symmetric P, and L^-1 is the factor the distance stage already computed from the same
    predicted covariance (S does not depend on the mean, so the heading alignment does not change it).
    PSD in float32 is checked by the property tests (tests/test_properties.py) and by the soak runs.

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
    # U = L^-1 H P and z = L^-1 r as sums over the columns b of L^-1, each term one [9, ...] vector op
    # (a few kernels for XLA, where a row-by-row form compiled one per row). The terms above the
    # diagonal are exact zeros, so every entry is the same sum as the triangular one.
    d_obs = linv.shape[0]
    u = sum(linv[:, b, None] * hp[b][None] for b in range(d_obs))  # [9, 11, M]
    z = sum(linv[:, b] * resid[b][None] for b in range(d_obs))  # [9, M]
    # Materialise U and z: fused into the [11, 11, M] outer-product loop, XLA recomputed every U entry
    # once per output entry (the profile's largest fusion: 55 % of the tracker step).
    u, z = jax.lax.optimization_barrier((u, z))
    # Unrolled sums over the 9 rows: jnp.sum over a leading axis of 9 became a slow library reduction.
    mean = mean + sum(u[a] * z[a] for a in range(OBS_DIM))
    mean = mean.at[YAW].set(wrap_angle(mean[YAW]))
    # P - U^T U, one [11, 11, M] op per row of U (the row-by-row lower triangle compiled to ~50
    # kernels): entries (i, j) and (j, i) subtract the same products in the same order, so the result
    # is exactly symmetric (P is: the prediction symmetrises it).
    cov = cov - sum(u[a][:, None] * u[a][None, :] for a in range(OBS_DIM))
    return mean, cov
