"""Per-class Kalman covariances P0, Q, R learned by maximum likelihood on the training split.

The PT-2020 recipe (:mod:`mmot_jax.covariance`) sets each covariance from a moment of matched
residuals. Here the tracker's own filter is the model: the detections that the training split's GT
association (:func:`mmot_jax.covariance.associated_detections`, the matching of ``covariance=estimate``)
assigns to one object form a sequence, and P0, Q, R maximise the marginal (innovation) likelihood

    log p(o_2..o_n | o_1) = sum_t log N(o_t; H s_t|t-1, S_t),   S_t = H P_t|t-1 H^T + R

of every such sequence under exactly the tracker's filter: the track is born from the first detection
(box, detector velocity on observed rows, zero otherwise; covariance P0), constant-velocity predict with
Q, the PT heading alignment before each update, the 9-D observation with the dataset's ``obs_mask``
(7-D on KITTI), and missed frames predicted through. A gap longer than ``max_gap`` frames ends the
sequence and the next detection starts a new one, as the tracker deletes a track after ``max_age``
misses (``max_age = 2`` bridges one missed frame).

Parameters are per-class log-diagonals, var = ``min_variance`` + exp(theta), initialised at the
PT-2020 estimate and fitted with Adam on the mean negative log-likelihood per observation; the whole
optimisation is one compiled ``lax.scan``. Sequences of a class are packed end to end into ``lanes``
rows (longest first into the shortest lane) with a reset flag at each sequence start, so the filter
runs on all lanes at once (arrays [7 blocks, L lanes]) and is scanned over
``max(longest sequence, observations / lanes)`` steps with no padding to the longest sequence.
Positions are taken relative to each sequence's first detection (the likelihood is translation
invariant; float32 keeps its precision far from the origin).

Only diagonals are learned: they are what the covariance files (``covariance=file``) hold and what
the PT presets and estimates are, so every source stays comparable and loadable. With diagonal
covariances the 11-D filter factors exactly into one 2-D filter per axis (:func:`total_loglik`), whose
2 x 2 innovation covariances are inverted in closed form: no ``jnp.linalg`` call (the LAPACK kernels
deadlock inside vmapped/scanned jit on this jaxlib, docs/DESIGN.md).
"""

from __future__ import annotations

import dataclasses
import hashlib
import heapq
import json
import math
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import covariance as cov_lib
from mmot_jax import kalman
from mmot_jax.io import atomic_write_json
from mmot_jax.settings import LearnedCovariance
from mmot_jax.types import OBS_DIM

CACHE_VERSION = 1  # bump when the fit changes: cached covariances are keyed by it
BOX_DIM = 7
POS = slice(0, 3)  # x, y, z: made relative to each sequence's first detection
MOVING = 4  # x, y, z, yaw: the blocks with a velocity
LOSS_CURVE_POINTS = 50  # loss values kept in the run summary (evenly spaced over the steps)


@dataclasses.dataclass(frozen=True)
class Lanes:
    """GT-associated detection sequences of one class packed into lanes (NumPy, host).

    Attributes:
      obs: [L, T, 9] observation (box, velocity) at each step, positions relative to the sequence's
        first detection; anything where ``observed`` is False.
      observed: [L, T] a detection is matched at this step.
      reset: [L, T] first step of a sequence (the track is born from ``obs``).
      active: [L, T] inside a sequence (False: lane padding, the filter state is held).
      num_sequences: sequences packed.
      num_observations: likelihood terms (observed steps that are not a sequence start).
    """

    obs: np.ndarray
    observed: np.ndarray
    reset: np.ndarray
    active: np.ndarray
    num_sequences: int
    num_observations: int


# ---------------------------------------------------------------------------------------------
# Sequences from the GT association


def _split_at_gaps(frames: np.ndarray, max_gap: int | None) -> list[np.ndarray]:
    """Matched frame indices [n] -> runs whose consecutive frames miss at most ``max_gap`` frames."""
    if max_gap is None or len(frames) < 2:
        return [frames]
    cut = np.nonzero(np.diff(frames) > max_gap + 1)[0] + 1
    return np.split(frames, cut)


