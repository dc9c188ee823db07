"""Dataclass schemas of the Hydra config groups, registered in Hydra's ConfigStore.

A group file opts in with a first defaults line naming its schema, e.g. conf/tracker/mahalanobis.yaml::

    defaults:
      - optional /schema/tracker@_here_: tracker
      - _self_

Hydra then merges the file onto the schema: a key the schema lacks (a typo in a group file or in a
deltas-only experiment file) or a value of the wrong type (``tracker.threshold=abc``) fails at
composition with Hydra's own error message, before any code runs, and values are converted to the
declared type (YAML ``1`` for a float field becomes ``1.0``).

The schemas live in their own groups ``schema/<group>`` (a schema stored in the group itself would be a
second choice of that group, which Hydra refuses: "Multiple values for tracker"), placed at the file's
own package by ``@_here_``. ``optional`` keeps a composition that never imported this module working
(without validation); every entry point imports it before ``hydra.main`` composes
(``import mmot_jax.config``), and tests/test_config.py checks that they do. Importing twice is harmless.

Schemas (``schema/<group>`` option -> the group files it describes: :data:`FILE_SCHEMAS`):

- tracker: ``tracker`` -> conf/tracker/*.yaml
- covariance: ``estimate`` (estimate.yaml), ``file`` (file.yaml), ``preset`` (pt2020.yaml, other presets),
  ``learned`` (learned.yaml)
- data: ``world`` (tiny, small, medium, nuscenes), ``kitti`` (kitti), ``nuscenes_json`` (nuscenes_json)
- model: ``learned`` (learned, learned_small), ``none`` (none)
- train: ``train`` (paper, quick)
- sweep: ``sweep`` (conf/sweep/*.yaml)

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
    g4_score: bool = True  # G4 also reads the detection score (false: the paper's G4)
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
    min_positive_pairs: int = 600
    min_positive_births: int = 30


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


@dataclasses.dataclass
class CovarianceLearnedSchema:
    """conf/covariance/learned.yaml: mmot_jax.covariance_learn.LearnSettings (maximum-likelihood fit)."""

    source: str = "learned"
    steps: int = 300
    learning_rate: float = 0.05
    max_gap: Optional[int] = 1
    lanes: int = 64
    min_variance: float = 1.0e-6
    min_sequences: int = 5
    cache: bool = True
    init_p0_velocity: str = "gt_motion"  # gt_motion | pt
    yaw_residual: str = "wrap"  # raw | wrap | mod_pi
    match_distance_m: float = 2.0
    min_samples: int = 10
    default_variance: float = 1.0


SCHEMA_ROOT = "schema"  # schemas are stored in the groups schema/<group>

# (config group, schema option, schema) of every registered schema.
SCHEMAS: tuple[tuple[str, str, type], ...] = (
    ("tracker", "tracker", TrackerSchema),
    ("covariance", "estimate", CovarianceEstimateSchema),
    ("covariance", "file", CovarianceFileSchema),
    ("covariance", "preset", CovariancePresetSchema),
    ("covariance", "learned", CovarianceLearnedSchema),
    ("data", "world", DataWorldSchema),
    ("data", "kitti", DataKittiSchema),
    ("data", "nuscenes_json", DataNuscenesJsonSchema),
    ("model", "learned", ModelLearnedSchema),
    ("model", "none", ModelNoneSchema),
    ("train", "train", TrainSchema),
    ("sweep", "sweep", SweepSchema),
)

# group -> {group file (conf/<group>/<file>.yaml) -> schema option}: which schema each file opts into.
FILE_SCHEMAS: dict[str, dict[str, str]] = {
    "tracker": {name: "tracker" for name in ("mahalanobis", "centerpoint", "iou", "giou")},
    "covariance": {"estimate": "estimate", "file": "file", "pt2020": "preset", "learned": "learned"},
    "data": {**{name: "world" for name in ("tiny", "small", "medium", "nuscenes")},
             "kitti": "kitti", "nuscenes_json": "nuscenes_json"},
    "model": {"learned": "learned", "learned_small": "learned", "none": "none"},
    "train": {"paper": "train", "quick": "train"},
    "sweep": {name: "sweep" for name in ("threshold", "gate_score", "centre_gates", "margins", "summarize",
                                         "optuna")},
}


def schema_class(group: str, option: str) -> type:
    """The dataclass registered as ``schema/<group>`` option ``option``."""
    return next(node for g, name, node in SCHEMAS if g == group and name == option)


def defaults_line(group: str, option: str, package: str = "_here_") -> str:
    """The defaults-list entry a group file adds to opt into its schema (see the module docstring)."""
    return f"optional /{SCHEMA_ROOT}/{group}@{package}: {option}"


def register() -> ConfigStore:
    """Store every schema in Hydra's ConfigStore (idempotent: storing again replaces the entry)."""
    cs = ConfigStore.instance()
    for group, name, node in SCHEMAS:
        cs.store(group=f"{SCHEMA_ROOT}/{group}", name=name, node=node)
    return cs


register()
