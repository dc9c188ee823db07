"""Dataclass schemas of the Hydra config groups, registered in Hydra's ConfigStore.

A group file opts in with a first defaults line naming its schema, e.g. conf/tracker/mahalanobis.yaml::

    defaults:
      - tracker_schema
      - _self_

Hydra then merges the file onto the schema: a key the schema lacks (a typo in a file or a ``+key=``
override) or a value of the wrong type (``tracker.threshold=abc``) fails at composition with Hydra's
own error message, before any code runs. Values are converted to the declared type (YAML ``1`` for a
float field becomes ``1.0``). Entry points import this module before ``hydra.main`` composes
(``import mmot_jax.config``); importing it twice is harmless.

Schemas per group (name in the ConfigStore -> the group files it describes):

- tracker: ``tracker_schema`` -> conf/tracker/*.yaml
- covariance: ``covariance_estimate_schema`` (estimate.yaml), ``covariance_file_schema`` (file.yaml),
  ``covariance_preset_schema`` (pt2020.yaml and other preset files)
- data: ``data_world_schema`` (tiny, small, medium, nuscenes), ``data_kitti_schema`` (kitti),
  ``data_nuscenes_json_schema`` (nuscenes_json)
- model: ``model_learned_schema`` (learned), ``model_none_schema`` (none)
- train: ``train_schema`` (paper, quick)
- sweep: ``sweep_schema`` (conf/sweep/*.yaml except the _global_ optuna file)

Fields and defaults mirror the group files; a field a file does not set takes the schema default.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional  # noqa: UP035  (OmegaConf reads these annotations)

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

# OmegaConf resolves the annotations at runtime: keep them typing-module generics (no PEP 604 / 585
# strings, which OmegaConf 2.3 cannot always evaluate under ``from __future__ import annotations``).
# ruff: noqa: UP006, UP007, UP045


@dataclasses.dataclass
class TrackerSchema:
    """conf/tracker/*.yaml: mmot_jax.covariance.make_params + mmot_jax.pipeline.tracker_config."""

    distance: str = "mahalanobis"  # mahalanobis | centre | iou | giou
    matcher: str = "greedy"  # greedy | hungarian
    threshold: float = 11.0
    centre_gate: Optional[Dict[str, float]] = None  # {class: metres} (+ optional "default")
    max_age: int = 2
    min_hits: int = 3
    min_score: Optional[float] = None
    capacity: int = 128


@dataclasses.dataclass
class CovarianceEstimateSchema:
    """conf/covariance/estimate.yaml: PT-2020 estimation on the train split."""

    source: str = "estimate"
    p0_velocity: str = "gt_motion"  # gt_motion | pt
    yaw_residual: str = "wrap"  # raw | wrap | mod_pi
    match_distance_m: float = 2.0
    min_samples: int = 10
    default_variance: float = 1.0
    fallback_preset: str = "pt2020"


@dataclasses.dataclass
class CovarianceFileSchema:
    """conf/covariance/file.yaml: covariances written by experiments/estimate_covariance.py."""

    source: str = "file"
    path: str = MISSING


@dataclasses.dataclass
class ClassCovarianceSchema:
    """Per-class diagonals of a preset: P0 [11], Q [11], R [7 or 9]."""

    P0: List[float] = MISSING
    Q: List[float] = MISSING
    R: List[float] = MISSING


@dataclasses.dataclass
class CovariancePresetSchema:
    """conf/covariance/pt2020.yaml (and other presets): per-class diagonal covariances."""

    source: str = "preset"
    name: str = MISSING
    obs_mask: List[float] = MISSING  # [9] 1 = observed row
    unobserved_variance: float = 1.0
    class_aliases: Dict[str, str] = dataclasses.field(default_factory=dict)
    classes: Dict[str, ClassCovarianceSchema] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class DataWorldSchema:
    """conf/data/{tiny,small,medium,nuscenes}.yaml: a synthetic world preset (mmot_jax.data.world)."""

    name: str = "world"
    preset: str = "tiny"
    seed: int = 0
    split: str = "val"
    train_split: str = "train"
    cache_dir: Optional[str] = None
    has_velocity: bool = True
    scenes: Dict[str, int] = dataclasses.field(default_factory=dict)  # {split: number of scenes}
    world: Dict[str, Any] = dataclasses.field(default_factory=dict)  # WorldConfig overrides (nested)


@dataclasses.dataclass
class DataKittiSchema:
    """conf/data/kitti.yaml: KITTI tracking with PointRCNN detections."""

    name: str = "kitti"
    root: Optional[str] = None
    split: str = "val"
    category: str = "Car"  # Car | Pedestrian | Cyclist
    sequences: Optional[List[str]] = None  # e.g. ["0001"]
    train_split: str = "train"
    has_velocity: bool = False


@dataclasses.dataclass
class DataNuscenesJsonSchema:
    """conf/data/nuscenes_json.yaml: nuScenes-format detection + GT JSON files (and feature files)."""

    name: str = "nuscenes_json"
    detections: Optional[str] = None
    gt: Optional[str] = None
    train_detections: Optional[str] = None
    train_gt: Optional[str] = None
    has_velocity: bool = True
    features: Optional[str] = None  # per-detection features .npz (learned modules, mmot_jax.nn.run)
    train_features: Optional[str] = None


@dataclasses.dataclass
class ModelLearnedSchema:
    """conf/model/learned.yaml: mmot_jax.nn.modules.ModelConfig + the checkpoint to track with."""

    mode: str = "2d3d"  # 3d | 2d3d
    use_dc: bool = True
    use_ti: bool = True
    f3d_channels: Optional[int] = None  # null: from the data's features
    f3d_size: Optional[int] = None
    f2d_dim: Optional[int] = None
    g1_hidden: int = 1536
    conv_channels: int = 256
    mlp_hidden: int = 128
    checkpoint: Optional[str] = None


@dataclasses.dataclass
class ModelNoneSchema:
    """conf/model/none.yaml: the baseline, or a trained checkpoint with per-run switches."""

    checkpoint: Optional[str] = None
    use_dc: Optional[bool] = None
    use_ti: Optional[bool] = None


@dataclasses.dataclass
class TrainSchema:
    """conf/train/*.yaml: mmot_jax.nn.train.TrainConfig (margins C_contr, C_pos, C_neg and T)."""

    seed: int = 0
    learning_rate: float = 1.0e-3
    stage1_epochs: int = 10
    stage2_epochs: int = 10
    batch_size: int = 16
    max_pos_weight: float = 100.0
    threshold: float = 11.0
    c_contr: float = 6.0
    c_pos: float = 3.0
    c_neg: float = 3.0
    max_to_keep: int = 2
    progress: bool = True


@dataclasses.dataclass
class SweepSchema:
    """conf/sweep/*.yaml: mmot_jax.experiments_lib.sweep (grid or multirun summary)."""

    mode: str = "grid"  # grid | summarize
    learned: bool = False
    axes: Dict[str, Any] = dataclasses.field(default_factory=dict)  # axis -> [values] | {start, stop, num}
    chunk_size: Optional[int] = None
    pointwise: bool = True
    equality_atol: float = 1.0e-4  # metres
    train_dir: str = "train"
    dir: Optional[str] = None
    job_key: str = "train.c_contr"
    metric: str = "amota"


# (group, name, schema) of every registered schema.
SCHEMAS: tuple[tuple[str, str, type], ...] = (
    ("tracker", "tracker_schema", TrackerSchema),
    ("covariance", "covariance_estimate_schema", CovarianceEstimateSchema),
    ("covariance", "covariance_file_schema", CovarianceFileSchema),
    ("covariance", "covariance_preset_schema", CovariancePresetSchema),
    ("data", "data_world_schema", DataWorldSchema),
    ("data", "data_kitti_schema", DataKittiSchema),
    ("data", "data_nuscenes_json_schema", DataNuscenesJsonSchema),
    ("model", "model_learned_schema", ModelLearnedSchema),
    ("model", "model_none_schema", ModelNoneSchema),
    ("train", "train_schema", TrainSchema),
    ("sweep", "sweep_schema", SweepSchema),
)


def register() -> ConfigStore:
    """Store every schema in Hydra's ConfigStore (idempotent: storing again replaces the entry)."""
    cs = ConfigStore.instance()
    for group, name, node in SCHEMAS:
        cs.store(group=group, name=name, node=node)
    return cs


register()