def class_sequences(
    dets: Any, gts: Sequence[Any], metas: Sequence[Any], cls: int, match_distance_m: float,
    max_gap: int | None,
) -> list[np.ndarray]:
    """Every GT-associated detection sequence of one class.

    Args:
      dets: padded detections (NumPy leaves box [S, T, N, 7], vel [S, T, N, 2], label, valid).
      gts: S SceneGT. metas: S SceneMeta (``num_frames``).
      cls: class index.
      match_distance_m: association acceptance distance.
      max_gap: see :class:`LearnedCovariance`.
    Returns:
      sequences, each [n, 10] float64: column 0 observed (1/0), columns 1..9 the observation (box,
      velocity), one row per frame from the first to the last matched frame; at least 2 detections.
    """
    box, vel = np.asarray(dets.box), np.asarray(dets.vel)
    out = []
    for s in range(box.shape[0]):
        num_frames = min(int(metas[s].num_frames), box.shape[1], gts[s].box.shape[0])
        det_index, _ = cov_lib.associated_detections(dets, s, gts[s], num_frames, cls, match_distance_m)
        for k in range(det_index.shape[1]):
            frames = np.nonzero(det_index[:, k] >= 0)[0]
            for run in _split_at_gaps(frames, max_gap):
                if len(run) < 2:
                    continue
                seq = np.zeros((run[-1] - run[0] + 1, 1 + OBS_DIM))
                d = det_index[run, k]
                seq[run - run[0], 0] = 1.0
                seq[run - run[0], 1 : 1 + BOX_DIM] = box[s, run, d]
                seq[run - run[0], 1 + BOX_DIM :] = vel[s, run, d]
                out.append(seq)
    return out


def pack_lanes(sequences: Sequence[np.ndarray], lanes: int) -> Lanes:
    """Pack sequences end to end into at most ``lanes`` rows (longest first into the shortest row).

    Args:
      sequences: [n_i, 10] arrays of :func:`class_sequences`.
      lanes: maximum number of rows.
    Returns:
      Lanes with T = the longest row; positions relative to each sequence's first detection.
    """
    num_lanes = max(1, min(lanes, len(sequences)))
    order = sorted(range(len(sequences)), key=lambda i: -len(sequences[i]))
    heap = [(0, lane) for lane in range(num_lanes)]
    rows: list[list[int]] = [[] for _ in range(num_lanes)]
    for i in order:
        load, lane = heapq.heappop(heap)
        rows[lane].append(i)
        heapq.heappush(heap, (load + len(sequences[i]), lane))
    length = max([sum(len(sequences[i]) for i in row) for row in rows] + [1])
    obs = np.zeros((num_lanes, length, OBS_DIM))
    observed = np.zeros((num_lanes, length), bool)
    reset = np.zeros_like(observed)
    active = np.zeros_like(observed)
    for lane, row in enumerate(rows):
        t = 0
        for i in row:
            seq = sequences[i]
            n = len(seq)
            o = seq[:, 1:].copy()
            o[:, POS] -= seq[0, 1:4]
            obs[lane, t : t + n] = o
            observed[lane, t : t + n] = seq[:, 0] > 0
            reset[lane, t] = True
            active[lane, t : t + n] = True
            t += n
    return Lanes(obs, observed, reset, active, len(sequences), int(observed.sum() - reset.sum()))


# ---------------------------------------------------------------------------------------------
# The likelihood


def _blocks(P0: jax.Array, Q: jax.Array, R: jax.Array, obs_mask: jax.Array) -> dict[str, jax.Array]:
    """Diagonals [11], [11], [9] -> the per-block [7] quantities of :func:`_filter_step`.

    Block b < 4 is (x, dx), (y, dy), (z, dz), (yaw, dyaw); blocks 4..6 are l, w, h with a dummy
    velocity that is never observed nor coupled (variance 1, no noise: it cannot enter the likelihood).
    """
    dtype = P0.dtype
    one = jnp.ones(BOX_DIM - MOVING, dtype)
    zero = jnp.zeros(BOX_DIM - MOVING, dtype)
    m = obs_mask.astype(dtype)
    vel_rows = len(kalman.OBS_STATE_INDEX) - BOX_DIM  # dx, dy are observed
    return {
        "coupling": jnp.concatenate([jnp.ones(MOVING, dtype), zero]),
        "p0_pos": P0[:BOX_DIM], "p0_vel": jnp.concatenate([P0[kalman.VEL:], one]),
        "q_pos": Q[:BOX_DIM], "q_vel": jnp.concatenate([Q[kalman.VEL:], zero]),
        "r_pos": R[:BOX_DIM], "r_vel": jnp.concatenate([R[BOX_DIM:], jnp.ones(BOX_DIM - vel_rows, dtype)]),
        "m_pos": m[:BOX_DIM], "m_vel": jnp.concatenate([m[BOX_DIM:], jnp.zeros(BOX_DIM - vel_rows, dtype)]),
    }


