"""A vectorised NumPy implementation of the same PT-2020 tracker, for side-by-side timing.

What "the same" means: identical life cycle, ordering and tie-breaking to ``mmot_jax.tracker`` (see
``mmot_jax.lifecycle``): predict live tracks, Mahalanobis distance by whitening with L^-1 (heading
residual reduced modulo pi), admissible iff cost < T, same class, both valid; greedy global-minimum-first
matching (stable sort of the admissible pairs, detection-major ties); PT heading alignment + Joseph
update; delete tracks with time_since_update >= max_age before birth; the r-th unmatched active detection
takes the r-th lowest free slot and id next_id + r; report iff tsu < max_age and (hits >= min_hits or
frame_index < min_hits). Outputs are ``TrackOutputs`` with NumPy leaves [S, T, M, ...].

How it is vectorised: one Python loop over frames; inside, the Kalman algebra runs batched over all
S x M track slots with ``einsum`` / ``np.linalg`` (the "vectorised NumPy" a careful researcher would
write), and the greedy walk is a NumPy sort per scene followed by a Python walk over the admissible pairs
only. Only the "mahalanobis" and "centre" distances and the greedy matcher are implemented.
"""

from __future__ import annotations

import numpy as np

from mmot_jax.types import BOX_DIM, NO_DET, NO_ID, OBS_DIM, STATE_DIM, Detections, TrackerConfig, TrackOutputs

YAW = 3
VEL = 7
UNMATCHED = -1


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi) (the half-open interval of ``mmot_jax.geometry.wrap_angle``)."""
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w >= np.pi, w - 2.0 * np.pi, w)


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def transition_matrix(dtype) -> np.ndarray:
    """Constant-velocity A [11, 11]."""
    a = np.eye(STATE_DIM, dtype=dtype)
    a[[0, 1, 2], [7, 8, 9]] = 1.0
    a[YAW, 10] = 1.0
    return a


def _mask_cov(s: np.ndarray, m: np.ndarray) -> np.ndarray:
    return s * (m[:, None] * m[None, :]) + np.diag(1.0 - m)


def _align_yaw(trk_yaw: np.ndarray, det_yaw: np.ndarray) -> np.ndarray:
    trk = wrap_angle(trk_yaw)
    det = wrap_angle(det_yaw)
    diff = np.abs(det - trk)
    flip = (diff > 0.5 * np.pi) & (diff < 1.5 * np.pi)
    trk = np.where(flip, wrap_angle(trk + np.pi), trk)
    seam = np.abs(det - trk) >= 1.5 * np.pi
    return np.where(seam, np.where(det > 0, trk + 2.0 * np.pi, trk - 2.0 * np.pi), trk)


def greedy_match(cost: np.ndarray, admissible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy global-minimum-first matching of one scene over the admissible pairs.

    Args:
      cost: [N, M] costs.
      admissible: [N, M] bool.
    Returns:
      (det_to_trk [N], trk_to_det [M]) int64, UNMATCHED where unmatched.
    """
    n, m = cost.shape
    d2t = np.full(n, UNMATCHED, np.int64)
    t2d = np.full(m, UNMATCHED, np.int64)
    flat = np.flatnonzero(admissible)
    if flat.size == 0:
        return d2t, t2d
    # flatnonzero is detection-major, and a stable sort keeps that order among equal costs.
    order = flat[np.argsort(cost.reshape(-1)[flat], kind="stable")]
    dets, trks = np.divmod(order, m)
    for d, t in zip(dets.tolist(), trks.tolist(), strict=True):
        if d2t[d] == UNMATCHED and t2d[t] == UNMATCHED:
            d2t[d] = t
            t2d[t] = d
    return d2t, t2d


class _Table:
    """Track tables of S scenes, [S, M, ...] NumPy arrays."""

    def __init__(self, s: int, m: int, dtype):
        self.mean = np.zeros((s, m, STATE_DIM), dtype)
        self.cov = np.zeros((s, m, STATE_DIM, STATE_DIM), dtype)
        self.label = np.zeros((s, m), np.int64)
        self.track_id = np.full((s, m), NO_ID, np.int64)
        self.hits = np.zeros((s, m), np.int64)
        self.tsu = np.zeros((s, m), np.int64)
        self.age = np.zeros((s, m), np.int64)
        self.score = np.zeros((s, m), dtype)
        self.valid = np.zeros((s, m), bool)
        self.next_id = np.zeros(s, np.int64)
        self.frame_index = np.zeros(s, np.int64)


