"""Benchmark workloads: synthetic nuScenes-val-sized detection batches, KITTI Car val, tracker parameters.

The synthetic world is deliberately simple and independent of ``mmot_jax.data.synthetic`` (so the
benchmark does not move when the world generator is tuned): per class, objects enter and leave a
100 m x 100 m area around the per-scene origin, move at constant velocity plus small accelerations, and
are detected with probability ``RECALL`` and the PT-2020 per-class observation noise R; false positives
(low scores, uniform positions) are added per class. Counts are set to nuScenes val at the 7 tracking
classes: about 38 ground-truth objects per keyframe (231k GT boxes over 150 scenes x 40 frames, FACTS.md)
split by class share, plus 1.5 false positives per true object, so a frame holds ~90 detections on
average and N = 128 slots hold every frame at density 1.

All arrays are NumPy on the host; cast with :func:`to_device` at the call site.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from mmot_jax.classes import NUSCENES_CLASSES
from mmot_jax.types import Detections, TrackerConfig, TrackerParams

REPO = Path(__file__).resolve().parents[1]
PT2020_COV_JSON = REPO.parent / "shared" / "reference" / "pt2020_nuscenes_covariances.json"

NUSC_VAL_SCENES = 150
NUSC_VAL_FRAMES = 40
GT_PER_FRAME = 38.5  # nuScenes val tracking GT boxes per keyframe (231k / (150 * 40))
# Share of each tracking class among nuScenes val tracking GT boxes (devkit class order).
CLASS_SHARE = {
    "bicycle": 0.016,
    "bus": 0.021,
    "car": 0.52,
    "motorcycle": 0.016,
    "pedestrian": 0.25,
    "trailer": 0.03,
    "truck": 0.147,
}
# Mean box size (l, w, h) in metres and typical speed in metres per keyframe (0.5 s).
CLASS_SIZE = {
    "bicycle": (1.7, 0.6, 1.3),
    "bus": (11.0, 2.9, 3.5),
    "car": (4.6, 1.95, 1.7),
    "motorcycle": (2.1, 0.8, 1.5),
    "pedestrian": (0.7, 0.7, 1.75),
    "trailer": (12.0, 2.9, 3.9),
    "truck": (6.9, 2.5, 2.8),
}
CLASS_SPEED = {"bicycle": 1.5, "bus": 3.0, "car": 3.5, "motorcycle": 3.0, "pedestrian": 0.6,
               "trailer": 1.0, "truck": 3.0}
RECALL = 0.8
FP_PER_OBJECT = 1.5
MEAN_LIFETIME_FRAMES = 20.0
HALF_EXTENT_M = 50.0
DEFAULT_N = 128  # detection slots at density 1 (every frame fits)
DEFAULT_M = 256  # track slots: births of false positives live max_age frames, so M ~ 2 N

# R has 7 entries in the 2020 code; the detector-velocity rows (dx, dy per frame) use this variance.
VEL_OBS_VAR = 0.1


# ---------------------------------------------------------------------------------------------
# Parameters


def _pt2020() -> dict:
    return json.loads(PT2020_COV_JSON.read_text())


def nuscenes_params(observe_velocity: bool = True, classes: tuple[str, ...] = NUSCENES_CLASSES,
                    dtype=np.float32) -> TrackerParams:
    """PT-2020 nuScenes parameters (diagonal P0/Q/R per class, T = 11, max_age 2, min_hits 3), NumPy leaves.

    Built from ``shared/reference/pt2020_nuscenes_covariances.json`` directly rather than through
    ``mmot_jax.covariance`` so the benchmark input is fixed whatever presets are tuned later.

    Args:
      observe_velocity: True = 9-D observation with detector velocity (R velocity rows VEL_OBS_VAR);
        False = rows 7, 8 switched off (the 2020 7-D tracker).
      classes: class order of the label index.
      dtype: float dtype of the leaves.
    Returns:
      TrackerParams with NumPy leaves.
    """
    d = _pt2020()
    p0 = np.stack([np.diag(d["P0"][c]) for c in classes])
    q = np.stack([np.diag(d["Q"][c]) for c in classes])
    r = np.stack([np.diag(list(d["R"][c]) + [VEL_OBS_VAR, VEL_OBS_VAR]) for c in classes])
    obs_mask = np.ones(9) if observe_velocity else np.array([1.0] * 7 + [0.0, 0.0])
    gates = np.array([d["centerpoint_gate_m"][c] for c in classes])
    return TrackerParams(
        P0=p0.astype(dtype), Q=q.astype(dtype), R=r.astype(dtype), obs_mask=obs_mask.astype(dtype),
        threshold=np.asarray(d["mahalanobis_threshold"], dtype), centre_gate=gates.astype(dtype),
        max_age=np.asarray(d["max_age"], np.int32), min_hits=np.asarray(d["min_hits"], np.int32),
        min_score=np.asarray(0.0, dtype),
    )


def kitti_params(dtype=np.float32) -> TrackerParams:
    """KITTI Car parameters: PT-2020 nuScenes 'car' covariances for every class, no detector velocity.

    A stand-in for throughput (the learned/estimated KITTI covariances live in mmot_jax.covariance):
    the speed of the tracker does not depend on the covariance values, only on the match pattern.
    """
    p = nuscenes_params(observe_velocity=False, dtype=dtype)
    car = NUSCENES_CLASSES.index("car")
    rep = lambda a: np.repeat(a[car : car + 1], 3, axis=0)
    return dataclasses.replace(p, P0=rep(p.P0), Q=rep(p.Q), R=rep(p.R), centre_gate=rep(p.centre_gate))


def config_for(capacity: int, num_classes: int = len(NUSCENES_CLASSES), distance: str = "mahalanobis",
               matcher: str = "greedy", covariance: str = "axes") -> TrackerConfig:
    """TrackerConfig with the given track capacity M, by default in the covariance form that
    ``track.py`` picks for this module's (diagonal) parameters (``types.tracker_config``)."""
    return TrackerConfig(capacity=capacity, num_classes=num_classes, distance=distance, matcher=matcher,
                         covariance=covariance)