def _filter_step(blk, carry, x):
    """One frame of the tracker's filter on every lane, block by block.

    Args:
      blk: :func:`_blocks` (each [7]).
      carry: (mean_pos, mean_vel, p_pp, p_pv, p_vv), each [7, L]: the 2x2 block of every axis.
      x: (obs_pos [7, L], obs_vel [7, L], observed, reset, active [L]).
    Returns:
      (new carry, ([L] log-likelihood terms, [L] squared Mahalanobis distances of the innovations):
      0 where the step is a birth, a miss or padding).
    """
    col = lambda v: v[:, None]
    mp, mv, ppp, ppv, pvv = carry
    op, ov, observed, reset, active = x
    cpl, mpos, mvel = col(blk["coupling"]), col(blk["m_pos"]), col(blk["m_vel"])
    # predict: A = [[1, c], [0, 1]] per block, heading wrapped (kalman.predict)
    xp = mp + cpl * mv
    xp = xp.at[kalman.YAW].set(kalman.wrap_angle(xp[kalman.YAW]))
    app = ppp + 2.0 * cpl * ppv + cpl * cpl * pvv + col(blk["q_pos"])
    apv = ppv + cpl * pvv
    avv = pvv + col(blk["q_vel"])
    # innovation: detection heading wrapped, track heading aligned (kalman.update_with_yaw_alignment)
    det_yaw = kalman.wrap_angle(op[kalman.YAW])
    op = op.at[kalman.YAW].set(det_yaw)
    aligned = xp.at[kalman.YAW].set(kalman.align_yaw(xp[kalman.YAW], det_yaw))
    rp = mpos * (op - aligned)
    rv = mvel * (ov - mv)
    # S = H P H^T + R on the observed rows; a switched-off row is an identity row (kalman.innovation)
    s_pp = mpos * (app + col(blk["r_pos"])) + (1.0 - mpos)
    s_pv = mpos * mvel * apv
    s_vv = mvel * (avv + col(blk["r_vel"])) + (1.0 - mvel)
    det = s_pp * s_vv - s_pv * s_pv
    quad = (s_vv * rp * rp - 2.0 * s_pv * rp * rv + s_pp * rv * rv) / det
    loglik = -0.5 * jnp.sum(quad + jnp.log(det) + (mpos + mvel) * jnp.log(2.0 * jnp.pi), axis=0)
    # update with K = C S^-1, C = P H^T (columns of the observed rows): mean + K r, P - C S^-1 C^T
    c_pos = (mpos * app, mpos * apv)  # column of the position row: (pos, vel) entries
    c_vel = (mvel * apv, mvel * avv)
    w_pos = (s_vv * rp - s_pv * rv) / det  # S^-1 r
    w_vel = (s_pp * rv - s_pv * rp) / det
    up = aligned + c_pos[0] * w_pos + c_vel[0] * w_vel
    up = up.at[kalman.YAW].set(kalman.wrap_angle(up[kalman.YAW]))
    uv = mv + c_pos[1] * w_pos + c_vel[1] * w_vel
    quad_form = lambda i, j: (
        s_vv * c_pos[i] * c_pos[j] - s_pv * (c_pos[i] * c_vel[j] + c_vel[i] * c_pos[j])
        + s_pp * c_vel[i] * c_vel[j]
    ) / det
    upp, upv, uvv = app - quad_form(0, 0), apv - quad_form(0, 1), avv - quad_form(1, 1)
    # birth: box, detector velocity on observed rows, P0 (lifecycle.birth)
    born = (op, mvel * ov, col(blk["p0_pos"]) + 0.0 * op, 0.0 * op, col(blk["p0_vel"]) + 0.0 * op)
    pred = (xp, mv, app, apv, avv)
    upd = (up, uv, upp, upv, uvv)
    new = tuple(
        jnp.where(active, jnp.where(reset, b, jnp.where(observed, u, p)), old)
        for b, u, p, old in zip(born, upd, pred, carry, strict=True)
    )
    counted = observed & active & ~reset
    return new, (jnp.where(counted, loglik, 0.0), jnp.where(counted, jnp.sum(quad, axis=0), 0.0))


