"""CenterPoint-like detector model and feature latents for the synthetic world (host-side NumPy).

Per detection the model draws a box with per-class noise (PT-2020 R scaled by ``r_scale``, growing
with range and occlusion, AR(1)-correlated over an object's frames), occasional pi yaw flips, a
detector velocity with CenterPoint-level error, and a score that rises with the LiDAR point count and
falls with the box error. False positives: low-score clutter, persistent ghosts (poles, bushes: the
case a learned track initialisation should reject), near-duplicates next to true detections, and class
confusion (truck<->car, bicycle<->motorcycle). No score threshold is applied.

Feature latents (what ``features.FeatureSource`` expands to F3D / F2D):
  identity_t = sqrt(rho) * prototype[class] + sqrt(1 - rho) * d_t,  d_t AR(1) per object with the
  class's persistence (pedestrians drift fastest), |identity| ~ 1;
  latent = identity_t + nuisance (norm grows with range/occlusion; 2D also with small size)
           + objectness * shift * u   (objectness +1 real object, -1 false positive; u a fixed unit
           direction), so false positives are separable only statistically.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mmot_jax.classes import NUSCENES_CLASSES
from mmot_jax.data.synthetic import SceneTruth, class_range_array, sample_sizes
from mmot_jax.data.synthetic_config import PT2020_R_STD, WorldConfig
from mmot_jax.geometry import wrap_angle_np

# Detection kinds (diagnostics stored beside the latents; never an input of the tracker).
KIND_TRUE = 0  # a detection of a real object with its own class
KIND_CONFUSED = 1  # a real object detected with the confused class
KIND_DUPLICATE = 2  # a near-duplicate box next to a true detection
KIND_GHOST = 3  # a persistent false positive
KIND_CLUTTER = 4  # one-frame low-score clutter
KIND_NAMES = ("true", "confused", "duplicate", "ghost", "clutter")
NO_SOURCE = -1
FEATURE_STREAM = 7_919  # rng stream id of the world-wide feature basis (prototypes, directions)
NO_CAMERA = -1


@dataclasses.dataclass(frozen=True)
class FeatureBasis:
    """World-wide latent constants (shared by all scenes and splits of one seed)."""

    prototype3d: np.ndarray  # [C, L3] unit class prototypes
    prototype2d: np.ndarray  # [C, L2]
    objectness3d: np.ndarray  # [L3] unit direction
    objectness2d: np.ndarray  # [L2]


@dataclasses.dataclass(frozen=True)
class SceneDetections:
    """Detections of one scene, sorted by (frame, score descending). D detections."""

    frame: np.ndarray  # [D] int32 frame index
    box_index: np.ndarray  # [D] int32 position in its sample's list of the detections JSON
    box: np.ndarray  # [D, 7] x, y, z, yaw, l, w, h (global)
    vel: np.ndarray  # [D, 2] m/s (global)
    score: np.ndarray  # [D]
    label: np.ndarray  # [D] int32
    kind: np.ndarray  # [D] int8 KIND_*
    source: np.ndarray  # [D] int32 agent index (true/confused/duplicate), ghost index, or NO_SOURCE
    latent3d: np.ndarray  # [D, L3] float32
    latent2d: np.ndarray  # [D, L2] float32 (zeros where no camera sees the box)
    camera: np.ndarray  # [D] int8 camera index 0..5 or NO_CAMERA
    range: np.ndarray  # [D] BEV distance to the ego
    visibility: np.ndarray  # [D] visibility of the source object (1 for false positives)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def feature_basis(cfg: WorldConfig, seed: int) -> FeatureBasis:
    """The seed's class prototypes and objectness directions."""
    rng = np.random.default_rng([seed, FEATURE_STREAM])
    c, lat = len(NUSCENES_CLASSES), cfg.latent
    return FeatureBasis(
        prototype3d=_unit(rng.standard_normal((c, lat.dim3d))),
        prototype2d=_unit(rng.standard_normal((c, lat.dim2d))),
        objectness3d=_unit(rng.standard_normal(lat.dim3d)),
        objectness2d=_unit(rng.standard_normal(lat.dim2d)),
    )