def to_device(tree, dtype=None):
    """NumPy leaves -> jnp arrays (floats cast to ``dtype`` when given, e.g. float64 under x64)."""
    import jax
    import jax.numpy as jnp

    def cast(x):
        x = np.asarray(x)
        if dtype is not None and np.issubdtype(x.dtype, np.floating):
            x = x.astype(dtype)
        return jnp.asarray(x)

    return jax.tree_util.tree_map(cast, tree)


# ---------------------------------------------------------------------------------------------
# Synthetic nuScenes-like scenes


def _scene(rng: np.random.Generator, num_frames: int, density: float, r_diag: np.ndarray,
           classes: tuple[str, ...]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """One scene: per frame (box [n, 7], vel [n, 2], score [n], label [n]) in shuffled order."""
    per_frame: list[list[tuple]] = [[] for _ in range(num_frames)]
    for c, name in enumerate(classes):
        lam = GT_PER_FRAME * CLASS_SHARE[name] * density
        # Objects alive at frame 0 plus births: a steady state of ~lam objects alive per frame.
        n0 = rng.poisson(lam)
        births = rng.poisson(lam / MEAN_LIFETIME_FRAMES, size=num_frames)
        start = np.concatenate([np.zeros(n0, int), np.repeat(np.arange(num_frames), births)])
        n_obj = start.shape[0]
        life = np.maximum(1, rng.exponential(MEAN_LIFETIME_FRAMES, n_obj).astype(int))
        size = np.asarray(CLASS_SIZE[name]) * rng.uniform(0.85, 1.15, (n_obj, 3))
        pos = np.column_stack([rng.uniform(-HALF_EXTENT_M, HALF_EXTENT_M, (n_obj, 2)),
                               rng.normal(0.0, 0.5, n_obj) + size[:, 2] / 2])
        yaw = rng.uniform(-np.pi, np.pi, n_obj)
        speed = rng.exponential(CLASS_SPEED[name], n_obj) * (rng.uniform(size=n_obj) > 0.3)
        sd = np.sqrt(r_diag[c])
        for t in range(num_frames):
            age = t - start
            alive = (age >= 0) & (age < life)
            # Constant velocity along the heading, with a slowly turning heading.
            yaw_t = yaw + 0.02 * age
            vel = np.column_stack([np.cos(yaw_t), np.sin(yaw_t)]) * speed[:, None]
            xy = pos[:, :2] + vel * age[:, None]
            seen = alive & (rng.uniform(size=n_obj) < RECALL)
            k = int(seen.sum())
            box = np.column_stack([xy[seen], pos[seen, 2], yaw_t[seen], size[seen]])
            box = box + rng.normal(0.0, 1.0, (k, 7)) * sd[:7]
            v = vel[seen] + rng.normal(0.0, 1.0, (k, 2)) * sd[7:9]
            score = rng.beta(5.0, 2.0, k)
            n_fp = rng.poisson(FP_PER_OBJECT * lam)
            fp_box = np.column_stack([
                rng.uniform(-HALF_EXTENT_M, HALF_EXTENT_M, (n_fp, 2)), rng.normal(1.0, 0.5, n_fp),
                rng.uniform(-np.pi, np.pi, n_fp),
                np.asarray(CLASS_SIZE[name]) * rng.uniform(0.8, 1.2, (n_fp, 3)),
            ])
            fp_v = rng.normal(0.0, 0.5, (n_fp, 2))
            fp_score = rng.beta(1.5, 6.0, n_fp)
            per_frame[t].append((np.vstack([box, fp_box]), np.vstack([v, fp_v]),
                                 np.concatenate([score, fp_score]), np.full(k + n_fp, c)))
    frames = []
    for t in range(num_frames):
        box = np.vstack([p[0] for p in per_frame[t]])
        box[:, 3] = (box[:, 3] + np.pi) % (2 * np.pi) - np.pi
        vel = np.vstack([p[1] for p in per_frame[t]])
        score = np.concatenate([p[2] for p in per_frame[t]])
        label = np.concatenate([p[3] for p in per_frame[t]])
        order = rng.permutation(score.shape[0])
        frames.append((box[order], vel[order], score[order], label[order]))
    return frames


def synthetic_nuscenes(num_scenes: int = NUSC_VAL_SCENES, num_frames: int = NUSC_VAL_FRAMES,
                       capacity: int = DEFAULT_N, density: float | None = None,
                       seed: int = 0) -> tuple[Detections, dict]:
    """A nuScenes-val-like batch of padded detections (NumPy leaves [S, T, N, ...]).

    Args:
      num_scenes: S.
      num_frames: T (nuScenes val: 40 keyframes per scene).
      capacity: N detection slots. A frame with more detections keeps its ``capacity`` highest scores
        and the dropped count is reported in the info dict (never silent).
      density: multiplier of the nuScenes object counts; None = ``capacity / DEFAULT_N`` so the mean
        frame fills ~70 % of the slots at every N (the N sweep).
      seed: NumPy seed; the same arguments give the same batch.
    Returns:
      (dets, info): info has mean/max detections per frame, dropped rows and the density used.
    """
    from mmot_jax.data.batch import FrameDets, pad_scenes_counted

    density = capacity / DEFAULT_N if density is None else density
    rng = np.random.default_rng(seed)
    r_diag = np.stack([np.diag(r) for r in nuscenes_params().R])
    scenes = []
    for _ in range(num_scenes):
        frames = _scene(rng, num_frames, density, r_diag, NUSCENES_CLASSES)
        scenes.append([FrameDets(box=b.astype(np.float32), vel=v.astype(np.float32),
                                 score=s.astype(np.float32), label=lab.astype(np.int32))
                       for b, v, s, lab in frames])
    dets, dropped = pad_scenes_counted(scenes, capacity=capacity, overflow="drop", num_frames=num_frames)
    counts = dets.valid.sum(-1)
    info = {"density": density, "dets_per_frame_mean": float(counts.mean()),
            "dets_per_frame_max": int(counts.max()), "dropped_rows": int(dropped.sum())}
    return dets, info


# ---------------------------------------------------------------------------------------------
# KITTI Car val


def kitti_car_val(root: str | Path | None = None) -> tuple[Detections, dict] | None:
    """PointRCNN Car detections of the KITTI tracking val split via ``mmot_jax.data.kitti``.

    Returns None (and the caller reports the benchmark as skipped) while the loader or the data is
    missing, so the harness runs before every module has landed.

    Returns:
      (dets with NumPy leaves [S, T, N, ...], info) or None.
    """
    try:
        from mmot_jax.data import kitti
    except ImportError:
        return None
    root = Path(root) if root is not None else Path(kitti.default_root())
    if not (root / "labels").is_dir():
        return None
    seqs = kitti.read_split(root, "val")
    dets, metas, _ = kitti.load_sequences(root, seqs, "Car")
    dets = Detections(**{f.name: np.asarray(getattr(dets, f.name)) for f in dataclasses.fields(dets)})
    frames = int(np.asarray(dets.frame_valid).sum())
    counts = dets.valid.sum(-1)[dets.frame_valid]
    info = {"sequences": len(seqs), "real_frames": frames, "dets_per_frame_mean": float(counts.mean()),
            "dets_per_frame_max": int(counts.max()), "classes": list(metas[0].classes) if metas else []}
    return dets, info


def track_command_inputs(overrides: list[str]) -> tuple[Detections, TrackerParams, TrackerConfig, dict]:
    """What ``experiments/track.py <overrides>`` tracks: (dets with NumPy leaves [S, T, N, ...], params
    with float64 NumPy leaves, config, info), composed from conf/track.yaml with the same covariance
    source (the estimate on the train split, through the same caches) and tracker settings, so that a
    reference command tracks exactly what the project's command tracks."""
    import jax
    from hydra import compose, initialize_config_dir

    from mmot_jax import compile_cache, config, covariance_source, datasets
    from mmot_jax.settings import TrackOutput
    from mmot_jax.types import tracker_config, tracker_params

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("track", overrides=overrides)
    compile_cache.enable(cfg.get("jax_cache"))  # the caches track.py reads (the covariance estimate)
    s = config.to_settings(cfg, output=TrackOutput)
    ds = datasets.load_data(s.data)
    cov, _ = covariance_source.resolve(s.covariance, s.data, ds.classes)
    as_host = lambda x: np.asarray(x, np.float64 if np.asarray(x).dtype.kind == "f" else None)  # noqa: E731
    params = jax.tree.map(as_host, tracker_params(cov, s.tracker))
    dets = Detections(**{f.name: np.asarray(getattr(ds.dets, f.name)) for f in dataclasses.fields(ds.dets)})
    counts = dets.valid.sum(-1)[dets.frame_valid]
    info = {"scenes": len(ds.metas), "real_frames": int(dets.frame_valid.sum()),
            "dets_per_frame_mean": float(counts.mean()), "dets_per_frame_max": int(counts.max())}
    return dets, params, tracker_config(s.tracker, len(ds.classes), ds.dets, cov=cov), info


def scene_slice(dets: Detections, start: int, stop: int) -> Detections:
    """Scenes ``start:stop`` of a batch (NumPy or jnp leaves)."""
    import jax

    return jax.tree_util.tree_map(lambda x: x[start:stop], dets)


def valid_frames(dets: Detections) -> int:
    """Number of real (frame_valid) scene-frames in a batch: the unit of frames/s."""
    return int(np.asarray(dets.frame_valid).sum())