def _scan_lanes(P0, Q, R, obs_mask, lanes) -> tuple[jax.Array, jax.Array]:
    """The filter over every lane: ([T, L] log-likelihood terms, [T, L] squared Mahalanobis distances)."""
    fields = lanes if isinstance(lanes, Mapping) else dataclasses.asdict(lanes)
    obs = jnp.asarray(fields["obs"])
    dtype = obs.dtype
    num_lanes, _, _ = obs.shape
    blk = _blocks(jnp.asarray(P0, dtype), jnp.asarray(Q, dtype), jnp.asarray(R, dtype), jnp.asarray(obs_mask))
    obs_t = jnp.moveaxis(obs, 0, -1)  # [T, 9, L]
    pad = jnp.zeros((obs_t.shape[0], BOX_DIM - (OBS_DIM - BOX_DIM), num_lanes), dtype)
    xs = (obs_t[:, :BOX_DIM], jnp.concatenate([obs_t[:, BOX_DIM:], pad], axis=1)) + tuple(
        jnp.asarray(fields[k]).T for k in ("observed", "reset", "active")
    )
    zeros = jnp.zeros((BOX_DIM, num_lanes), dtype)
    init = (zeros, zeros, zeros + 1.0, zeros, zeros + 1.0)
    _, (terms, dist_sq) = jax.lax.scan(lambda c, x: _filter_step(blk, c, x), init, xs)
    return terms, dist_sq


def innovation_distances(
    P0: jax.Array, Q: jax.Array, R: jax.Array, obs_mask: jax.Array, lanes: Lanes | Mapping[str, jax.Array]
) -> jax.Array:
    """Mahalanobis distance of every GT-associated detection to its track's prediction (the tracker's
    gate statistic), shapes as :func:`total_loglik`.

    Returns:
      [L, T] distances; 0 where a step is a birth, a miss or padding.
    """
    return jnp.sqrt(_scan_lanes(P0, Q, R, obs_mask, lanes)[1]).T


def total_loglik(
    P0: jax.Array, Q: jax.Array, R: jax.Array, obs_mask: jax.Array, lanes: Lanes | Mapping[str, jax.Array]
) -> jax.Array:
    """Marginal log-likelihood of all packed sequences under the tracker's filter, diagonal P0, Q, R.

    With diagonal P0, Q, R the tracker's 11-D filter (:mod:`mmot_jax.kalman`: A adds dx, dy, dz,
    dyaw to x, y, z, yaw; H observes single state entries) keeps a block-diagonal covariance, one
    2x2 block per moving axis (position, velocity) and a scalar for l, w, h, and its innovation
    covariance S is block-diagonal too. The likelihood and the filter then factor exactly over the
    blocks, so the 11-D filter runs here as seven 2-D ones on [7, L] arrays: the same numbers (tests
    compare it with an 11-D NumPy filter and with dynamax) at a fraction of the cost of the 11 x 11
    algebra, whose gradient through a 600-frame scan took seconds per step on 2 cores.

    Args:
      P0: [11] initial variances. Q: [11] process noise variances. R: [9] observation variances.
      obs_mask: [9] 1 = observed row.
      lanes: :class:`Lanes` (or a mapping of its arrays): obs [L, T, 9], observed/reset/active [L, T].
    Returns:
      [] sum over every step of log N(o_t; H s_t|t-1, S_t) over the observed rows.
    """
    return jnp.sum(_scan_lanes(P0, Q, R, obs_mask, lanes)[0])


# ---------------------------------------------------------------------------------------------
# The fit


def to_variances(theta: Mapping[str, jax.Array], floor: float) -> dict[str, jax.Array]:
    """Unconstrained log-parameters -> diagonal variances floor + exp(theta)."""
    return {k: floor + jnp.exp(v) for k, v in theta.items()}


def from_variances(var: Mapping[str, np.ndarray], floor: float) -> dict[str, np.ndarray]:
    """Inverse of :func:`to_variances`; values at or below the floor start just above it."""
    return {k: np.log(np.maximum(np.asarray(v, np.float64) - floor, floor)) for k, v in var.items()}