def _table(mapping, labels) -> np.ndarray:
    return np.array([mapping[NUSCENES_CLASSES[c]] for c in labels], dtype=np.float64)


def noise_factor(cfg: WorldConfig, label: np.ndarray, rng_bev: np.ndarray, visibility: np.ndarray):
    """Multiplier of every box/velocity noise std: grows with range and occlusion. Shapes broadcast."""
    det = cfg.detector
    rel = np.minimum(rng_bev / class_range_array()[label], 1.5)
    return (det.noise_range_gain[0] + det.noise_range_gain[1] * rel) * (
        1.0 + det.noise_occlusion_gain * (1.0 - visibility))


def base_noise_std(cfg: WorldConfig, label: np.ndarray) -> np.ndarray:
    """[..., 9] per-detection noise std before ``noise_factor``: x, y, z, yaw (non-flip), l, w, h, vx, vy."""
    det = cfg.detector
    r = np.array([PT2020_R_STD[NUSCENES_CLASSES[c]] for c in np.ravel(label)]).reshape(*np.shape(label), 7)
    std = det.r_scale * r
    std[..., 3] = _table(det.yaw_std, np.ravel(label)).reshape(np.shape(label))
    vel = _table(det.vel_std, np.ravel(label)).reshape(*np.shape(label), 1)
    return np.concatenate([std, vel, vel], -1)


def detection_prob(cfg: WorldConfig, label: np.ndarray, num_pts: np.ndarray) -> np.ndarray:
    """Probability that the detector finds an object with ``num_pts`` LiDAR points (shapes broadcast)."""
    det = cfg.detector
    lab = np.asarray(label)
    p_max = _table(det.p_max, lab.ravel()).reshape(lab.shape)
    scale = _table(det.pts_scale, lab.ravel()).reshape(lab.shape)
    return p_max * (1.0 - np.exp(-np.asarray(num_pts) / scale))


def flip_prob(cfg: WorldConfig, label: np.ndarray) -> np.ndarray:
    """Per-class pi-flip rate: total yaw variance = r_scale^2 * R_yaw (PT-2020)."""
    det = cfg.detector
    r_yaw = np.array([PT2020_R_STD[NUSCENES_CLASSES[c]][3] for c in np.ravel(label)]).reshape(np.shape(label))
    yaw = _table(det.yaw_std, np.ravel(label)).reshape(np.shape(label))
    return np.clip(((det.r_scale * r_yaw) ** 2 - yaw**2) / np.pi**2, 0.0, 1.0)


def _ar1(rng, shape, rho):
    """Stationary unit-variance AR(1) noise along axis 1 of ``shape`` ([A, T, ...])."""
    out = rng.standard_normal(shape)
    rho = np.broadcast_to(np.asarray(rho, np.float64).reshape(-1, *([1] * (len(shape) - 2))),
                          (shape[0], *shape[2:]))
    keep = np.sqrt(1.0 - rho**2)
    for t in range(1, shape[1]):
        out[:, t] = rho * out[:, t - 1] + keep * out[:, t]
    return out


def _identities(rng, cfg, basis, labels, frames):
    """Drifting identities [A, T, L3], [A, T, L2] of persistent entities."""
    lat = cfg.latent
    a = len(labels)
    persist = _table(lat.persistence, labels)
    rho_c = np.sqrt(lat.class_similarity)
    rest = np.sqrt(1.0 - lat.class_similarity)
    d3 = _ar1(rng, (a, frames, lat.dim3d), persist) / np.sqrt(lat.dim3d)
    d2 = _ar1(rng, (a, frames, lat.dim2d), persist) / np.sqrt(lat.dim2d)
    return (rho_c * basis.prototype3d[labels][:, None] + rest * d3,
            rho_c * basis.prototype2d[labels][:, None] + rest * d2)


def camera_index(cfg: WorldConfig, rel_azimuth: np.ndarray) -> np.ndarray:
    """Camera seeing azimuth ``rel_azimuth`` (rad, ego frame, +left): k covers -k * 360/K deg."""
    k = cfg.latent.camera_count
    sector = 2 * np.pi / k
    return (np.round(-rel_azimuth / sector).astype(np.int64) % k).astype(np.int8)


