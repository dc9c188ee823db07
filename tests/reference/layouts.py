"""Row-layout forms of library functions that take the tracker's table layout (track axis last).

Only the tests use these: they keep a reference (scipy, a dense solve) in the natural one-row-per-track
layout while the library works on [9, M] / [9, 9, M] tables.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mmot_jax import distances, kalman


@jax.jit  # one program per shape: run op by op, the 9 x 9 factorisation was hundreds of tiny compiles
def mahalanobis_rows(det: jax.Array, o_hat: jax.Array, S: jax.Array, mask: jax.Array) -> jax.Array:
    """Mahalanobis distances D[n, m] from row-layout inputs.

    Args:
      det: [N, 9] detection observations.
      o_hat: [M, 9] predicted track observations.
      S: [M, 9, 9] innovation covariances (switched-off rows identity-padded, as kalman.innovation
        hands them over).
      mask: [9] observation mask.
    Returns:
      [N, M] distances, :func:`mmot_jax.distances.mahalanobis_matrix_table` of the table layout.
    """
    linv = kalman.inverse_cholesky_table(jnp.moveaxis(S, 0, -1))
    return distances.mahalanobis_matrix_table(det, o_hat.T, linv, mask)