def negative_loglik(theta, obs_mask, lanes, floor: float, num_observations: int) -> jax.Array:
    """Mean negative log-likelihood per observation of the diagonal model ``theta`` (P0, Q, R keys)."""
    var = to_variances(theta, floor)
    ll = total_loglik(var["P0"], var["Q"], var["R"], obs_mask, lanes)
    return -ll / max(num_observations, 1)


def fit_class(
    init: Mapping[str, np.ndarray], obs_mask: np.ndarray, lanes: Lanes, settings: LearnedCovariance
) -> tuple[dict[str, np.ndarray], dict]:
    """Adam on the mean negative log-likelihood of one class, all steps in one compiled scan.

    Args:
      init: initial diagonals {"P0": [11], "Q": [11], "R": [9]}.
      obs_mask: [9].
      lanes: the class's packed sequences.
      settings: fit settings.
    Returns:
      (fitted diagonals, {"loss_init", "loss_final", "loss_curve", "compile_s", "fit_s", ...}).
    """
    floor = settings.min_variance
    theta0 = {k: jnp.asarray(v, jnp.float32) for k, v in from_variances(init, floor).items()}
    data = {k: jnp.asarray(v) for k, v in dataclasses.asdict(lanes).items() if isinstance(v, np.ndarray)}
    data["obs"] = data["obs"].astype(jnp.float32)
    mask = jnp.asarray(obs_mask, jnp.float32)
    import optax  # ~0.4 s of import: only this fit needs it

    tx = optax.adam(settings.learning_rate)
    loss_fn = lambda th: negative_loglik(th, mask, data, floor, lanes.num_observations)

    def run(theta):
        def step(carry, _):
            th, opt = carry
            loss, grad = jax.value_and_grad(loss_fn)(th)
            updates, opt = tx.update(grad, opt, th)
            return (optax.apply_updates(th, updates), opt), loss

        (theta, _), curve = jax.lax.scan(step, (theta, tx.init(theta)), None, length=settings.steps)
        return theta, curve, loss_fn(theta)

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(theta0).compile()
    t1 = time.perf_counter()
    theta, curve, final = jax.block_until_ready(compiled(theta0))
    t2 = time.perf_counter()
    curve = np.asarray(curve, np.float64)
    fitted = {k: np.asarray(v, np.float64) for k, v in to_variances(theta, floor).items()}
    if not all(np.all(np.isfinite(v)) for v in fitted.values()) or not math.isfinite(float(final)):
        raise FloatingPointError(f"covariance fit diverged (loss curve ends {curve[-5:].tolist()})")
    keep = np.unique(np.linspace(0, len(curve) - 1, LOSS_CURVE_POINTS).astype(int)) if len(curve) else []
    info = {
        "sequences": lanes.num_sequences,
        "observations": lanes.num_observations,
        "lanes": int(lanes.obs.shape[0]),
        "lane_steps": int(lanes.obs.shape[1]),
        "loss_init": float(curve[0]) if len(curve) else float(final),
        "loss_final": float(final),
        "loss_curve": {"step": [int(i) for i in keep], "loss": [float(curve[i]) for i in keep]},
        "compile_s": t1 - t0,
        "fit_s": t2 - t1,
    }
    return fitted, info


def _diagonals(cov: cov_lib.Covariances, c: int) -> dict[str, np.ndarray]:
    return {"P0": np.diag(cov.P0[c]), "Q": np.diag(cov.Q[c]), "R": np.diag(cov.R[c])}


