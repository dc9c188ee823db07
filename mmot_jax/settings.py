"""Typed settings of every config group: the dataclasses the library functions take.

Each Hydra group of ``conf/`` has one dataclass here (or, for ``train`` and ``pairs``, the library's
own :class:`mmot_jax.nn.train.TrainConfig` / :class:`mmot_jax.nn.pairs.PairConfig`). They double as the
Hydra schemas (:mod:`mmot_jax.config` registers them), so a typo or a wrong type fails at composition,
and an entry point turns the composed config into these objects once
(:func:`mmot_jax.config.to_settings`): below it no function reads a raw config node, and every default
lives here or in the group's YAML file.

Numeric knobs are validated on construction (``__post_init__``): a violation is an
:class:`~mmot_jax.errors.InputError` naming the key, which the command line prints as one line (exit 2).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, List, Optional, Union  # noqa: UP035  (OmegaConf reads these annotations)

from omegaconf import MISSING

from mmot_jax.errors import InputError

# OmegaConf resolves the annotations at runtime: keep them typing-module generics (no PEP 604 / 585
# strings, which OmegaConf 2.3 cannot always evaluate under ``from __future__ import annotations``).
# ruff: noqa: UP006, UP007, UP045

DISTANCES = ("mahalanobis", "centre", "iou", "giou", "dist3d")
MATCHERS = ("greedy", "hungarian")
# (low, high, words) of tracker.threshold per distance: low < T <= high
THRESHOLD_RANGES = {
    "mahalanobis": (0.0, math.inf, "> 0"),
    "iou": (-1.0, 0.0, "in (-1, 0] (cost -IoU)"),
    "giou": (-1.0, 1.0, "in (-1, 1] (cost -GIoU)"),
    "centre": (-math.inf, math.inf, "finite"),
    "dist3d": (0.0, math.inf, "> 0 (metres)"),
}
BATCH_MODES = ("chunk", "vmap", "map")  # scenes of one compiled tracking call: see mmot_jax.runner
GRID_LAYOUTS = ("items", "points")  # grid points x scenes of one compiled sweep call
KITTI, NUSCENES_JSON, WORLD = "kitti", "nuscenes_json", "world"  # data.name of each dataset kind


def _require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise InputError(f"{key}: {message}")


# ---------------------------------------------------------------------------------------------
# Tracker


@dataclasses.dataclass
class TrackerSettings:
    """conf/tracker/*.yaml: the static TrackerConfig (capacity, distance, matcher) and the traced
    thresholds of :class:`mmot_jax.types.TrackerParams` (:meth:`TrackerParams.build`)."""

    distance: str = "mahalanobis"  # mahalanobis | centre | iou | giou | dist3d
    matcher: str = "greedy"  # greedy | hungarian
    threshold: float = 11.0
    centre_gate: Optional[Dict[str, float]] = None  # {class: metres} (+ optional "default")
    max_age: int = 2
    min_hits: int = 3
    min_score: Optional[float] = None
    # track slots per scene; None: sized from the detections tracked (lifecycle.sized_capacity: the
    # most tracks the life cycle can keep, so no birth is ever dropped)
    capacity: Optional[int] = None

    def __post_init__(self) -> None:
        _require(self.distance in DISTANCES, "tracker.distance", f"expected one of {DISTANCES}, got "
                 f"{self.distance!r}")
        _require(self.matcher in MATCHERS, "tracker.matcher",
                 f"expected one of {MATCHERS}, got {self.matcher!r}")
        _require(self.capacity is None or self.capacity >= 1, "tracker.capacity",
                 f"must be >= 1 or null (sized from the data), got {self.capacity}")
        _require(self.max_age >= 1, "tracker.max_age", f"must be >= 1, got {self.max_age}")
        _require(self.min_hits >= 0, "tracker.min_hits", f"must be >= 0, got {self.min_hits}")
        # the threshold gates the cost: D_mah < T; -IoU < T (IoU > -T); -GIoU < T; centre tracking
        # decides by the per-class gates alone (its threshold is unused)
        low, high, text = THRESHOLD_RANGES[self.distance]
        _require(math.isfinite(self.threshold) and low < self.threshold <= high, "tracker.threshold",
                 f"must be {text} for distance={self.distance}, got {self.threshold}")
        if self.min_score is not None:
            _require(math.isfinite(self.min_score), "tracker.min_score",
                     f"must be finite, got {self.min_score}")
        for name, gate in (self.centre_gate or {}).items():
            _require(gate > 0, f"tracker.centre_gate.{name}", f"must be > 0, got {gate}")


# ---------------------------------------------------------------------------------------------
# Covariances


@dataclasses.dataclass
class ClassCovariance:
    """Per-class diagonals of a preset: P0 [11], Q [11], R [7 or 9]."""

    P0: List[float] = MISSING
    Q: List[float] = MISSING
    R: List[float] = MISSING


@dataclasses.dataclass
class PresetCovariance:
    """conf/covariance/pt2020.yaml (and other presets): per-class diagonal covariances."""

    source: str = "preset"
    name: str = MISSING
    obs_mask: List[float] = MISSING  # [9] 1 = observed row
    unobserved_variance: float = 1.0
    class_aliases: Dict[str, str] = dataclasses.field(default_factory=dict)
    classes: Dict[str, ClassCovariance] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class EstimateCovariance:
    """conf/covariance/estimate.yaml: PT-2020 estimation on the dataset's train split."""

    source: str = "estimate"
    p0_velocity: str = "gt_motion"  # gt_motion | pt
    yaw_residual: str = "wrap"  # raw | wrap | mod_pi
    match_distance_m: float = 2.0
    min_samples: int = 10
    default_variance: float = 1.0
    # the preset used when the dataset has no train split (composed from conf/covariance/<preset>.yaml)
    fallback: Optional[PresetCovariance] = None

    def __post_init__(self) -> None:
        _require(self.p0_velocity in ("gt_motion", "pt"), "covariance.p0_velocity",
                 f"expected gt_motion | pt, got {self.p0_velocity!r}")
        _require(self.yaw_residual in ("raw", "wrap", "mod_pi"), "covariance.yaw_residual",
                 f"expected raw | wrap | mod_pi, got {self.yaw_residual!r}")
        _require(self.match_distance_m > 0, "covariance.match_distance_m", "must be > 0")
        _require(self.min_samples >= 1, "covariance.min_samples", "must be >= 1")


@dataclasses.dataclass
class FileCovariance:
    """conf/covariance/file.yaml: covariances written by experiments/estimate_covariance.py."""

    source: str = "file"
    path: str = MISSING


@dataclasses.dataclass
class LearnedCovariance:
    """conf/covariance/learned.yaml: P0 / Q / R fitted by maximum likelihood (mmot_jax.covariance_learn).

    ``init_p0_velocity``, ``yaw_residual``, ``match_distance_m``, ``min_samples``, ``default_variance``:
    the PT-2020 estimate the fit starts from; ``match_distance_m`` is also the GT association's
    acceptance distance.
    """

    source: str = "learned"
    steps: int = 300  # Adam steps per class
    learning_rate: float = 0.05  # on the log-variances
    max_gap: Optional[int] = 1  # missed frames a sequence bridges; a longer gap starts a new one
    lanes: int = 64  # rows the sequences of a class are packed into (the vmapped axis)
    min_variance: float = 1.0e-6  # floor of every learned variance
    min_sequences: int = 5  # fewer sequences: the class keeps its initial estimate
    cache: bool = True  # reuse a fit cached under $MMOT_CACHE/covariances/<hash of data and settings>
    init_p0_velocity: str = "gt_motion"  # gt_motion | pt
    yaw_residual: str = "wrap"  # raw | wrap | mod_pi
    match_distance_m: float = 2.0
    min_samples: int = 10
    default_variance: float = 1.0

    def __post_init__(self) -> None:
        _require(self.steps >= 0, "covariance.steps", f"must be >= 0, got {self.steps}")
        _require(self.lanes >= 1, "covariance.lanes", f"must be >= 1, got {self.lanes}")
        _require(self.min_variance > 0, "covariance.min_variance", f"must be > 0, got {self.min_variance}")
        _require(self.max_gap is None or self.max_gap >= 0, "covariance.max_gap",
                 f"must be >= 0 or null, got {self.max_gap}")

    def initial_estimate(self) -> EstimateCovariance:
        """The settings of the PT-2020 estimate the fit starts from."""
        return EstimateCovariance(p0_velocity=self.init_p0_velocity, yaw_residual=self.yaw_residual,
                                  match_distance_m=self.match_distance_m, min_samples=self.min_samples,
                                  default_variance=self.default_variance)


CovarianceSettings = Union[PresetCovariance, EstimateCovariance, FileCovariance, LearnedCovariance]


# ---------------------------------------------------------------------------------------------
# Data


@dataclasses.dataclass
class WorldData:
    """conf/data/{tiny,small,medium,nuscenes}.yaml: a synthetic world preset (mmot_jax.data.world)."""

    name: str = WORLD
    preset: str = "tiny"
    seed: int = 0
    split: str = "val"
    train_split: str = "train"
    tune_split: str = "tune"  # held-out split for hyperparameter tuning (neither train_split nor split)
    cache_dir: Optional[str] = None  # null: $MMOT_CACHE/worlds (or .cache/worlds)
    has_velocity: bool = True
    scenes: Dict[str, int] = dataclasses.field(default_factory=dict)  # {split: number of scenes}
    world: Dict[str, Any] = dataclasses.field(default_factory=dict)  # WorldConfig overrides (nested)


@dataclasses.dataclass
class KittiData:
    """conf/data/kitti.yaml: KITTI tracking with PointRCNN detections."""

    name: str = KITTI
    root: Optional[str] = None  # null: mmot_jax.data.kitti.default_root()
    split: str = "val"
    category: str = "Car"  # Car | Pedestrian | Cyclist
    sequences: Optional[List[str]] = None  # e.g. ["0001"]
    train_split: str = "train"
    train_sequences: Optional[List[str]] = None  # explicit training sequences (null: train_split's)
    has_velocity: bool = False


@dataclasses.dataclass
class NuscenesJsonData:
    """conf/data/nuscenes_json.yaml: nuScenes-format detection + GT JSON files (and feature files)."""

    name: str = NUSCENES_JSON
    detections: Optional[str] = None
    gt: Optional[str] = None
    train_detections: Optional[str] = None
    train_gt: Optional[str] = None
    has_velocity: bool = True
    features: Optional[str] = None  # per-detection features .npz (learned modules)
    train_features: Optional[str] = None


DataSettings = Union[WorldData, KittiData, NuscenesJsonData]


# ---------------------------------------------------------------------------------------------
# Learned modules


@dataclasses.dataclass
class PairListSettings:
    """How a learned model tracks: G2 / G3 on each frame's candidate pairs only
    (:mod:`mmot_jax.nn.pair_lists`; tracking, not training). The fields of both model groups."""

    pair_list: bool = True  # false: the dense N x M form
    pair_budget: Optional[int] = None  # pairs per frame; null: sized from the data, no frame overflows
    pair_gate: Optional[float] = None  # list only D_mah < pair_gate x T (an approximation); null: all

    def __post_init__(self) -> None:
        _require(self.pair_budget is None or self.pair_budget > 0, "model.pair_budget",
                 f"expected a positive pair count or null, got {self.pair_budget}")
        _require(self.pair_gate is None or self.pair_gate > 0, "model.pair_gate",
                 f"expected a positive multiple of the gate or null, got {self.pair_gate}")


@dataclasses.dataclass
class LearnedModel(PairListSettings):
    """conf/model/learned*.yaml: :class:`mmot_jax.nn.modules.ModelConfig` less the feature sizes the
    data fixes (null: from the data's features), plus the checkpoint to track with."""

    mode: str = "2d3d"  # 3d | 2d3d
    use_dc: bool = True
    use_ti: bool = True
    ti_mode: str = "paper"  # paper: a G4 birth is reported at once | gate: G4 gates, min_hits confirms
    f3d_channels: Optional[int] = None
    f3d_size: Optional[int] = None
    f2d_dim: Optional[int] = None
    g1_hidden: int = 1536
    conv_channels: int = 256
    mlp_hidden: int = 128
    g4_score: bool = True  # G4 also reads the detection score (false: the paper's G4)
    checkpoint: Optional[str] = None


@dataclasses.dataclass
class NoModel(PairListSettings):
    """conf/model/none.yaml: the baseline, or a trained checkpoint with per-run switches (null: as
    trained)."""

    checkpoint: Optional[str] = None
    use_dc: Optional[bool] = None
    use_ti: Optional[bool] = None
    ti_mode: Optional[str] = None  # paper | gate (conf/model/learned.yaml); null: as in the checkpoint


ModelSettings = Union[LearnedModel, NoModel]


# ---------------------------------------------------------------------------------------------
# How a command runs and what it writes


@dataclasses.dataclass
class RunSettings:
    """``run``: the scene layout of the one compiled tracking call (and the sweep's grid layout)."""

    batch_mode: str = "chunk"  # chunk | vmap | map (mmot_jax.runner.batched)
    scene_chunk: int = 16  # scenes vectorised together by "chunk"
    grid_layout: str = "items"  # items | points (mmot_jax.experiments_lib.sweep_grid)
    grid_lanes: int = 2  # items: independent scans (one per core)
    pack_lanes: bool = True  # scenes of unequal length laid end to end in lanes (mmot_jax.lanes)

    def __post_init__(self) -> None:
        _require(self.batch_mode in BATCH_MODES, "run.batch_mode",
                 f"expected one of {BATCH_MODES}, got {self.batch_mode!r}")
        _require(self.scene_chunk >= 1, "run.scene_chunk", f"must be >= 1, got {self.scene_chunk}")
        _require(self.grid_layout in GRID_LAYOUTS, "run.grid_layout",
                 f"expected one of {GRID_LAYOUTS}, got {self.grid_layout!r}")
        _require(self.grid_lanes >= 1, "run.grid_lanes", f"must be >= 1, got {self.grid_lanes}")


@dataclasses.dataclass
class SweepSettings:
    """conf/sweep/*.yaml: a grid sweep (``mode: grid``) or a multirun summary (``mode: summarize``)."""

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

    def __post_init__(self) -> None:
        _require(self.mode in ("grid", "summarize"), "sweep.mode",
                 f"expected grid | summarize, got {self.mode!r}")
        _require(self.chunk_size is None or self.chunk_size >= 1, "sweep.chunk_size",
                 f"expected null or an integer >= 1, got {self.chunk_size}")


@dataclasses.dataclass
class TrackOutput:
    """``output`` of conf/track.yaml."""

    dir: Optional[str] = None  # null: the Hydra run dir
    summary: str = "summary.json"
    covariance: Optional[str] = "covariance.yaml"  # the covariances used (null: not written)


@dataclasses.dataclass
class TrainOutput:
    """``output`` of conf/train.yaml (and of the sweep's training)."""

    dir: Optional[str] = None
    checkpoints: str = "checkpoints"
    metrics: str = "train_metrics.json"


# ---------------------------------------------------------------------------------------------
# Training (mmot_jax.nn.train and mmot_jax.nn.pairs take these directly)


# unsafe_hash: hashable (a static jit argument) but not frozen, because OmegaConf makes a frozen
# dataclass's node read-only and Hydra could then not merge the group file onto it.
@dataclasses.dataclass(unsafe_hash=True)
class TrainConfig:
    """conf/train/*.yaml: training settings (paper defaults). The margins are traced in the step: no
    recompile to sweep them. ``threshold`` is the T the losses judge against: the YAML ties it to
    ``tracker.threshold``, so a sweep over T retrains against the same T."""

    seed: int = 0
    learning_rate: float = 1.0e-3
    stage1_epochs: int = 10
    stage2_epochs: int = 10
    batch_size: int = 16  # frame examples per step
    max_pos_weight: float = 100.0  # clip of the class-balancing weight n_neg / n_pos
    threshold: float = 11.0  # T of L_pos / L_neg
    c_contr: float = 6.0
    c_pos: float = 3.0
    c_neg: float = 3.0
    max_to_keep: Optional[int] = 2  # checkpoints kept (null: all)
    progress: bool = True  # tqdm bars with the running loss
    # Data-sufficiency guard (mmot_jax.nn.train.data_guard): with fewer positive training examples than
    # this, the module is trained but not used when tracking.
    min_positive_pairs: int = 600  # G2/G3 (distance combination): positive track-detection pairs
    min_positive_births: int = 30  # G4 (track initialisation): unmatched detections with target 1

    def __post_init__(self) -> None:
        _require(self.batch_size >= 1, "train.batch_size", f"must be >= 1, got {self.batch_size}")
        _require(self.stage1_epochs >= 0 and self.stage2_epochs >= 0, "train.stage*_epochs", "must be >= 0")
        _require(self.learning_rate > 0, "train.learning_rate", f"must be > 0, got {self.learning_rate}")


@dataclasses.dataclass(unsafe_hash=True)
class PairConfig:
    """``pairs``: how training pairs are recorded (defaults: the paper's 2 m association radius)."""

    match_radius: float = 2.0  # metres, GT association radius for K and for the G4 target
    record_gate: Optional[float] = None  # record a pair iff D_mah < this; None: every same-class pair
    # G4's target (mmot_jax.nn.pairs): free_gt = 1 iff near a GT object no live track holds (its
    # decision); near_gt = 1 iff near any same-class GT box (duplicates of tracked objects count real)
    init_target: str = "free_gt"

    def __post_init__(self) -> None:
        _require(self.init_target in ("free_gt", "near_gt"), "pairs.init_target",
                 f"must be free_gt or near_gt, got {self.init_target!r}")


@dataclasses.dataclass
class SweepOutput:
    """``output`` of conf/sweep.yaml (the grid report, the multirun summary, the sweep's training)."""

    dir: Optional[str] = None
    decimals: int = 3  # AMOTA etc. in the Markdown tables
    files: Dict[str, str] = dataclasses.field(default_factory=lambda: {
        "json": "sweep.json", "markdown": "sweep.md", "csv": "sweep.csv", "figure": "sweep.png"})
    summary_files: Dict[str, str] = dataclasses.field(default_factory=lambda: {
        "json": "summary.json", "markdown": "summary.md", "csv": "summary.csv",
        "figure": "summary_heatmap.png"})
    style: Dict[str, float] = dataclasses.field(default_factory=dict)  # mmot_jax.figures.FigureStyle fields
    checkpoints: str = "checkpoints"  # sweep.learned: OUT/<sweep.train_dir>/checkpoints
    metrics: str = "train_metrics.json"


@dataclasses.dataclass
class SweepJob:
    """The sweep command's own top-level keys."""

    progress: bool = False  # tqdm over the grid points' evaluations


# ---------------------------------------------------------------------------------------------
# The ablation job (conf/ablation.yaml)


@dataclasses.dataclass
class RowSettings:
    """``row``: what a conf/experiment/<row>.yaml may set."""

    label: Optional[str] = None  # null: the row's name
    learned: bool = False
    use_dc: bool = True
    use_ti: bool = True


@dataclasses.dataclass
class KittiTables:
    """``kitti``: the Table III layout."""

    tables: Dict[str, List[str]] = dataclasses.field(default_factory=dict)
    categories: List[str] = dataclasses.field(default_factory=lambda: ["Car", "Pedestrian", "Cyclist"])
    iou_threshold: str = "0.25"  # metrics/kitti.py key: 3D IoU of a true positive
    # {row: {category: [Hydra overrides]}} composed after the row's own config for that category
    category_overrides: Dict[str, Dict[str, List[str]]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class TableFormat:
    amota_decimals: int = 3  # AMOTA in [0, 1]
    kitti_decimals: int = 2  # sAMOTA / MOTA in percent


@dataclasses.dataclass
class BevFigure:
    scene: Optional[int] = None  # scene index into the tracked split; null: most GT tracks of the class
    class_name: str = "car"
    baseline_row: str = "pt_baseline"
    ours_row: str = "ours_2d3d"
    kitti_class_name: str = "Car"


@dataclasses.dataclass
class AblationFigures:
    enabled: bool = True
    dir: str = "figures"  # inside the run dir
    style: Dict[str, float] = dataclasses.field(default_factory=dict)
    bev: BevFigure = dataclasses.field(default_factory=BevFigure)
    bars: List[str] = dataclasses.field(default_factory=list)  # one bar chart per table present


@dataclasses.dataclass
class AblationOutput:
    dir: Optional[str] = None
    tables: str = "tables.json"
    summary: str = "ablation_summary.json"
    config: str = "config.yaml"
    rows: str = "rows"


@dataclasses.dataclass
class TuneSettings:
    """``tuning``: held-out tuning of every row's free tracker knobs (mmot_jax.experiments_lib.ablation_tune).

    Each row's knobs are chosen by one compiled grid sweep on ``split`` (neither the split the modules
    train on nor the reported split), then the row is evaluated once on the reported split.
    """

    per_class: bool = True  # nuScenes: each class takes its own best point (AMOTA averages the classes)
    # learned rows: also tune the baseline's rules (modules off) and keep the modules only if they score
    # higher on the tuning data (the held-out form of the data guard; the ablation sets the guard's
    # count thresholds, which were chosen on KITTI val, to 0)
    module_switch: bool = True
    # {tracker.distance: {axis: [values]}}: the grid of each distance (axes of sweep_grid.AXIS_NAMES)
    grids: Dict[str, Dict[str, List[Any]]] = dataclasses.field(default_factory=dict)
    # KITTI has no third split: k-fold cross-validation over the train sequences (covariances and
    # modules fitted on the other folds, knobs scored on the held-out fold, scores averaged)
    kitti_folds: int = 2
    kitti_grids: Dict[str, Dict[str, List[Any]]] = dataclasses.field(default_factory=dict)
    # KITTI: thresholds of the offline tracklet filter (mmot_jax.tracklet_filter, AB3DMOT's post-step),
    # tuned jointly with every grid point; [] keeps every tracklet (no filter)
    kitti_tracklet_min_score: List[float] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        _require(self.kitti_folds >= 2, "tuning.kitti_folds", f"must be >= 2, got {self.kitti_folds}")


@dataclasses.dataclass
class AblationSwitches:
    """``ablation``: the job's two switches."""

    tune: bool = True  # false: every row with its config's fixed knobs
    seeds: int = 1  # learned rows: train.seed, train.seed + 1, ... (tables: mean ± std over seeds)
    baseline: str = "pt_baseline"  # the row the others' gaps (and ordering claims) are measured against

    def __post_init__(self) -> None:
        _require(self.seeds >= 1, "ablation.seeds", f"must be >= 1, got {self.seeds}")


@dataclasses.dataclass
class AblationJob:
    """The ablation job's own top-level keys (conf/ablation.yaml documents them)."""

    tables: Dict[str, List[str]] = dataclasses.field(default_factory=dict)
    kitti: KittiTables = dataclasses.field(default_factory=KittiTables)
    row: RowSettings = dataclasses.field(default_factory=RowSettings)
    format: TableFormat = dataclasses.field(default_factory=TableFormat)
    cache_dir: str = ".cache/checkpoints"
    progress: bool = True
    figures: AblationFigures = dataclasses.field(default_factory=AblationFigures)
    ablation: AblationSwitches = dataclasses.field(default_factory=AblationSwitches)
    tuning: TuneSettings = dataclasses.field(default_factory=TuneSettings)


@dataclasses.dataclass
class SensitivityJob:
    """conf/sensitivity.yaml: where the learned modules pay off, over two world axes."""

    # overrides of conf/ablation.yaml applied to every cell (the world, schedule, seeds, rows)
    base: List[str] = dataclasses.field(default_factory=list)
    # feature informativeness k: the latent nuisance terms divided by k and the objectness shifts
    # multiplied by k (k = 1: the preset's world)
    informativeness: List[float] = dataclasses.field(default_factory=lambda: [0.5, 1.0, 2.0])
    covariances: List[str] = dataclasses.field(default_factory=lambda: ["estimate", "pt2020"])  # groups
    baseline: str = "pt_baseline"
    learned_rows: List[str] = dataclasses.field(default_factory=list)  # candidates for "best learned"
    progress: bool = True


@dataclasses.dataclass
class SensitivityOutput:
    dir: Optional[str] = None
    json: str = "sensitivity.json"
    figure: str = "sensitivity.png"
    cells: str = "cells"  # each cell's ablation run folder