def _distance(distance: str, det_obs, o_hat, s_cov, prev_xy, m):
    """[S, N, M] raw cost of the chosen distance."""
    if distance == "mahalanobis":
        # Track-major layout [S, M, N, 9] so the whitening is one stacked GEMM per track (BLAS),
        # which is several times faster in NumPy than an einsum over the (s, m) batch.
        y = det_obs[:, None, :, :] - o_hat[:, :, None, :]
        d = wrap_angle(det_obs[:, None, :, YAW] - o_hat[:, :, None, YAW])
        y[..., YAW] = np.where(np.abs(d) > 0.5 * np.pi, wrap_angle(d + np.pi), d)
        y *= m
        l_inv = np.linalg.inv(np.linalg.cholesky(_sym(s_cov)))  # [S, M, 9, 9]
        z = y @ np.swapaxes(l_inv, -1, -2)  # z[s, m, n] = L_m^-1 y[s, m, n]
        return np.swapaxes(np.sqrt(np.sum(z * z, axis=-1)), 1, 2)
    if distance == "centre":
        back = det_obs[..., :2] - det_obs[..., 7:9] * m[7:9]
        diff = back[:, :, None, :] - prev_xy[:, None, :, :]
        return np.sqrt(np.sum(diff * diff, axis=-1))
    raise ValueError(f"numpy_vectorised supports distance 'mahalanobis' or 'centre', got {distance!r}")


