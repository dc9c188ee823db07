"""Synthetic nuScenes-like world: road layout, agents and their motion (host-side NumPy).

One scene is ~20 s at 2 Hz: the ego drives along a main road that meets a crossing road. Vehicles
queue in lanes with shared stop-and-go speed profiles and turn into the crossing road; motorcycles and
bicycles ride a bike lane with sharp turns or stand in racks; pedestrians walk in groups with heading
changes, cross the road, or stand; cars, trucks and trailers park at the kerb and in lots. Visibility
combines a geometric ray-shadow test against nearer agents with random occlusion episodes
(buildings, vegetation), and a LiDAR point count follows from size, range and visibility.

Everything is reproducible from ``np.random.default_rng([seed, split_id, scene_index])``. The
scene is built in a local road frame (x along the main road) and placed at a map-like global offset.
The detector model (``synthetic_detector``) reads the returned ``SceneTruth``.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

from mmot_jax.classes import NUSCENES_CLASS_RANGE, NUSCENES_CLASSES
from mmot_jax.data.synthetic_config import WorldConfig
from mmot_jax.geometry import wrap_angle_np

# Each split is its own seed stream; "tune" (held-out hyperparameter tuning) was added after the
# others with the next id, so train / val / test are generated exactly as before it existed.
SPLIT_IDS: dict[str, int] = {"train": 0, "val": 1, "test": 2, "tune": 3}
MAX_SCENES_PER_SPLIT = 10_000  # keeps timestamps of different splits apart


@dataclasses.dataclass(frozen=True)
class SceneTruth:
    """Ground truth of one generated scene (global coordinates). A agents, T frames."""

    token: str  # scene token
    index: int  # scene index within the split
    frame_tokens: tuple[str, ...]  # [T] sample tokens
    timestamps: np.ndarray  # [T] int64 microseconds
    ego: np.ndarray  # [T, 3] ego translation (global)
    ego_yaw: np.ndarray  # [T] ego heading (global)
    box: np.ndarray  # [A, T, 7] x, y, z (centre), yaw, l, w, h (global)
    vel: np.ndarray  # [A, T, 2] m/s (global)
    label: np.ndarray  # [A] int32 index into NUSCENES_CLASSES
    visibility: np.ndarray  # [A, T] in [0, 1]
    num_pts: np.ndarray  # [A, T] int LiDAR points
    annotated: np.ndarray  # [A, T] bool: within the annotation range (written to gt.json)
    ego_range: np.ndarray  # [A, T] BEV distance to the ego

    @property
    def num_frames(self) -> int:
        return len(self.frame_tokens)

    def tracking_ids(self, split: str) -> list[str]:
        """[A] tracking ids, unique across the split."""
        return [f"{split}-{self.index:04d}-{a:04d}" for a in range(len(self.label))]


def scene_rng(seed: int, split: str, scene_index: int) -> np.random.Generator:
    """The generator of one scene: independent of every other scene and of the split sizes."""
    return np.random.default_rng([seed, SPLIT_IDS[split], scene_index])


def make_token(*parts: object) -> str:
    """A nuScenes-style 32-hex token, deterministic in ``parts``."""
    return hashlib.md5("/".join(str(p) for p in ("mmot-world", *parts)).encode()).hexdigest()


def speed_profile(t, v0, accel, stop_centre, stop_half, decel, vmax):
    """Stop-and-go speed profiles.

    Args:
      t: [K] seconds. v0, accel, stop_centre, stop_half, decel: [A] (stop_centre = inf: no stop).
      vmax: scalar upper speed.
    Returns:
      [A, K] speed (m/s): cruise v0 + accel * t, braking to zero around stop_centre with ramps of
      v0 / decel seconds either side of a standstill of 2 * stop_half seconds.
    """
    v = np.clip(v0[:, None] + accel[:, None] * t[None], 0.0, vmax)
    ramp = np.maximum(v0 / decel, 1e-3)[:, None]
    with np.errstate(invalid="ignore"):
        dip = np.clip((np.abs(t[None] - stop_centre[:, None]) - stop_half[:, None]) / ramp, 0.0, 1.0)
    return v * np.nan_to_num(dip, nan=1.0)


def heading_events(t, h0, event_t, event_delta, event_dur):
    """Heading with smooth turn events.

    Args:
      t: [K]. h0: [A]. event_t, event_delta, event_dur: [A, E] (delta 0 = no event).
    Returns:
      [A, K] heading = h0 + sum_e delta_e * smoothstep((t - t_e) / dur_e).
    """
    u = np.clip((t[None, None] - event_t[..., None]) / np.maximum(event_dur, 1e-3)[..., None], 0.0, 1.0)
    return h0[:, None] + np.sum(event_delta[..., None] * u * u * (3.0 - 2.0 * u), axis=1)


def integrate(speed, heading, x0, y0, dt):
    """Positions [A, K] from speed and heading [A, K] (forward Euler, x(0) = x0)."""
    step_x = speed * np.cos(heading) * dt
    step_y = speed * np.sin(heading) * dt
    zeros = np.zeros((speed.shape[0], 1))
    x = x0[:, None] + np.cumsum(np.concatenate([zeros, step_x[:, :-1]], 1), 1)
    y = y0[:, None] + np.cumsum(np.concatenate([zeros, step_y[:, :-1]], 1), 1)
    return x, y


def turn_at_distance(t, speed, dt, distance, delta, radius):
    """Turn events that start when an agent has travelled ``distance`` (inf: never).

    Returns event_t, event_delta, event_dur: [A, 1].
    """
    s = np.cumsum(speed, axis=1) * dt
    reached = s >= distance[:, None]
    k = np.argmax(reached, axis=1)
    happens = reached.any(axis=1) & np.isfinite(distance)
    v_at = np.maximum(speed[np.arange(len(k)), k], 1.0)
    event_t = np.where(happens, t[k], np.inf)
    return event_t[:, None], np.where(happens, delta, 0.0)[:, None], (radius * np.abs(delta) / v_at)[:, None]


@dataclasses.dataclass
class _Agents:
    """Agents of one behaviour on the substep grid (local road frame)."""

    x: np.ndarray  # [n, K]
    y: np.ndarray  # [n, K]
    yaw: np.ndarray  # [n, K]
    size: np.ndarray  # [n, 3] l, w, h
    label: np.ndarray  # [n]


def sample_sizes(rng, cfg: WorldConfig, labels: np.ndarray) -> np.ndarray:
    mean = np.array([cfg.classes.size_mean[NUSCENES_CLASSES[c]] for c in labels]).reshape(-1, 3)
    std = np.array([cfg.classes.size_std[NUSCENES_CLASSES[c]] for c in labels]).reshape(-1, 3)
    lo, hi = cfg.classes.size_clip
    return np.clip(mean + std * rng.standard_normal(mean.shape), lo * mean, hi * mean)


def _uniform(rng, bounds, n):
    return rng.uniform(bounds[0], bounds[1], n)


def _queue(rng, cfg, labels, sizes, start, gap):
    """Along-lane centre positions of a queue starting at ``start`` (random order already)."""
    gaps = _uniform(rng, gap, len(labels))
    lengths = sizes[:, 0]
    offsets = np.cumsum(gaps + lengths) - lengths / 2
    return start + offsets


def _lane_profile(rng, cfg: WorldConfig, n: int, t: np.ndarray) -> np.ndarray:
    m = cfg.motion
    stops = rng.random(n) < m.stop_prob
    centre = np.where(stops, rng.uniform(t[0], t[-1], n), np.inf)
    return speed_profile(
        t, _uniform(rng, m.lane_speed, n), _uniform(rng, m.lane_accel, n), centre,
        0.5 * _uniform(rng, m.stop_duration, n), _uniform(rng, m.decel, n), m.lane_speed[1],
    )


def _lanes(rng, cfg, t, dt, labels, lanes, profiles, reserved):
    """Queued vehicles on the given lanes; a lane's queue shares one speed profile.

    Args:
      lanes: list of (x0, y0, heading, along_start, junction) in the local road frame: position =
        (x0, y0) + along * (cos heading, sin heading); the queue begins at along_start and vehicles
        may turn at along = junction.
      profiles: [L, K] speed profile per lane.
      reserved: (lane index, along coordinate, half length) kept free for the ego, or None.
    Returns:
      _Agents.
    """
    m = cfg.motion
    lane_of = rng.integers(0, len(lanes), len(labels))
    sizes = sample_sizes(rng, cfg, labels)
    parts, keep = [], []
    for li, (lx, ly, lh, along_start, junction) in enumerate(lanes):
        idx = np.flatnonzero(lane_of == li)
        if len(idx) == 0:
            continue
        along = _queue(rng, cfg, labels[idx], sizes[idx], along_start, m.queue_gap)
        ok = np.ones(len(idx), bool)
        if reserved is not None and reserved[0] == li:
            ok = np.abs(along - reserved[1]) > sizes[idx, 0] / 2 + reserved[2] + m.queue_gap[0]
        speed = np.repeat(profiles[li][None], len(idx), 0)
        turns = rng.random(len(idx)) < m.turn_prob
        dist = np.where(turns & (junction - along > 0), junction - along, np.inf)
        delta = rng.choice([-np.pi / 2, np.pi / 2], len(idx))
        ev = turn_at_distance(t, speed, dt, dist, delta, _uniform(rng, m.turn_radius, len(idx)))
        heading = heading_events(t, np.full(len(idx), lh), *ev)
        x, y = integrate(speed, heading, lx + along * np.cos(lh), ly + along * np.sin(lh), dt)
        parts.append((x[ok], y[ok], heading[ok]))
        keep.append(idx[ok])
    if not keep:
        return _no_agents(len(t))
    keep = np.concatenate(keep)
    x, y, h = (np.concatenate(p) for p in zip(*parts, strict=True))
    return _Agents(x, y, h, sizes[keep], labels[keep])


def _no_agents(k: int) -> _Agents:
    empty = np.zeros((0, k))
    return _Agents(empty, empty, empty, np.zeros((0, 3)), np.zeros(0, np.int32))


def _static(x, y, yaw, sizes, labels, k):
    return _Agents(np.repeat(x[:, None], k, 1), np.repeat(y[:, None], k, 1),
                   np.repeat(yaw[:, None], k, 1), sizes, labels)


def _parked(rng, cfg, labels, span, kerb, k):
    """Kerb rows either side (facing the traffic direction of that side)."""
    if len(labels) == 0:
        return _no_agents(k)
    sizes = sample_sizes(rng, cfg, labels)
    side = rng.choice([-1.0, 1.0], len(labels))
    x = np.zeros(len(labels))
    for s in (-1.0, 1.0):
        idx = np.flatnonzero(side == s)
        x[idx] = _queue(rng, cfg, labels[idx], sizes[idx], span[0], (0.8, 14.0))
    yaw = np.where(side < 0, 0.0, np.pi)
    return _static(x, side * kerb, yaw, sizes, labels, k)


def _lot(rng, cfg, labels, span, k):
    """Parking-lot slots (no two agents share one), vehicles perpendicular to the road."""
    if len(labels) == 0:
        return _no_agents(k)
    lay = cfg.layout
    sizes = sample_sizes(rng, cfg, labels)
    along = np.arange(span[0], span[1], lay.lot_slot_pitch)
    depth = np.arange(lay.lot_depth[0], lay.lot_depth[1], lay.lot_row_pitch)
    slots = np.stack(np.meshgrid(along, np.concatenate([depth, -depth])), -1).reshape(-1, 2)
    n = min(len(labels), len(slots))
    pick = rng.choice(len(slots), n, replace=False)
    yaw = rng.choice([-np.pi / 2, np.pi / 2], n) + lay.lot_yaw_std * rng.standard_normal(n)
    return _static(slots[pick, 0], slots[pick, 1], yaw, sizes[:n], labels[:n], k)


def _racks(rng, cfg, labels, span, sidewalk, k):
    """Clusters of parked two-wheelers on the sidewalk, side by side."""
    if len(labels) == 0:
        return _no_agents(k)
    m = cfg.motion
    n = len(labels)
    sizes = sample_sizes(rng, cfg, labels)
    cluster = np.cumsum(rng.random(n) < m.rack_new_prob)
    centre_x = rng.uniform(span[0], span[1], cluster.max() + 1)[cluster]
    side = rng.choice([-1.0, 1.0], cluster.max() + 1)[cluster]
    rank = np.arange(n) - np.searchsorted(cluster, cluster)
    x = centre_x + rank * _uniform(rng, m.rack_spacing, n)
    yaw = side * np.pi / 2 + m.rack_yaw_std * rng.standard_normal(n)
    return _static(x, side * sidewalk, yaw, sizes, labels, k)


def _bikes(rng, cfg, t, dt, labels, span, bike_y):
    """Two-wheelers in the bike lanes with sharp turns."""
    if len(labels) == 0:
        return _no_agents(len(t))
    m = cfg.motion
    n = len(labels)
    sizes = sample_sizes(rng, cfg, labels)
    moto = labels == NUSCENES_CLASSES.index("motorcycle")
    v0 = np.where(moto, _uniform(rng, m.moto_speed, n), _uniform(rng, m.bike_speed, n))
    stops = rng.random(n) < m.stop_prob
    speed = speed_profile(t, v0, _uniform(rng, m.lane_accel, n),
                          np.where(stops, rng.uniform(t[0], t[-1], n), np.inf),
                          0.5 * _uniform(rng, m.stop_duration, n), _uniform(rng, m.decel, n), m.moto_speed[1])
    side = rng.choice([-1.0, 1.0], n)
    h0 = np.where(side < 0, 0.0, np.pi)
    sharp = rng.random(n) < m.sharp_turn_prob
    delta = rng.choice([-1.0, 1.0], n) * _uniform(rng, m.sharp_turn_angle, n)
    dist = np.where(sharp, rng.uniform(0.0, np.maximum(v0 * t[-1], 1.0)), np.inf)
    ev = turn_at_distance(t, speed, dt, dist, delta, _uniform(rng, m.sharp_turn_radius, n))
    heading = heading_events(t, h0, *ev)
    x, y = integrate(speed, heading, rng.uniform(span[0], span[1], n), side * bike_y, dt)
    return _Agents(x, y, heading, sizes, labels)


def _pedestrians(rng, cfg, t, dt, n, span, sidewalk, road_half, x_int, crossing):  # noqa: PLR0913
    """Pedestrian groups: sidewalk walkers/standers, or groups crossing the road."""
    m = cfg.motion
    label = NUSCENES_CLASSES.index("pedestrian")
    members = []
    while sum(members) < n:
        members.append(min(1 + rng.poisson(m.group_size_mean), m.group_size_max))
    g = len(members)
    side = rng.choice([-1.0, 1.0], g)
    if crossing:
        at_walk = rng.random(g) < m.crosswalk_prob
        half = cfg.layout.crosswalk_half_width
        gx = np.where(at_walk, x_int + rng.uniform(-half, half, g), rng.uniform(span[0], span[1], g))
        gy = side * (road_half + cfg.layout.parking_offset)
        h0 = -side * np.pi / 2
        v0 = _uniform(rng, m.walk_speed, g)
        delay = _uniform(rng, m.crossing_delay, g)
        speed = v0[:, None] * np.clip(t[None] - delay[:, None], 0.0, 1.0)
        n_ev, turn_rate = 1, m.walk_turns * m.crossing_turn_factor
    else:
        gx = rng.uniform(span[0], span[1], g)
        jitter = cfg.layout.sidewalk_jitter
        gy = side * (sidewalk + rng.uniform(-jitter, jitter, g))
        standing = rng.random(g) < m.standing_prob
        h0 = np.where(standing, rng.uniform(-np.pi, np.pi, g), rng.choice([0.0, np.pi], g))
        speed = np.repeat(np.where(standing, 0.0, _uniform(rng, m.walk_speed, g))[:, None], len(t), 1)
        n_ev, turn_rate = m.walk_turn_slots, m.walk_turns
    ev_t = rng.uniform(t[0], t[-1], (g, n_ev))
    ev_on = rng.random((g, n_ev)) < turn_rate / n_ev
    ev_delta = ev_on * rng.choice([-1.0, 1.0], (g, n_ev)) * _uniform(rng, m.walk_turn_angle, (g, n_ev))
    heading = heading_events(t, h0, ev_t, ev_delta, _uniform(rng, m.walk_turn_duration, (g, n_ev)))
    gxs, gys = integrate(speed, heading, gx, gy, dt)
    group = np.repeat(np.arange(g), members)[:n]
    rank = np.arange(n) - np.searchsorted(group, group)
    count = np.array(members)[group]
    lateral = (rank - (count - 1) / 2) * _uniform(rng, m.group_spacing, n)
    forward = m.group_forward_std * rng.standard_normal(n)
    h = heading[group]
    x = gxs[group] + forward[:, None] * np.cos(h) - lateral[:, None] * np.sin(h)
    y = gys[group] + forward[:, None] * np.sin(h) + lateral[:, None] * np.cos(h)
    yaw = h + m.group_yaw_std * rng.standard_normal(n)[:, None]
    labels = np.full(n, label, np.int32)
    return _Agents(x, y, yaw, sample_sizes(rng, cfg, labels), labels)


def _occlusion(cfg, x, y, yaw, size, label, ego_xy):
    """Geometric visibility [A, T] of each agent from the roof LiDAR.

    An occluder i nearer than j hides the angular share it covers of j, up to the height of its
    shadow at j's range (the ray from the sensor over i's top: a low car hides less of what stands
    far behind it), times i's class opacity (LiDAR passes car windows, bicycle frames); visibility =
    1 - the largest hidden share over occluders.
    """
    occ = cfg.occlusion
    dx, dy = x - ego_xy[None, :, 0], y - ego_xy[None, :, 1]
    r = np.maximum(np.hypot(dx, dy), cfg.detector.min_range)
    az = np.arctan2(dy, dx)
    across = size[:, 0, None] * np.abs(np.sin(yaw - az)) + size[:, 1, None] * np.abs(np.cos(yaw - az))
    half = np.arctan(0.5 * across / r)  # [A, T]
    # pairwise (occluder i, occluded j) per frame: [A, A, T]
    d_az = wrap_angle_np(az[:, None] - az[None, :])
    lo = np.maximum(d_az - half[:, None], -half[None, :])
    hi = np.minimum(d_az + half[:, None], half[None, :])
    share = np.clip(hi - lo, 0.0, None) / np.maximum(2 * half[None, :], 1e-6)
    nearer = r[:, None] < r[None, :] - occ.min_depth_gap
    h_sensor = occ.sensor_height
    shadow = h_sensor + (size[:, None, 2, None] - h_sensor) * r[None, :] / r[:, None]
    height_share = np.clip(shadow / size[None, :, 2, None], 0.0, 1.0)
    opacity = np.array([occ.opacity[NUSCENES_CLASSES[c]] for c in label])[:, None, None]
    hidden = np.where(nearer, np.minimum(share, 1.0) * height_share * opacity, 0.0)
    return 1.0 - hidden.max(axis=0) if len(x) else np.ones_like(x)


def _episodes(rng, cfg, a, t):
    """Random occlusion episodes (buildings, vegetation): visibility factor [A, T]."""
    occ = cfg.occlusion
    vis = np.ones((a, t))
    count = rng.poisson(occ.episode_rate * t / 40.0, a)
    agent = np.repeat(np.arange(a), count)
    start = rng.integers(0, t, len(agent))
    length = rng.integers(occ.episode_frames[0], occ.episode_frames[1] + 1, len(agent))
    level = np.where(rng.random(len(agent)) < occ.full_prob, 0.0,
                     _uniform(rng, occ.partial_visibility, len(agent)))
    frames = np.arange(t)
    inside = (frames[None] >= start[:, None]) & (frames[None] < (start + length)[:, None])
    rows, cols = np.nonzero(inside)
    np.minimum.at(vis, (agent[rows], cols), level[rows])
    return vis


def _counts(rng, cfg: WorldConfig) -> dict[tuple[str, str], int]:
    out = {}
    for name in NUSCENES_CLASSES:
        for behaviour, frac in cfg.classes.behaviour[name].items():
            out[(name, behaviour)] = int(rng.poisson(cfg.classes.count[name] * frac * cfg.density_scale))
    return out


def _labels_for(counts, behaviours, rng):
    labels = [np.full(n, NUSCENES_CLASSES.index(c), np.int32)
              for (c, b), n in counts.items() if b in behaviours]
    labels = np.concatenate(labels) if labels else np.zeros(0, np.int32)
    return rng.permutation(labels)


def generate_scene(cfg: WorldConfig, seed: int, split: str, index: int) -> SceneTruth:
    """Generate one scene's ground truth.

    Args:
      cfg: world parameters. seed: world seed. split: train | val | test. index: scene index.
    Returns:
      SceneTruth with A agents that are annotated in at least one frame.
    """
    rng = scene_rng(seed, split, index)
    lay, mo = cfg.layout, cfg.motion
    T = cfg.frames
    dt_frame = mo.frame_interval_us * 1e-6
    dt = dt_frame / mo.substeps
    t = np.arange((T - 1) * mo.substeps + 1) * dt
    road_half = lay.lanes_per_direction * lay.lane_width
    counts = _counts(rng, cfg)
    w = lay.lane_width
    n_lanes = lay.lanes_per_direction
    # Main-road lanes: +x at y < 0 (index 2k), -x at y > 0 (2k + 1); the ego drives lane 0 as part
    # of that lane's queue, so they share one speed profile.
    main_profiles = _lane_profile(rng, cfg, 2 * n_lanes, t)
    ego_x = integrate(main_profiles[:1], np.zeros((1, len(t))), np.zeros(1), np.zeros(1), dt)[0][0]
    span = (ego_x.min() - lay.span_margin, ego_x.max() + lay.span_margin)
    x_int = rng.uniform(ego_x.min() + lay.junction_window[0], ego_x.max() + lay.junction_window[1])
    main, cross = [], []
    for k in range(n_lanes):
        main.append((0.0, -(k + 0.5) * w, 0.0, span[0], x_int))
        main.append((0.0, (k + 0.5) * w, np.pi, -span[1], -x_int))
        cross.append((x_int + (k + 0.5) * w, 0.0, np.pi / 2, -lay.cross_half_length, 0.0))
        cross.append((x_int - (k + 0.5) * w, 0.0, -np.pi / 2, -lay.cross_half_length, 0.0))
    ego_half = cfg.classes.size_mean["car"][0] / 2
    k = len(t)
    groups = [
        _lanes(rng, cfg, t, dt, _labels_for(counts, ("lane",), rng), main, main_profiles, (0, 0.0, ego_half)),
        _lanes(rng, cfg, t, dt, _labels_for(counts, ("cross",), rng), cross,
               _lane_profile(rng, cfg, len(cross), t), None),
        _parked(rng, cfg, _labels_for(counts, ("parked",), rng), span, road_half + lay.parking_offset, k),
        _lot(rng, cfg, _labels_for(counts, ("lot",), rng), span, k),
        _racks(rng, cfg, _labels_for(counts, ("rack",), rng), span, road_half + lay.sidewalk_offset, k),
        _bikes(rng, cfg, t, dt, _labels_for(counts, ("bike",), rng), span, road_half + lay.bike_lane_offset),
    ]
    for behaviour, crossing in (("walk", False), ("crossing", True)):
        n = counts.get(("pedestrian", behaviour), 0)
        if n:
            groups.append(_pedestrians(rng, cfg, t, dt, n, span, road_half + lay.sidewalk_offset,
                                       road_half, x_int, crossing))
    x = np.concatenate([g.x for g in groups])
    y = np.concatenate([g.y for g in groups])
    yaw = np.concatenate([g.yaw for g in groups])
    size = np.concatenate([g.size for g in groups]).reshape(-1, 3)
    label = np.concatenate([g.label for g in groups]).astype(np.int32)

    # velocities by central differences on the substep grid, then sample the keyframes
    frames = np.arange(T) * mo.substeps
    vx = np.gradient(x, dt, axis=1)[:, frames] if k > 1 else np.zeros((len(x), T))
    vy = np.gradient(y, dt, axis=1)[:, frames] if k > 1 else np.zeros((len(x), T))
    ego_x = ego_x[frames]
    x, y, yaw = x[:, frames], y[:, frames], yaw[:, frames]
    ped = label == NUSCENES_CLASSES.index("pedestrian")
    x = x + ped[:, None] * mo.wobble_std * rng.standard_normal(x.shape)
    y = y + ped[:, None] * mo.wobble_std * rng.standard_normal(y.shape)
    still = (np.hypot(vx, vy) < 0.2) & ped[:, None]
    yaw = yaw + still * np.cumsum(mo.standing_yaw_std * rng.standard_normal(yaw.shape), 1)
    ego_xy = np.stack([ego_x, np.full(T, -0.5 * w)], -1)

    ego_range = np.hypot(x - ego_xy[None, :, 0], y - ego_xy[None, :, 1])
    near = (ego_range <= cfg.detector.annotation_range).any(1)
    x, y, yaw, size, label, vx, vy = x[near], y[near], yaw[near], size[near], label[near], vx[near], vy[near]
    ego_range = ego_range[near]
    vis = _occlusion(cfg, x, y, yaw, size, label, ego_xy) * _episodes(rng, cfg, len(x), T)
    area = size[:, 0:1] * size[:, 2:3] + size[:, 1:2] * size[:, 2:3]
    r = np.maximum(ego_range, cfg.detector.min_range)
    num_pts = rng.poisson(cfg.detector.lidar_density * area * vis / r**2)

    # place the scene in the map: rotation phi, offset origin, gently sloping ground
    phi = rng.uniform(-np.pi, np.pi)
    origin = rng.uniform(*lay.origin_range, 2)
    z0 = rng.uniform(*lay.ground_z)
    grade = rng.uniform(-lay.ground_grade, lay.ground_grade)
    c, s = np.cos(phi), np.sin(phi)

    def to_global(px, py):
        return origin[0] + c * px - s * py, origin[1] + s * px + c * py

    gx, gy = to_global(x, y)
    gz = z0 + grade * x + size[:, 2:3] / 2
    lwh = [np.broadcast_to(size[:, i : i + 1], gx.shape) for i in range(3)]
    box = np.stack([gx, gy, gz, wrap_angle_np(yaw + phi), *lwh], -1)
    vel = np.stack([c * vx - s * vy, s * vx + c * vy], -1)
    ex, ey = to_global(ego_xy[:, 0], ego_xy[:, 1])
    ego = np.stack([ex, ey, z0 + grade * ego_xy[:, 0]], -1)
    token = make_token(seed, split, index)
    base_us = mo.first_timestamp_us + (SPLIT_IDS[split] * MAX_SCENES_PER_SPLIT + index) * mo.scene_spacing_us
    return SceneTruth(
        token=token, index=index,
        frame_tokens=tuple(make_token(seed, split, index, f) for f in range(T)),
        timestamps=base_us + np.arange(T, dtype=np.int64) * mo.frame_interval_us,
        ego=ego, ego_yaw=np.full(T, wrap_angle_np(phi)), box=box, vel=vel, label=label,
        visibility=vis, num_pts=num_pts.astype(np.int64),
        annotated=ego_range <= cfg.detector.annotation_range, ego_range=ego_range,
    )


def class_range_array(classes: tuple[str, ...] = NUSCENES_CLASSES) -> np.ndarray:
    """[C] tracking-eval class ranges in class-index order."""
    return np.array([NUSCENES_CLASS_RANGE[c] for c in classes])