def fit(
    dets: Any, gts: Sequence[Any], metas: Sequence[Any], classes: Sequence[str], has_velocity: bool,
    settings: LearnedCovariance, source: str = "learned",
) -> tuple[cov_lib.Covariances, dict]:
    """Learn per-class P0, Q, R on a training split (no cache; see :func:`fit_on`).

    Args:
      dets, gts, metas, classes, has_velocity: the training split, as for
        :func:`mmot_jax.covariance.estimate`.
      settings: fit settings.
      source: text for ``Covariances.source``.
    Returns:
      (Covariances with the learned diagonals, info: per class the fit record and the fitted values,
      "fallbacks": classes that kept the estimate).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the estimate's fallbacks are recorded below
        init = cov_lib.estimate(dets, gts, metas, classes, has_velocity, settings.initial_estimate(),
                                source="initial estimate")
    P0, Q, R = init.P0.copy(), init.Q.copy(), init.R.copy()
    per_class, fallbacks = {}, []
    for c, name in enumerate(classes):
        seqs = class_sequences(dets, gts, metas, c, settings.match_distance_m, settings.max_gap)
        if len(seqs) < settings.min_sequences:
            if name not in init.absent:
                fallbacks.append(name)
            per_class[name] = {"sequences": len(seqs), "fitted": False}
            continue
        lanes = pack_lanes(seqs, settings.lanes)
        fitted, info = fit_class(_diagonals(init, c), init.obs_mask, lanes, settings)
        # switched-off rows never enter the likelihood: keep their placeholder variance
        fitted["R"] = np.where(init.obs_mask > 0, fitted["R"], np.diag(init.R[c]))
        P0[c], Q[c], R[c] = np.diag(fitted["P0"]), np.diag(fitted["Q"]), np.diag(fitted["R"])
        per_class[name] = {
            **info,
            "fitted": True,
            "initial": {k: v.tolist() for k, v in _diagonals(init, c).items()},
            "learned": {k: v.tolist() for k, v in fitted.items()},
        }
    cov = dataclasses.replace(init, P0=P0, Q=Q, R=R, source=source, fallbacks=tuple(fallbacks))
    return cov, {"per_class": per_class, "fallbacks": fallbacks, "absent_classes": list(init.absent)}


# ---------------------------------------------------------------------------------------------
# Cached fit on a loaded split (what covariance=learned runs)


def _cache_key(dets: Any, gts: Sequence[Any], metas: Sequence[Any], classes, has_velocity, settings) -> str:
    h = hashlib.sha256()
    for name in ("box", "vel", "label", "valid"):
        h.update(np.ascontiguousarray(np.asarray(getattr(dets, name))).tobytes())
    for gt, meta in zip(gts, metas, strict=True):
        for name in ("box", "track_id", "label", "valid"):
            h.update(np.ascontiguousarray(np.asarray(getattr(gt, name))).tobytes())
        h.update(str(meta.num_frames).encode())
    doc = {"classes": list(classes), "velocity": bool(has_velocity), "version": CACHE_VERSION,
           "settings": {k: v for k, v in dataclasses.asdict(settings).items() if k != "cache"}}
    h.update(json.dumps(doc, sort_keys=True).encode())
    return h.hexdigest()[:20]


def cache_root() -> Path:
    """``$MMOT_CACHE/covariances`` (default ``.cache/covariances``)."""
    return Path(os.environ.get("MMOT_CACHE", ".cache")) / "covariances"


def fit_on(train: Any, settings: LearnedCovariance, has_velocity: bool) -> tuple[cov_lib.Covariances, dict]:
    """Learned covariances of a loaded training split, cached by a hash of the data and settings.

    Args:
      train: a loaded split with ``dets``, ``gts``, ``metas``, ``classes``, ``name``, ``split``
        (:class:`mmot_jax.datasets.Dataset`).
      settings: fit settings.
      has_velocity: whether the detector reports velocity (observe the two velocity rows).
    Returns:
      (Covariances, info for summary.json: source, cache hit/miss and folder, settings, train scenes,
      per class the loss curve, final loss, fit time and the initial and learned diagonals).
    """
    source = f"learned on {train.name} {train.split}"
    key = _cache_key(train.dets, train.gts, train.metas, train.classes, has_velocity, settings)
    folder = cache_root() / key
    cov_path, info_path = folder / "covariance.yaml", folder / "info.json"
    if settings.cache and cov_path.is_file() and info_path.is_file():
        cov = dataclasses.replace(cov_lib.load_file(cov_path, train.classes), source=source)
        info = json.loads(info_path.read_text())
        return cov, {**info, "cache": "hit", "cache_dir": str(folder)}
    t0 = time.perf_counter()
    cov, fit_info = fit(train.dets, train.gts, train.metas, train.classes, has_velocity, settings, source)
    info = {
        "source": source,
        "train_scenes": [m.name for m in train.metas],
        "settings": dataclasses.asdict(settings),
        "total_s": time.perf_counter() - t0,
        **fit_info,
    }
    if settings.cache:
        folder.mkdir(parents=True, exist_ok=True)
        cov_lib.write_file(cov_path, cov, name=f"learned_{key}", description=source)
        atomic_write_json(info_path, info)
    return cov, {**info, "cache": "miss", "cache_dir": str(folder) if settings.cache else None}