def track_batch(params, dets: Detections, config: TrackerConfig, dtype=np.float64) -> TrackOutputs:
    """Track a padded batch of scenes; same contract as ``mmot_jax.tracker.track_batch``.

    Args:
      params: TrackerParams (NumPy or jnp leaves).
      dets: Detections with NumPy (or jnp) leaves [S, T, N, ...].
      config: TrackerConfig (capacity M, distance "mahalanobis" | "centre", matcher "greedy").
      dtype: float dtype of the computation (float64 by default: the reference precision).
    Returns:
      TrackOutputs with NumPy leaves [S, T, M, ...] (overflow [S, T]).
    """
    if config.matcher != "greedy":
        raise ValueError("numpy_vectorised implements the greedy matcher only")
    p = {k: np.asarray(getattr(params, k)) for k in
         ("P0", "Q", "R", "obs_mask", "threshold", "centre_gate", "max_age", "min_hits", "min_score")}
    P0, Q, R = (p[k].astype(dtype) for k in ("P0", "Q", "R"))
    m_obs = p["obs_mask"].astype(dtype)
    max_age, min_hits = int(p["max_age"]), int(p["min_hits"])
    box = np.asarray(dets.box, dtype)
    vel = np.asarray(dets.vel, dtype)
    score_all = np.asarray(dets.score, dtype)
    label_all = np.asarray(dets.label, np.int64)
    valid_all = np.asarray(dets.valid, bool)
    fvalid_all = np.asarray(dets.frame_valid, bool)
    s_n, t_n, n_n = score_all.shape
    m_n = config.capacity
    A = transition_matrix(dtype)
    mm = m_obs[:, None] * m_obs[None, :]
    r_masked = R * mm + np.diag(1.0 - m_obs)  # [C, 9, 9]: the masked observation noise of the update
    r_obs = R * mm  # the noise that enters the Joseph term (masked rows carry none)
    h_mask = np.zeros((OBS_DIM, STATE_DIM), dtype)
    h_mask[np.arange(OBS_DIM), np.arange(OBS_DIM)] = m_obs

    out = {k: np.zeros((s_n, t_n, m_n) + tail, dt) for k, tail, dt in (
        ("box", (BOX_DIM,), dtype), ("vel", (2,), dtype), ("track_id", (), np.int64),
        ("score", (), dtype), ("label", (), np.int64), ("reported", (), bool), ("det_index", (), np.int64))}
    overflow_out = np.zeros((s_n, t_n), np.int64)
    tb = _Table(s_n, m_n, dtype)

    for t in range(t_n):
        keep = fvalid_all[:, t]  # [S] scenes whose frame t is real; padded frames change nothing
        det_obs = np.concatenate([box[:, t], vel[:, t]], axis=-1)  # [S, N, 9]
        label, score = label_all[:, t], score_all[:, t]
        active = valid_all[:, t] & (score >= p["min_score"]) & keep[:, None]
        live = tb.valid & keep[:, None]
        prev_xy = tb.mean[..., :2].copy()

        # Predict every live slot.
        mean_p = tb.mean @ A.T
        mean_p[..., YAW] = wrap_angle(mean_p[..., YAW])
        cov_p = _sym(A @ tb.cov @ A.T + Q[tb.label])
        tb.mean = np.where(live[..., None], mean_p, tb.mean)
        tb.cov = np.where(live[..., None, None], cov_p, tb.cov)
        tb.age += live
        tb.tsu += live

        # Innovation and cost.
        o_hat = tb.mean[..., :OBS_DIM]
        s_cov = _sym(tb.cov[..., :OBS_DIM, :OBS_DIM] + R[tb.label]) * mm + np.diag(1.0 - m_obs)
        cost = _distance(config.distance, det_obs, o_hat, s_cov, prev_xy, m_obs)
        if config.distance == "centre":
            gate = p["centre_gate"].astype(dtype)[np.clip(tb.label, 0, len(p["centre_gate"]) - 1)][:, None, :]
        else:
            gate = dtype(p["threshold"])
        admissible = ((cost < gate) & (label[:, :, None] == tb.label[:, None, :])
                      & active[:, :, None] & tb.valid[:, None, :] & keep[:, None, None])

        d2t = np.full((s_n, n_n), UNMATCHED, np.int64)
        t2d = np.full((s_n, m_n), UNMATCHED, np.int64)
        for s in np.flatnonzero(admissible.any(axis=(1, 2))):
            d2t[s], t2d[s] = greedy_match(cost[s], admissible[s])

        # Update the matched slots (gathered, so the solve runs on matched tracks only).
        ms, mt = np.nonzero(t2d != UNMATCHED)
        if ms.size:
            obs = det_obs[ms, t2d[ms, mt]].copy()
            obs[:, YAW] = wrap_angle(obs[:, YAW])
            mean = tb.mean[ms, mt].copy()
            mean[:, YAW] = _align_yaw(mean[:, YAW], obs[:, YAW])
            cov = tb.cov[ms, mt]
            lab = tb.label[ms, mt]
            hp = np.einsum("ij,kjl->kil", h_mask, cov)  # [K, 9, 11] h P
            s_upd = hp @ h_mask.T + r_masked[lab]
            gain = np.swapaxes(np.linalg.solve(_sym(s_upd), hp), -1, -2)  # [K, 11, 9]
            resid = m_obs * (obs - mean @ h_mask.T)
            mean = mean + np.einsum("kij,kj->ki", gain, resid)
            mean[:, YAW] = wrap_angle(mean[:, YAW])
            i_kh = np.eye(STATE_DIM, dtype=dtype) - gain @ h_mask
            cov = i_kh @ cov @ np.swapaxes(i_kh, -1, -2) + gain @ r_obs[lab] @ np.swapaxes(gain, -1, -2)
            tb.mean[ms, mt] = mean
            tb.cov[ms, mt] = _sym(cov)
            tb.hits[ms, mt] += 1
            tb.tsu[ms, mt] = 0
            tb.score[ms, mt] = score[ms, t2d[ms, mt]]
        matched = t2d != UNMATCHED

        # Delete, then birth into the lowest free slots.
        alive = tb.valid & (tb.tsu < max_age)
        dying = tb.valid & ~alive & keep[:, None]
        tb.valid &= ~dying
        tb.track_id = np.where(tb.valid, tb.track_id, NO_ID)
        want = active & (d2t == UNMATCHED)
        rank = np.cumsum(want, axis=1) - 1
        n_free = (~tb.valid).sum(axis=1)
        fits = want & (rank < n_free[:, None])
        free_slots = np.argsort(tb.valid, axis=1, kind="stable")  # free slots first, ascending
        bs, bd = np.nonzero(fits)
        slot = free_slots[bs, rank[bs, bd]]
        born = np.full((s_n, m_n), NO_DET, np.int64)
        if bs.size:
            new = det_obs[bs, bd]
            nm = np.zeros((bs.size, STATE_DIM), dtype)
            nm[:, :BOX_DIM] = new[:, :BOX_DIM]
            nm[:, YAW] = wrap_angle(new[:, YAW])
            nm[:, VEL:VEL + 2] = new[:, BOX_DIM:OBS_DIM] * m_obs[BOX_DIM:OBS_DIM]
            lab = label[bs, bd]
            tb.mean[bs, slot] = nm
            tb.cov[bs, slot] = P0[lab]
            tb.label[bs, slot] = lab
            tb.track_id[bs, slot] = tb.next_id[bs] + rank[bs, bd]
            tb.hits[bs, slot] = 1
            tb.tsu[bs, slot] = 0
            tb.age[bs, slot] = 0
            tb.score[bs, slot] = score[bs, bd]
            tb.valid[bs, slot] = True
            born[bs, slot] = bd
        tb.next_id += fits.sum(axis=1)
        overflow_out[:, t] = np.where(keep, want.sum(axis=1) - fits.sum(axis=1), 0)

        confirmed = (tb.hits >= min_hits) | (tb.frame_index[:, None] < min_hits)
        report = tb.valid & (tb.tsu < max_age) & confirmed & keep[:, None]
        v = tb.valid
        out["box"][:, t] = np.where(v[..., None], tb.mean[..., :BOX_DIM], 0.0)
        out["vel"][:, t] = np.where(v[..., None], tb.mean[..., VEL:VEL + 2], 0.0)
        out["track_id"][:, t] = np.where(v, tb.track_id, NO_ID)
        out["score"][:, t] = np.where(v, tb.score, 0.0)
        out["label"][:, t] = tb.label
        out["reported"][:, t] = report
        out["det_index"][:, t] = np.where(keep[:, None], np.where(matched, t2d, born), NO_DET)
        tb.frame_index += keep
    return TrackOutputs(overflow=overflow_out, **out)


def main(argv: list[str] | None = None) -> None:
    """``--kitti-car-val``: track what ``experiments/track.py data=kitti data.split=val
    data.category=Car`` tracks (its covariances and settings) with this tracker (an end-to-end
    reference)."""
    import argparse
    import sys
    import time
    from pathlib import Path

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--kitti-car-val", action="store_true", required=True)
    parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import workloads as w

    dets, params, config, info = w.track_command_inputs(["data=kitti", "data.category=Car", "data.split=val"])
    t0 = time.perf_counter()
    track_batch(params, dets, config)
    print(f"tracked {info['real_frames']} frames in {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
