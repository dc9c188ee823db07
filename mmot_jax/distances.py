"""Detection-to-track cost matrices and gating: Mahalanobis (PT-2020), centre-L2 (CenterPoint), 3D IoU/GIoU
and the 3D centre distance (AB3DMOT's ``dist_3d``).

Every cost is "smaller is better" and a pair is admissible iff ``cost < gate`` (Mahalanobis / IoU /
GIoU / dist3d: ``TrackerParams.threshold``; centre: ``TrackerParams.centre_gate[label]``), both sides
are valid and the detection's class equals the track's. The matchers take the admissibility mask with
the raw cost (they read admissible pairs only); :func:`mask_costs` folds the mask into the cost
(:data:`INF_COST` off it) for callers that want one matrix.

Functions are written for ONE scene: N detections, M track slots.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mmot_jax import geometry, kalman_axes
from mmot_jax.kalman import YAW

INF_COST = 1.0e10  # cost of a non-admissible pair: above any real cost, exact in float32
DISTANCES = ("mahalanobis", "centre", "iou", "giou", "dist3d")
PI = jnp.pi
XY = slice(0, 2)
BOX = slice(0, 7)
VEL_OBS = slice(7, 9)


def yaw_residual_mod_pi(det_yaw: jax.Array, trk_yaw: jax.Array) -> jax.Array:
    """PT-2020 heading residual for the distance: det - trk reduced modulo pi to [-pi/2, pi/2].

    Args:
      det_yaw: [...] detection headings.
      trk_yaw: [...] track headings (broadcast against det_yaw).
    Returns:
      [...] residual d = wrap(det - trk), replaced by wrap(d + pi) when |d| > pi/2.
    """
    # Equal to wrap(det - trk) followed by wrap(d + pi) when |d| > pi/2 (reduction modulo pi), written
    # with round instead of two float mods: XLA CPU lowers mod to a scalar fmod call per pair, which
    # was the most expensive op of the [N, M] distance loop.
    d = det_yaw - trk_yaw
    pi = jnp.asarray(PI, d.dtype)
    return d - pi * jnp.round(d / pi)


def mahalanobis_matrix_table(
    det_obs: jax.Array, o_hat: jax.Array, linv: jax.Array, obs_mask: jax.Array
) -> jax.Array:
    """Mahalanobis distances D[n, m] = ||L_m^-1 y_nm|| from track-table inputs (track axis last).

    The whitened form never expands the quadratic into products of large terms, which in float32 would
    flip gate decisions away from the origin (tests/test_distances.py checks a 2 km offset).
    Coordinates are per-scene centred upstream.
    The residual channels and the triangular product are unrolled over the (static) observation size
    so that XLA fuses the whole [N, M] computation into one elementwise loop over contiguous track
    rows: a batched 9x9 matmul per track was ~10x slower on CPU, and [M, 9, 9] factors (strided
    entries) ~5x slower than these [9, 9, M] ones.

    Args:
      det_obs: [N, 9] detection observations.
      o_hat: [9, M] predicted track observations.
      linv: [9, 9, M] lower-triangular L^-1 of each track's innovation covariance, or its compact
        axis-block form [11, M] (:mod:`mmot_jax.kalman_axes`: the same distances from 11 products per
        pair for L^-1 y instead of 45).
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      [N, M] distances (not gated).
    """
    mask = obs_mask.astype(det_obs.dtype)
    dim = det_obs.shape[-1]
    if linv.ndim == 2:
        # the 0 / 1 mask scales the per-track factor instead of every pair's residual (the same
        # products: multiplying by 1 or 0 is exact either way)
        linv = linv * kalman_axes.obs_rows(mask)[:, None]
        resid = [_residual(det_obs, o_hat, j) for j in range(dim)]
        z = kalman_axes.whitened(resid, linv)
        sq = z[0] * z[0]
        for z_i in z[1:]:
            sq = sq + z_i * z_i
        return jnp.sqrt(sq)
    resid = [_residual(det_obs, o_hat, j) * mask[j] for j in range(dim)]  # [N, M] each
    sq = jnp.zeros(resid[0].shape, det_obs.dtype)
    for i in range(dim):
        z_i = linv[None, i, 0] * resid[0]
        for j in range(1, i + 1):
            z_i = z_i + linv[None, i, j] * resid[j]
        sq = sq + z_i * z_i
    return jnp.sqrt(sq)


def _residual(det_obs: jax.Array, o_hat: jax.Array, j: int) -> jax.Array:
    """Residual channel j of every pair, [N, M] (the heading reduced modulo pi)."""
    det_j, trk_j = det_obs[:, None, j], o_hat[None, j]
    return yaw_residual_mod_pi(det_j, trk_j) if j == YAW else det_j - trk_j


def centre_matrix(det_obs: jax.Array, prev_xy: jax.Array, obs_mask: jax.Array) -> jax.Array:
    """CenterPoint velocity-compensated centre distance || (det_xy - det_vel) - track_prev_xy ||.

    The detection is moved back one frame along its detector velocity and compared with the track's
    position at the previous frame (its posterior, or its coasted prediction). Switched-off velocity
    rows (no detector velocity) mean no compensation.

    Args:
      det_obs: [N, 9] detection observations (x, y, ..., dx, dy per frame).
      prev_xy: [M, 2] track centres at the previous frame.
      obs_mask: [9] 1 = observed, 0 = switched off.
    Returns:
      [N, M] BEV distances in metres.
    """
    back = det_obs[:, XY] - det_obs[:, VEL_OBS] * obs_mask[VEL_OBS].astype(det_obs.dtype)
    return pairwise_l2(back, prev_xy)


def pairwise_l2(a: jax.Array, b: jax.Array) -> jax.Array:
    """[N, K], [M, K] -> [N, M] Euclidean distances."""
    diff = a[:, None, :] - b[None, :, :]
    return jnp.sqrt(jnp.sum(diff * diff, axis=-1))


def centre_3d_matrix(det_xyz: jax.Array, trk_xyz: jax.Array) -> jax.Array:
    """AB3DMOT's ``dist_3d``: Euclidean distance between detection and predicted track centres.

    AB3DMOT's code associates KITTI cyclists with it (``get_param``: Hungarian, admissible iff < 6 m):
    small boxes rarely overlap after a frame of motion, so IoU misses them.

    Args:
      det_xyz: [N, 3] detection centres.
      trk_xyz: [M, 3] predicted track centres.
    Returns:
      [N, M] metres.
    """
    return pairwise_l2(det_xyz, trk_xyz)


def iou_cost_matrix(det_box: jax.Array, trk_box: jax.Array, generalised: bool,
                    keep: jax.Array | None = None) -> jax.Array:
    """AB3DMOT-style cost -IoU_3D (or -GIoU_3D) between detections and predicted track boxes.

    Args:
      det_box: [N, 7] detection boxes.
      trk_box: [M, 7] predicted track boxes.
      generalised: static; True for GIoU.
      keep: optional [N, M] bool: the pairs wanted (the others cost 0: the caller masks them).
    Returns:
      [N, M] costs in [-1, 0] (IoU) or [-1, 1] (GIoU): smaller is better.
    """
    if generalised:
        return -geometry.giou_3d_matrix(det_box, trk_box, keep=keep)
    return -geometry.iou_3d_matrix(det_box, trk_box, keep=keep)


def raw_cost_matrix(
    distance: str,
    det_obs: jax.Array,
    o_hat: jax.Array,
    linv: jax.Array,
    prev_xy: jax.Array,
    obs_mask: jax.Array,
    candidates: jax.Array | None = None,
) -> jax.Array:
    """The chosen cost between every detection and every track slot, before gating and masking.

    Track quantities come in the tracker's table layout (track axis last).

    Args:
      distance: static; one of :data:`DISTANCES`.
      det_obs: [N, 9] detection observations.
      o_hat: [9, M] predicted track observations (box = o_hat[:7]).
      linv: [9, 9, M] L^-1 of the innovation covariances (used by "mahalanobis" only).
      prev_xy: [2, M] track centres at the previous frame (used by "centre" only).
      obs_mask: [9] observation mask.
      candidates: optional [N, M] bool, the pairs that can be admissible (same class, both live): the
        IoU / GIoU costs skip the polygon work of the others, which then cost 0 (the caller masks them).
    Returns:
      [N, M] costs, smaller is better.
    """
    if distance == "mahalanobis":
        return mahalanobis_matrix_table(det_obs, o_hat, linv, obs_mask)
    if distance == "centre":
        return centre_matrix(det_obs, prev_xy.T, obs_mask)
    if distance == "dist3d":
        return centre_3d_matrix(det_obs[:, :3], o_hat[:3].T)
    if distance in ("iou", "giou"):
        return iou_cost_matrix(det_obs[:, BOX], o_hat[BOX].T, generalised=distance == "giou", keep=candidates)
    raise ValueError(f"TrackerConfig.distance must be one of {DISTANCES}, got {distance!r}")


def admissible_pairs(
    cost: jax.Array,
    gate: jax.Array,
    det_label: jax.Array,
    det_valid: jax.Array,
    trk_label: jax.Array,
    trk_valid: jax.Array,
) -> jax.Array:
    """Admissibility: cost below the gate, both valid, same class.

    Args:
      cost: [N, M] costs.
      gate: [] or [M] gate (a per-track gate broadcasts over detections).
      det_label: [N] int class of each detection.
      det_valid: [N] bool.
      trk_label: [M] int class of each track.
      trk_valid: [M] bool.
    Returns:
      [N, M] bool.
    """
    return below_gate(cost, gate, candidate_pairs(det_label, det_valid, trk_label, trk_valid))


def candidate_pairs(det_label: jax.Array, det_valid: jax.Array, trk_label: jax.Array,
                    trk_valid: jax.Array) -> jax.Array:
    """[N], [N], [M], [M] -> [N, M] bool: the pairs that can be admissible (both valid, same class)."""
    return (det_label[:, None] == trk_label[None, :]) & det_valid[:, None] & trk_valid[None, :]


def below_gate(cost: jax.Array, gate: jax.Array, candidates: jax.Array) -> jax.Array:
    """Admissibility from the candidate pairs (:func:`candidate_pairs`): [N, M] bool."""
    # NaN costs (degenerate boxes) compare False: never admissible.
    return (cost < gate) & candidates


def gate_for(distance: str, threshold: jax.Array, centre_gate: jax.Array, trk_label: jax.Array) -> jax.Array:
    """The gate of each track: the global threshold, or the per-class centre gate for "centre".

    Args:
      distance: static; one of :data:`DISTANCES`.
      threshold: [] global threshold.
      centre_gate: [C] per-class centre gates (metres).
      trk_label: [M] int class of each track.
    Returns:
      [] or [M] gate.
    """
    if distance == "centre":
        num_classes = centre_gate.shape[0]
        return centre_gate[jnp.clip(trk_label, 0, num_classes - 1)]
    return threshold


def mask_costs(cost: jax.Array, admissible: jax.Array) -> jax.Array:
    """Fold admissibility into the cost: [N, M] -> [N, M] with INF_COST where not admissible."""
    return jnp.where(admissible, cost, jnp.asarray(INF_COST, cost.dtype))
