"""Independent NumPy reference of the PT-2020 tracker (one Python object per track, float64 loops).

Written from the specification (docs/DESIGN.md, issue 2), in the style of the PT-2020 / filterpy code:
a track object with predict/update, a reduced observation (switched-off rows are simply left out, so a
masked velocity is the genuine 7-D filter), a per-pair Mahalanobis loop, and greedy matching by walking
a sorted Python list. It shares no code with mmot_jax.

Birth decisions (the learned Track Initialization): with ``birth_mode`` set, each frame comes with a
birth probability per detection; an unmatched active detection starts a track only if P > 0.5. In
"paper" mode such a track is reported from its first frame (the decision replaces the min_hits
probation); in "gate" mode it still waits for min_hits like a baseline track.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment


def wrap(a: float) -> float:
    """PT-style wrap to [-pi, pi) for angles within a few turns."""
    while a >= math.pi:
        a -= 2 * math.pi
    while a < -math.pi:
        a += 2 * math.pi
    return a


def transition() -> np.ndarray:
    """Constant-velocity A [11, 11]."""
    a = np.eye(11)
    for i, j in ((0, 7), (1, 8), (2, 9), (3, 10)):
        a[i, j] = 1.0
    return a


def observation(rows: list[int]) -> np.ndarray:
    """H restricted to the observed rows: observation row r observes state index r (r < 9)."""
    h = np.zeros((len(rows), 11))
    for k, r in enumerate(rows):
        h[k, r] = 1.0
    return h


class Track:
    """One track: filterpy-like Kalman filter with the PT-2020 orientation correction."""

    def __init__(self, obs, label, score, P0, rows, track_id, slot):
        self.x = np.zeros(11)
        self.x[:7] = obs[:7]
        self.x[3] = wrap(self.x[3])
        for r in (7, 8):
            if r in rows:
                self.x[r] = obs[r]
        self.P = np.array(P0, dtype=float)
        self.label = int(label)
        self.score = float(score)
        self.id = int(track_id)
        self.slot = int(slot)
        self.hits = 1
        self.time_since_update = 0
        self.age = 0
        self.confirmed = False  # reported whatever min_hits (born by a "paper" birth decision)

    def predict(self, A, Q):
        self.x = A @ self.x
        self.x[3] = wrap(self.x[3])
        self.P = A @ self.P @ A.T + Q
        self.age += 1
        self.time_since_update += 1

    def innovation_cov(self, H, R):
        return H @ self.P @ H.T + R

    def update(self, obs, H, R, rows):
        z = np.array([obs[r] for r in rows], dtype=float)
        new_theta = wrap(obs[3])
        z[rows.index(3)] = new_theta
        self.x[3] = wrap(self.x[3])
        if math.pi / 2 < abs(new_theta - self.x[3]) < 3 * math.pi / 2:
            self.x[3] = wrap(self.x[3] + math.pi)
        if abs(new_theta - self.x[3]) >= 3 * math.pi / 2:
            self.x[3] += 2 * math.pi if new_theta > 0 else -2 * math.pi
        S = H @ self.P @ H.T + R
        K = self.P @ H.T @ np.linalg.inv(S)
        y = z - H @ self.x
        self.x = self.x + K @ y
        self.x[3] = wrap(self.x[3])
        I_KH = np.eye(11) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T
        self.hits += 1
        self.time_since_update = 0


def yaw_diff_mod_pi(det_yaw, trk_yaw):
    d = wrap(det_yaw - trk_yaw)
    if abs(d) > math.pi / 2:
        d = wrap(d + math.pi)
    return d


def greedy(pairs):
    """pairs: list of (cost, det, trk) admissible pairs -> list of (det, trk)."""
    used_d, used_t, out = set(), set(), []
    for _, d, t in sorted(pairs):
        if d not in used_d and t not in used_t:
            used_d.add(d)
            used_t.add(t)
            out.append((d, t))
    return out


def hungarian(pairs, n, m):
    """Optimal assignment over admissible pairs (max cardinality first) with scipy."""
    if not pairs or n == 0 or m == 0:
        return []
    costs = [c for c, _, _ in pairs]
    lo, hi = min(costs), max(costs)
    big = (hi - lo + 1.0) * (min(n, m) + 1)
    mat = np.full((n, m), big)
    adm = np.zeros((n, m), bool)
    for c, d, t in pairs:
        mat[d, t] = c - lo
        adm[d, t] = True
    r, c = linear_sum_assignment(mat)
    return [(int(a), int(b)) for a, b in zip(r, c, strict=True) if adm[a, b]]


@dataclass
class Params:
    P0: np.ndarray  # [C, 11, 11]
    Q: np.ndarray  # [C, 11, 11]
    R: np.ndarray  # [C, 9, 9]
    obs_mask: np.ndarray  # [9]
    threshold: float
    centre_gate: np.ndarray  # [C]
    max_age: int
    min_hits: int
    min_score: float


@dataclass
class FrameResult:
    tracks: dict = field(default_factory=dict)  # id -> dict(slot, x, P, label, score, reported, det)
    overflow: int = 0


class NumpyTracker:
    """Per-scene PT-2020 tracker with a static number of slots (lowest free slot first)."""

    def __init__(self, params: Params, capacity: int, distance="mahalanobis", matcher="greedy",
                 birth_mode=None):
        assert birth_mode in (None, "gate", "paper")
        self.birth_mode = birth_mode
        self.p = params
        self.capacity = capacity
        self.distance = distance
        self.matcher = matcher
        self.rows = [r for r in range(9) if params.obs_mask[r] > 0.5]
        self.A = transition()
        self.H = observation(self.rows)
        self.tracks: list[Track] = []
        self.next_id = 0
        self.frame_count = 0

    def _cost(self, trk: Track, prev_xy, obs):
        if self.distance == "mahalanobis":
            R = self.p.R[trk.label][np.ix_(self.rows, self.rows)]
            S = trk.innovation_cov(self.H, R)
            diff = np.array([obs[r] for r in self.rows]) - self.H @ trk.x
            diff[self.rows.index(3)] = yaw_diff_mod_pi(obs[3], trk.x[3])
            return math.sqrt(diff @ np.linalg.solve(S, diff))
        if self.distance == "centre":
            vel = [obs[r] if r in self.rows else 0.0 for r in (7, 8)]
            dx = obs[0] - vel[0] - prev_xy[0]
            dy = obs[1] - vel[1] - prev_xy[1]
            return math.hypot(dx, dy)
        if self.distance == "dist3d":  # AB3DMOT's dist_3d: the predicted centre against the detection's
            return math.dist(obs[:3], trk.x[:3])
        raise ValueError(self.distance)

    def _gate(self, trk: Track):
        if self.distance == "centre":
            return self.p.centre_gate[trk.label]
        return self.p.threshold

    def step(self, box, vel, score, label, valid, frame_valid=True, birth_prob=None) -> FrameResult:
        res = FrameResult()
        if not frame_valid:
            return res
        p = self.p
        obs_all = np.concatenate([box, vel], axis=-1).astype(float)
        active = [i for i in range(len(score)) if valid[i] and score[i] >= p.min_score]
        prev = {}
        for trk in self.tracks:
            prev[trk.id] = trk.x[:2].copy()
            trk.predict(self.A, p.Q[trk.label])
        pairs = []
        for d in active:
            for ti, trk in enumerate(self.tracks):
                if int(label[d]) != trk.label:
                    continue
                c = self._cost(trk, prev[trk.id], obs_all[d])
                if c < self._gate(trk):
                    pairs.append((c, d, trk.slot, ti))
        by_slot = [(c, d, s) for c, d, s, _ in pairs]
        if self.matcher == "greedy":
            matches = greedy(by_slot)
        else:
            matches = hungarian(by_slot, len(score), self.capacity)
        slot_to_track = {t.slot: t for t in self.tracks}
        matched_dets, det_of = set(), {}
        for d, s in matches:
            trk = slot_to_track[s]
            R = p.R[trk.label][np.ix_(self.rows, self.rows)]
            trk.update(obs_all[d], self.H, R, self.rows)
            trk.score = float(score[d])
            matched_dets.add(d)
            det_of[trk.id] = d
        self.tracks = [t for t in self.tracks if t.time_since_update < p.max_age]
        for d in active:
            if d in matched_dets:
                continue
            if self.birth_mode is not None and not birth_prob[d] > 0.5:
                continue  # refused by the birth decision: no track, and no slot requested
            used = {t.slot for t in self.tracks}
            free = [s for s in range(self.capacity) if s not in used]
            if not free:
                res.overflow += 1
                continue
            trk = Track(obs_all[d], label[d], score[d], p.P0[int(label[d])], self.rows, self.next_id, free[0])
            self.next_id += 1
            trk.confirmed = self.birth_mode == "paper"
            self.tracks.append(trk)
            det_of[trk.id] = d
        for trk in self.tracks:
            rep = trk.time_since_update < p.max_age and (
                trk.hits >= p.min_hits or self.frame_count < p.min_hits or trk.confirmed
            )
            res.tracks[trk.id] = dict(
                slot=trk.slot,
                x=trk.x.copy(),
                P=trk.P.copy(),
                label=trk.label,
                score=trk.score,
                reported=rep,
                det=det_of.get(trk.id, -1),
            )
        self.frame_count += 1
        return res


def track_scene(params: Params, scene: dict, capacity: int, distance="mahalanobis", matcher="greedy",
                birth_mode=None):
    """Run the oracle over one scene dict of NumPy arrays (box [T,N,7], vel, score, label, valid,
    frame_valid [T]; with ``birth_mode`` also birth_prob [T,N]); returns a list of FrameResult."""
    trk = NumpyTracker(params, capacity, distance, matcher, birth_mode)
    return [
        trk.step(
            scene["box"][t],
            scene["vel"][t],
            scene["score"][t],
            scene["label"][t],
            scene["valid"][t],
            bool(scene["frame_valid"][t]),
            None if birth_mode is None else scene["birth_prob"][t],
        )
        for t in range(len(scene["frame_valid"]))
    ]