def _latents(rng, cfg, basis, ident3, ident2, labels, rng_bev, vis, size, objectness, extra):
    """Per-detection latents from identities [D, L] and nuisance/objectness ([D] arrays)."""
    lat = cfg.latent
    rel = rng_bev / class_range_array()[labels]
    n3 = lat.nuisance3d[0] + lat.nuisance3d[1] * rel + lat.nuisance3d[2] * (1 - vis) + extra
    blur = rel / np.sqrt(size[:, 1] * size[:, 2])
    n2 = lat.nuisance2d[0] + lat.nuisance2d[1] * blur + lat.nuisance2d[2] * (1 - vis) + extra
    z3 = ident3 + n3[:, None] * rng.standard_normal(ident3.shape) / np.sqrt(lat.dim3d)
    z2 = ident2 + n2[:, None] * rng.standard_normal(ident2.shape) / np.sqrt(lat.dim2d)
    z3 += (objectness * lat.objectness_shift3d)[:, None] * basis.objectness3d
    z2 += (objectness * lat.objectness_shift2d)[:, None] * basis.objectness2d
    return z3, z2


def _ego_frame(truth: SceneTruth, frame: np.ndarray, xy: np.ndarray):
    """Ego-frame (forward, left) offsets of global points ``xy`` [D, 2] at ``frame`` [D]."""
    d = xy - truth.ego[frame, :2]
    c, s = np.cos(truth.ego_yaw[frame]), np.sin(truth.ego_yaw[frame])
    return c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]


