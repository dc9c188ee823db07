"""World presets, split writing in the nuScenes formats, and the on-disk cache.

A split directory holds:
  detections.json   nuScenes detection results (every sample token present, <= 500 boxes each,
                    sorted by score per sample, no score threshold).
  gt.json           the project's GT JSON {"scenes", "frames", "ego_poses"} (see data/nuscenes.py).
  features.npz      per-detection feature latents, in the order of the detections JSON:
                      sample_tokens [F] str   unique sample tokens (scene, frame order)
                      sample_index  [D] int32 index into sample_tokens
                      box_index     [D] int32 position in results[sample_token]
                      latent3d      [D, L3] float16   LiDAR-branch latent
                      latent2d      [D, L2] float16   image-branch latent (0 where no camera sees it)
                      camera        [D] int8  camera 0..5 (nuScenes order) or -1
                      kind, source  [D] int8, int32   generator truth (diagnostics, never a model input):
                                    detector.KIND_*, and the agent / ghost index within the scene
  features.json     the feature model: seed, latent and feature sizes, the npz layout.
  world.json        generation summary (config, counts, seconds).

``ensure_split(data, split)`` generates a split into a cache directory keyed by a hash of
(preset, scene count, world config, seed, generator version) unless it is already there; writes go to
a temporary directory renamed into place, so concurrent or killed runs never leave a partial split.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mmot_jax.classes import NUSCENES_CLASSES
from mmot_jax.data.synthetic import SPLIT_IDS, SceneTruth, generate_scene
from mmot_jax.data.synthetic_config import (
    GENERATOR_VERSION,
    WorldConfig,
    config_from_overrides,
    config_to_dict,
)
from mmot_jax.data.synthetic_detector import (
    FeatureBasis,
    SceneDetections,
    detect_scene,
    feature_basis,
)
from mmot_jax.errors import InputError
from mmot_jax.io import atomic_write_json
from mmot_jax.settings import WorldData

SPLITS = ("train", "val", "test", "tune")  # tune: held-out tuning, neither trained on nor reported
DETECTION_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                  "use_external": False}
DETECTOR_STREAM = 1
LATENT_FORMAT = "mmot_jax.synthetic_latents/1"
LATENT_DTYPE = np.float16  # latents are O(0.3): float16 keeps ~1e-4, a tenth of the smallest nuisance
FILES = {"detections": "detections.json", "gt": "gt.json", "features": "features.npz",
         "feature_model": "features.json"}


@dataclasses.dataclass(frozen=True)
class WorldPreset:
    """Scene counts per split and the world-config overrides of one preset."""

    scenes: Mapping[str, int]  # split -> number of scenes
    overrides: Mapping = dataclasses.field(default_factory=dict)  # config_from_overrides input


PRESETS: dict[str, WorldPreset] = {
    # seconds: a handful of scenes with few objects and small features, for tests
    "tiny": WorldPreset({"train": 6, "val": 4, "test": 2, "tune": 4}, {
        "density_scale": 0.3, "features": {"f3d_channels": 16, "f2d_dim": 32}}),
    # quick experiments; the ablation job's default (tracking + training + evaluation, ~13 min on 2 cores)
    "small": WorldPreset({"train": 40, "val": 20, "test": 10, "tune": 20}, {
        "features": {"f3d_channels": 64, "f2d_dim": 128}}),
    # larger experiments (the ablation job: data=medium)
    "medium": WorldPreset({"train": 100, "val": 40, "test": 20, "tune": 40}, {
        "features": {"f3d_channels": 64, "f2d_dim": 128}}),
    # nuScenes-sized, paper feature sizes
    "nuscenes": WorldPreset({"train": 700, "val": 150, "test": 150, "tune": 150}, {}),
}


def preset_config(name: str, overrides: Mapping | None = None) -> tuple[WorldPreset, WorldConfig]:
    """The preset ``name`` and its WorldConfig (preset overrides, then ``overrides``).

    Raises:
      InputError: unknown preset or unknown world parameter.
    """
    if name not in PRESETS:
        raise InputError(f"unknown world preset {name!r}; expected one of {sorted(PRESETS)}")
    preset = PRESETS[name]
    try:
        cfg = config_from_overrides(overrides or {}, config_from_overrides(preset.overrides))
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"world overrides: {err}") from None
    return preset, cfg


# ---------------------------------------------------------------------------------------------
# JSON records


def _quaternions(yaw: np.ndarray) -> np.ndarray:
    half = 0.5 * yaw
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], -1)


def _box_fields(box: np.ndarray, vel: np.ndarray, decimals: int) -> tuple[list, list, list, list]:
    """translation, size [w, l, h], rotation, velocity lists of [n, 7] boxes."""
    r = lambda a: np.round(a, decimals).tolist()
    return (r(box[:, :3]), r(box[:, [5, 4, 6]]), r(_quaternions(box[:, 3])), r(vel))


def detection_records(cfg: WorldConfig, truth: SceneTruth, dets: SceneDetections) -> dict[str, list]:
    """{sample_token: [detection box dicts]} of one scene (every frame present)."""
    trans, size, rot, vel = _box_fields(dets.box, dets.vel, cfg.detector.decimals)
    score = np.round(dets.score, cfg.detector.decimals).tolist()
    out: dict[str, list] = {tok: [] for tok in truth.frame_tokens}
    for i, f in enumerate(dets.frame.tolist()):
        tok = truth.frame_tokens[f]
        out[tok].append({
            "sample_token": tok, "translation": trans[i], "size": size[i], "rotation": rot[i],
            "velocity": vel[i], "detection_name": NUSCENES_CLASSES[dets.label[i]],
            "detection_score": score[i], "attribute_name": "",
        })
    return out


def gt_records(cfg: WorldConfig, truth: SceneTruth, split: str) -> list[dict]:
    """GT box dicts of one scene (annotated boxes, frame order)."""
    ai, ti = np.nonzero(truth.annotated)
    order = np.lexsort((ai, ti))
    ai, ti = ai[order], ti[order]
    trans, size, rot, vel = _box_fields(truth.box[ai, ti], truth.vel[ai, ti], cfg.detector.decimals)
    ids = truth.tracking_ids(split)
    pts = truth.num_pts[ai, ti].tolist()
    out = []
    for i, (a, t) in enumerate(zip(ai.tolist(), ti.tolist(), strict=True)):
        out.append({
            "sample_token": truth.frame_tokens[t], "timestamp": int(truth.timestamps[t]), "frame_index": t,
            "translation": trans[i], "size": size[i], "rotation": rot[i], "velocity": vel[i],
            "tracking_id": ids[a], "tracking_name": NUSCENES_CLASSES[truth.label[a]], "num_pts": pts[i],
        })
    return out


# ---------------------------------------------------------------------------------------------
# Split writing


class _JsonObjectWriter:
    """Streams ``{key: value, ...}`` entries into an open file (bounded memory)."""

    def __init__(self, f, prefix: str):
        self.f, self.first = f, True
        f.write(prefix + "{")

    def add(self, key: str, value) -> None:
        self.f.write(("" if self.first else ",\n") + json.dumps(key) + ": " + json.dumps(value))
        self.first = False

    def close(self, suffix: str = "") -> None:
        self.f.write("}" + suffix)


def feature_model(cfg: WorldConfig, seed: int) -> dict:
    """The features.json content: how to expand the latents (features.SyntheticFeatureSource)."""
    return {
        "format": LATENT_FORMAT, "seed": seed, "generator_version": GENERATOR_VERSION,
        "latent": config_to_dict(cfg)["latent"], "features": config_to_dict(cfg)["features"],
        "classes": list(NUSCENES_CLASSES),
        "npz_arrays": {
            "sample_tokens": "[F] str", "sample_index": "[D] int32", "box_index": "[D] int32",
            "latent3d": "[D, L3] float16", "latent2d": "[D, L2] float16", "camera": "[D] int8 (-1 none)",
            "kind": "[D] int8 diagnostics", "source": "[D] int32 diagnostics",
        },
    }


def write_split(cfg: WorldConfig, seed: int, split: str, num_scenes: int, out_dir: str | os.PathLike,
                progress: bool = False) -> dict:
    """Generate ``num_scenes`` scenes of ``split`` and write the split files into ``out_dir``.

    Scenes are generated and written one at a time (memory: one scene plus the latents).

    Returns:
      Summary dict (scenes, frames, gt_boxes, detections, seconds).
    """
    if split not in SPLIT_IDS:
        raise InputError(f"unknown split {split!r}; expected one of {list(SPLIT_IDS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    basis = feature_basis(cfg, seed)
    tokens: list[str] = []
    arrays: dict[str, list] = {k: [] for k in ("sample_index", "box_index", "latent3d", "latent2d",
                                               "camera", "kind", "source")}
    frames_json, ego_json = {}, {}
    n_gt = n_det = 0
    scenes: Iterable[int] = range(num_scenes)
    if progress:
        scenes = tqdm(scenes, desc=f"world {split}", unit="scene")
    det_tmp, gt_tmp = out / ".detections.json.tmp", out / ".gt.json.tmp"
    with open(det_tmp, "w") as fd, open(gt_tmp, "w") as fg:
        det_w = _JsonObjectWriter(fd, '{"meta": ' + json.dumps(DETECTION_META) + ', "results": ')
        gt_w = _JsonObjectWriter(fg, '{"scenes": ')
        for index in scenes:
            truth, dets = generate_scene_with_detections(cfg, seed, split, index, basis)
            for tok, boxes in detection_records(cfg, truth, dets).items():
                det_w.add(tok, boxes)
            boxes = gt_records(cfg, truth, split)
            gt_w.add(truth.token, boxes)
            frames_json[truth.token] = [
                {"sample_token": tok, "timestamp": int(ts), "frame_index": t}
                for t, (tok, ts) in enumerate(zip(truth.frame_tokens, truth.timestamps, strict=True))
            ]
            ego_json.update({tok: np.round(truth.ego[t], cfg.detector.decimals).tolist()
                             for t, tok in enumerate(truth.frame_tokens)})
            arrays["sample_index"].append((len(tokens) + dets.frame).astype(np.int32))
            tokens.extend(truth.frame_tokens)
            for key in ("box_index", "camera", "kind", "source"):
                arrays[key].append(getattr(dets, key))
            arrays["latent3d"].append(dets.latent3d.astype(LATENT_DTYPE))
            arrays["latent2d"].append(dets.latent2d.astype(LATENT_DTYPE))
            n_gt += len(boxes)
            n_det += len(dets.frame)
        det_w.close("}")
        gt_w.close(', "frames": ' + json.dumps(frames_json) + ', "ego_poses": ' + json.dumps(ego_json) + "}")
    os.replace(det_tmp, out / FILES["detections"])
    os.replace(gt_tmp, out / FILES["gt"])
    npz = {k: np.concatenate(v) if v else np.zeros(0) for k, v in arrays.items()}
    npz["sample_tokens"] = np.array(tokens, dtype="U32")
    npz_tmp = out / ".features.tmp.npz"
    np.savez(npz_tmp, **npz)
    os.replace(npz_tmp, out / FILES["features"])
    atomic_write_json(out / FILES["feature_model"], feature_model(cfg, seed))
    summary = {"split": split, "scenes": num_scenes, "frames": len(tokens), "gt_boxes": n_gt,
               "detections": n_det, "seconds": round(time.perf_counter() - start, 2), "seed": seed,
               "generator_version": GENERATOR_VERSION, "config": config_to_dict(cfg)}
    atomic_write_json(out / "world.json", summary)
    return summary


def generate_scene_with_detections(cfg: WorldConfig, seed: int, split: str, index: int,
                                   basis: FeatureBasis | None = None) -> tuple[SceneTruth, SceneDetections]:
    """Ground truth and detections of one scene (the detector continues the scene's rng stream)."""
    truth = generate_scene(cfg, seed, split, index)
    # A child stream of (seed, split, index): detections stay reproducible per scene.
    det_rng = np.random.default_rng([seed, SPLIT_IDS[split], index, DETECTOR_STREAM])
    return truth, detect_scene(cfg, truth, det_rng, basis or feature_basis(cfg, seed))


def split_files(split_dir: str | os.PathLike) -> dict[str, Path]:
    """Paths of a split directory's files."""
    return {k: Path(split_dir) / v for k, v in FILES.items()}


# ---------------------------------------------------------------------------------------------
# Cache


def cache_key(preset: str, num_scenes: int, cfg: WorldConfig, seed: int, split: str) -> str:
    """Hash of everything that determines a split's files."""
    blob = json.dumps({"preset": preset, "scenes": num_scenes, "config": config_to_dict(cfg), "seed": seed,
                       "split": split, "version": GENERATOR_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def ensure_split(data: WorldData, split: str | None = None, progress: bool = False) -> dict[str, Path]:
    """Generate a world split into the cache unless present; return its file paths.

    Args:
      data: the world's settings (conf/data/<preset>.yaml): preset, seed, split, cache_dir, ``scenes``
        ({split: n}) and ``world`` (WorldConfig overrides).
      split: train | val | test | tune (default: ``data.split``).
    Returns:
      {"detections": Path, "gt": Path, "features": Path, "feature_model": Path, "dir": Path}.
    """
    split = split or data.split
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}; expected one of {list(SPLITS)}")
    preset, cfg = preset_config(data.preset, dict(data.world))
    scenes = {**preset.scenes, **data.scenes}
    num = int(scenes[split])
    root = Path(data.cache_dir or Path(os.environ.get("MMOT_CACHE", ".cache")) / "worlds")
    final = root / f"{data.preset}-s{data.seed}-{split}-{cache_key(data.preset, num, cfg, data.seed, split)}"
    files = split_files(final)
    if not all(p.exists() for p in files.values()):
        root.mkdir(parents=True, exist_ok=True)
        tmp = root / f".tmp-{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            write_split(cfg, data.seed, split, num, tmp, progress=progress)
            try:
                os.rename(tmp, final)
            except OSError:  # another process won the race: its split is identical
                if not all(p.exists() for p in files.values()):
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return {**files, "dir": final}