def _in_grid(cfg, fwd, left):
    half = cfg.detector.detection_range
    return (np.abs(fwd) <= half) & (np.abs(left) <= half)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _false_positive_boxes(rng, cfg, truth, frame, labels, centre_xy):
    """Boxes of false positives at given centres: class-prior sizes, random yaw, ~zero velocity."""

    det = cfg.detector
    n = len(frame)
    size = sample_sizes(rng, cfg, labels)
    z = truth.ego[frame, 2] + size[:, 2] / 2 + det.fp_height_std * rng.standard_normal(n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    box = np.concatenate([centre_xy, z[:, None], yaw[:, None], size], 1)
    vel = _table(det.vel_std, labels)[:, None] * rng.standard_normal((n, 2))
    return box, vel


def detect_scene(cfg: WorldConfig, truth: SceneTruth, rng: np.random.Generator,
                 basis: FeatureBasis) -> SceneDetections:
    """Run the detector model on one scene.

    Args:
      cfg: world parameters. truth: the scene.
      rng: the scene's detector stream (``np.random.default_rng([seed, split_id, index, 1])``).
      basis: ``feature_basis(cfg, seed)`` (world-wide latent constants).
    Returns:
      SceneDetections sorted by frame then score (descending), at most max_boxes_per_sample per frame.
    """
    det, lat = cfg.detector, cfg.latent
    a, t = truth.visibility.shape
    labels = truth.label
    frames = np.broadcast_to(np.arange(t), (a, t))
    classes = list(NUSCENES_CLASSES)

    # --- true detections --------------------------------------------------------------------
    p_det = detection_prob(cfg, labels[:, None], truth.num_pts)
    fwd, left = _ego_frame(truth, frames.ravel(), truth.box[..., :2].reshape(-1, 2))
    in_grid = _in_grid(cfg, fwd, left).reshape(a, t)
    hit = in_grid & (rng.random((a, t)) < p_det)
    err = _ar1(rng, (a, t, 9), np.full(a, det.error_correlation))
    flips = rng.random((a, t)) < flip_prob(cfg, labels)[:, None]
    ident3, ident2 = _identities(rng, cfg, basis, labels, t)
    ai, ti = np.nonzero(hit)
    lab = labels[ai]
    vis = truth.visibility[ai, ti]
    r_bev = truth.ego_range[ai, ti]
    std = base_noise_std(cfg, lab) * noise_factor(cfg, lab, r_bev, vis)[:, None]
    e = err[ai, ti] * std
    gt = truth.box[ai, ti]
    box = gt.copy()
    box[:, :3] += e[:, :3]
    box[:, 3] = wrap_angle_np(gt[:, 3] + e[:, 3] + np.pi * flips[ai, ti])
    box[:, 4:7] = np.maximum(gt[:, 4:7] + e[:, 4:7], 0.1 * gt[:, 4:7])
    vel = truth.vel[ai, ti] + e[:, 7:9]
    pts = truth.num_pts[ai, ti]
    err_norm = np.hypot(err[ai, ti, 0], err[ai, ti, 1]) / np.sqrt(2.0)
    logit = (_table(det.score_bias, lab) + det.score_pts * np.log1p(pts) - det.score_error * err_norm
             + det.score_noise * rng.standard_normal(len(ai)))
    score = _sigmoid(logit)
    kind = np.full(len(ai), KIND_TRUE, np.int8)
    confuse = rng.random(len(ai)) < _table(det.confusion_prob, lab)
    out_lab = lab.copy()
    for src, dst in det.confusion_pairs.items():
        sel = confuse & (lab == classes.index(src))
        out_lab[sel] = classes.index(dst)
    kind[confuse] = KIND_CONFUSED
    size = gt[:, 4:7]
    z3, z2 = _latents(rng, cfg, basis, ident3[ai, ti], ident2[ai, ti], lab, r_bev, vis, size,
                      np.ones(len(ai)), 0.0)
    parts = [dict(frame=ti, box=box, vel=vel, score=score, label=out_lab, kind=kind, source=ai,
                  z3=z3, z2=z2, range=r_bev, visibility=vis)]

    # --- near-duplicates of true detections ---------------------------------------------------
    dup = np.flatnonzero(rng.random(len(ai)) < det.duplicate_prob)
    if len(dup):
        dbox = box[dup].copy()
        dbox[:, :2] += det.duplicate_offset * rng.standard_normal((len(dup), 2))
        dz3, dz2 = _latents(rng, cfg, basis, ident3[ai[dup], ti[dup]], ident2[ai[dup], ti[dup]], lab[dup],
                            r_bev[dup], vis[dup], size[dup], -np.ones(len(dup)), lat.duplicate_nuisance)
        parts.append(dict(frame=ti[dup], box=dbox, vel=vel[dup],
                          score=score[dup] * rng.uniform(*det.duplicate_score, len(dup)),
                          label=out_lab[dup], kind=np.full(len(dup), KIND_DUPLICATE, np.int8),
                          source=ai[dup], z3=dz3, z2=dz2, range=r_bev[dup], visibility=vis[dup]))

    # --- persistent ghosts ----------------------------------------------------------------------
    class_p = np.array([det.clutter_class[c] for c in classes])
    class_p = class_p / class_p.sum()
    g = rng.poisson(det.ghosts_per_scene * t / 40.0)
    if g:
        g_lab = rng.choice(len(classes), g, p=class_p).astype(np.int32)
        anchor = rng.integers(0, t, g)
        along = rng.uniform(-det.ghost_area[0], det.ghost_area[0], g)
        across = rng.uniform(-det.ghost_area[1], det.ghost_area[1], g)
        c, s = np.cos(truth.ego_yaw[anchor]), np.sin(truth.ego_yaw[anchor])
        g_xy = truth.ego[anchor, :2] + np.stack([c * along - s * across, s * along + c * across], 1)
        start = np.clip(anchor - rng.integers(0, det.ghost_frames[1], g), 0, t - 1)
        length = rng.integers(det.ghost_frames[0], det.ghost_frames[1] + 1, g)
        on = (np.arange(t)[None] >= start[:, None]) & (np.arange(t)[None] < (start + length)[:, None])
        on &= rng.random((g, t)) < det.ghost_detect_prob
        gi, gt_ = np.nonzero(on)
        g_ident3, g_ident2 = _identities(rng, cfg, basis, g_lab, t)
        gxy = g_xy[gi] + base_noise_std(cfg, g_lab[gi])[:, :1] * rng.standard_normal((len(gi), 2))
        fwd, left = _ego_frame(truth, gt_, gxy)
        keep = _in_grid(cfg, fwd, left)
        gi, gt_, gxy = gi[keep], gt_[keep], gxy[keep]
        gbox, gvel = _false_positive_boxes(rng, cfg, truth, gt_, g_lab[gi], gxy)
        g_r = np.hypot(*(gxy - truth.ego[gt_, :2]).T)
        ones = np.ones(len(gi))
        gz3, gz2 = _latents(rng, cfg, basis, g_ident3[gi, gt_], g_ident2[gi, gt_], g_lab[gi], g_r, ones,
                            gbox[:, 4:7], -ones, 0.0)
        parts.append(dict(frame=gt_, box=gbox, vel=gvel,
                          score=_sigmoid(det.ghost_score_bias
                                         + det.score_noise * rng.standard_normal(len(gi))),
                          label=g_lab[gi], kind=np.full(len(gi), KIND_GHOST, np.int8), source=gi,
                          z3=gz3, z2=gz2, range=g_r, visibility=ones))

    # --- clutter -----------------------------------------------------------------------------
    per_frame = rng.poisson(det.clutter_per_frame, t)
    cf = np.repeat(np.arange(t), per_frame)
    if len(cf):
        n = len(cf)
        c_lab = rng.choice(len(classes), n, p=class_p).astype(np.int32)
        half = det.detection_range
        fwd, left = rng.uniform(-half, half, n), rng.uniform(-half, half, n)
        c, s = np.cos(truth.ego_yaw[cf]), np.sin(truth.ego_yaw[cf])
        cxy = truth.ego[cf, :2] + np.stack([c * fwd - s * left, s * fwd + c * left], 1)
        cbox, cvel = _false_positive_boxes(rng, cfg, truth, cf, c_lab, cxy)
        c_r = np.hypot(fwd, left)
        ones = np.ones(n)
        c_ident3, c_ident2 = _identities(rng, cfg, basis, c_lab, 1)
        cz3, cz2 = _latents(rng, cfg, basis, c_ident3[:, 0], c_ident2[:, 0], c_lab, c_r, ones,
                            cbox[:, 4:7], -ones, 0.0)
        parts.append(dict(frame=cf, box=cbox, vel=cvel,
                          score=_sigmoid(det.clutter_score_bias + det.score_noise * rng.standard_normal(n)),
                          label=c_lab, kind=np.full(n, KIND_CLUTTER, np.int8),
                          source=np.full(n, NO_SOURCE), z3=cz3, z2=cz2, range=c_r, visibility=ones))

    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return _finish(cfg, truth, cat)


def _finish(cfg: WorldConfig, truth: SceneTruth, cat: dict) -> SceneDetections:
    """Cameras, sorting by (frame, -score), the per-sample box cap and box indices."""
    lat, det = cfg.latent, cfg.detector
    fwd, left = _ego_frame(truth, cat["frame"], cat["box"][:, :2])
    camera = camera_index(cfg, np.arctan2(left, fwd))
    seen = (cat["range"] <= lat.camera_range) & (cat["visibility"] >= lat.camera_min_visibility)
    camera = np.where(seen, camera, NO_CAMERA).astype(np.int8)
    z2 = np.where(seen[:, None], cat["z2"], 0.0)
    order = np.lexsort((-cat["score"], cat["frame"]))
    frame = cat["frame"][order]
    first = np.searchsorted(frame, frame)
    box_index = np.arange(len(frame)) - first
    keep = box_index < det.max_boxes_per_sample
    sel = order[keep]
    return SceneDetections(
        frame=frame[keep].astype(np.int32), box_index=box_index[keep].astype(np.int32),
        box=cat["box"][sel], vel=cat["vel"][sel], score=cat["score"][sel],
        label=cat["label"][sel].astype(np.int32), kind=cat["kind"][sel],
        source=cat["source"][sel].astype(np.int32),
        latent3d=cat["z3"][sel].astype(np.float32), latent2d=z2[sel].astype(np.float32),
        camera=camera[sel], range=cat["range"][sel], visibility=cat["visibility"][sel],
    )
