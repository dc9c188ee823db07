"""Parameters of the synthetic nuScenes-like world: layout, motion, detector and feature model.

Every number the generator uses lives here (or in a preset of ``mmot_jax.data.world``), so a world is
fully described by one ``WorldConfig`` and a seed. Per-class tables are keyed by the nuScenes tracking
class names (``mmot_jax.classes.NUSCENES_CLASSES``).

Units: metres, seconds, radians; "per frame" means per keyframe (0.5 s at 2 Hz).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

from mmot_jax.classes import NUSCENES_CLASS_RANGE, NUSCENES_CLASSES

# Bump whenever the generator's output for a given config changes: it is part of the cache key.
GENERATOR_VERSION = 1


def _per_class(**values) -> dict:
    missing = set(NUSCENES_CLASSES) - set(values)
    if missing:
        raise ValueError(f"per-class table misses {sorted(missing)}")
    return dict(values)


# PT-2020 R (MEGVII detections, nuScenes train), square roots of the variances, observation order
# x, y, z, yaw, l, w, h.  Copied from ../shared/reference/pt2020_nuscenes_covariances.json so the
# package does not depend on the shared folder at run time; tests check the copy against the file.
PT2020_R_STD: dict[str, tuple[float, ...]] = _per_class(
    bicycle=(0.232185, 0.224487, 0.136493, 1.137824, 0.164737, 0.108147, 0.113802),
    bus=(0.418885, 0.371738, 0.243870, 0.444916, 0.888073, 0.234679, 0.258537),
    car=(0.298335, 0.306790, 0.180706, 1.002675, 0.330345, 0.153596, 0.156689),
    motorcycle=(0.201316, 0.199726, 0.122952, 1.031711, 0.181412, 0.097856, 0.105643),
    pedestrian=(0.196349, 0.194193, 0.157547, 1.440550, 0.151211, 0.116768, 0.142530),
    trailer=(0.481955, 0.471479, 0.264694, 1.025492, 1.172398, 0.252087, 0.324051),
    truck=(0.385515, 0.380078, 0.232748, 0.855115, 0.832990, 0.234187, 0.278354),
)


@dataclasses.dataclass(frozen=True)
class LayoutConfig:
    """Road layout of a scene: a main road along the ego's heading and one crossing road."""

    origin_range: tuple[float, float] = (300.0, 2500.0)  # global x, y of the scene origin (map-like)
    lanes_per_direction: int = 2
    lane_width: float = 3.5
    parking_offset: float = 1.3  # parked row centre beyond the outer lane edge
    sidewalk_offset: float = 3.5  # sidewalk centre beyond the outer lane edge
    lot_depth: tuple[float, float] = (14.0, 42.0)  # parking lots: |lateral| band beside the road
    lot_row_pitch: float = 12.0  # lot rows across the road (fits a trailer parked perpendicular)
    lot_slot_pitch: float = 3.6  # lot slots along the road (side by side)
    lot_yaw_std: float = 0.05
    bike_lane_offset: float = 0.6  # bike lane centre beyond the outer lane edge
    sidewalk_jitter: float = 1.0  # +/- lateral spread of pedestrians on the sidewalk
    crosswalk_half_width: float = 6.0  # crosswalk extent either side of the crossing road's axis
    junction_window: tuple[float, float] = (-20.0, 40.0)  # junction position vs the ego's path
    span_margin: float = 70.0  # agents spawn this far behind the ego start / ahead of its end
    cross_half_length: float = 80.0  # crossing road extent either side of the main road
    ground_grade: float = 0.02  # max |slope| of the ground height along the road
    ground_z: tuple[float, float] = (-0.5, 1.5)  # ground height range at the scene origin


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    """Speed profiles, turns and walking behaviour."""

    substeps: int = 5  # integration steps per frame
    frame_interval_us: int = 500_000
    ego_speed: tuple[float, float] = (0.0, 12.0)
    lane_speed: tuple[float, float] = (3.0, 14.0)  # shared speed of a lane's queue
    lane_accel: tuple[float, float] = (-0.4, 0.4)  # m/s^2 slow drift of the cruise speed
    stop_prob: float = 0.4  # stop-and-go episode per lane / per agent
    stop_duration: tuple[float, float] = (1.0, 8.0)  # s standing still
    decel: tuple[float, float] = (1.5, 3.5)  # m/s^2 braking / re-acceleration
    queue_gap: tuple[float, float] = (3.0, 25.0)  # bumper-to-bumper gap in a lane queue
    turn_prob: float = 0.35  # a lane vehicle turns into the crossing road
    turn_radius: tuple[float, float] = (6.0, 14.0)
    sharp_turn_prob: float = 0.6  # motorcycles and bicycles: a sharp turn somewhere on their way
    sharp_turn_radius: tuple[float, float] = (2.5, 6.0)
    sharp_turn_angle: tuple[float, float] = (1.0, 2.6)  # |heading change| rad
    bike_speed: tuple[float, float] = (3.0, 7.0)
    moto_speed: tuple[float, float] = (5.0, 12.0)
    walk_speed: tuple[float, float] = (0.9, 1.7)
    walk_turns: float = 1.2  # mean heading-change events per walker per 20 s
    walk_turn_angle: tuple[float, float] = (0.3, 1.8)
    walk_turn_duration: tuple[float, float] = (0.5, 2.0)  # s
    standing_prob: float = 0.3  # a pedestrian group stands still
    group_size_mean: float = 0.8  # extra members of a pedestrian group (Poisson)
    group_size_max: int = 5
    group_spacing: tuple[float, float] = (0.55, 1.0)  # side-by-side spacing inside a group
    crossing_delay: tuple[float, float] = (0.0, 10.0)  # s a crossing group waits before walking
    wobble_std: float = 0.04  # pedestrian per-frame position wobble
    standing_yaw_std: float = 0.15  # heading jitter of standing pedestrians per frame
    rack_spacing: tuple[float, float] = (0.7, 1.2)  # parked bicycles / motorcycles in a rack
    rack_new_prob: float = 0.4  # each parked two-wheeler starts a new rack with this probability
    rack_yaw_std: float = 0.1
    group_yaw_std: float = 0.1  # member heading offset from the group heading
    group_forward_std: float = 0.2  # member offset along the group heading
    crosswalk_prob: float = 0.6  # crossing groups use the crosswalk at the junction (else jaywalk)
    crossing_turn_factor: float = 0.3  # crossing groups change heading less often than walkers
    walk_turn_slots: int = 3  # max heading-change events per walker
    first_timestamp_us: int = 1_533_000_000_000_000
    scene_spacing_us: int = 60_000_000  # timestamp gap between consecutive scenes


@dataclasses.dataclass(frozen=True)
class ClassConfig:
    """Per-class population, sizes and behaviour mix."""

    # Mean number of agents per scene (Poisson, times WorldConfig.density_scale).  Tuned so the
    # nuscenes preset has ~40 GT boxes per frame within the class ranges (world_stats reports it).
    count: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=60.0, pedestrian=31.0, truck=11.0, trailer=3.6, bus=2.6, motorcycle=6.5, bicycle=7.0))
    # Fractions over behaviours: lane (main road queue), cross (crossing road queue), parked (kerb
    # row), lot (parking lot slot), rack (parked cluster), bike (bike lane with sharp turns),
    # walk (sidewalk walkers), crossing (pedestrians crossing the road).
    behaviour: Mapping[str, Mapping[str, float]] = dataclasses.field(default_factory=lambda: _per_class(
        car={"lane": 0.35, "cross": 0.15, "parked": 0.25, "lot": 0.25},
        truck={"lane": 0.35, "cross": 0.15, "parked": 0.3, "lot": 0.2},
        bus={"lane": 0.5, "cross": 0.2, "parked": 0.3},
        trailer={"lane": 0.15, "parked": 0.45, "lot": 0.4},
        motorcycle={"bike": 0.55, "rack": 0.45},
        bicycle={"bike": 0.45, "rack": 0.55},
        pedestrian={"walk": 0.75, "crossing": 0.25},
    ))
    size_mean: Mapping[str, tuple[float, float, float]] = dataclasses.field(  # l, w, h
        default_factory=lambda: _per_class(
            car=(4.63, 1.95, 1.73), truck=(6.9, 2.5, 2.9), bus=(11.1, 2.95, 3.5),
            trailer=(11.0, 2.9, 3.8), pedestrian=(0.73, 0.67, 1.77), motorcycle=(2.1, 0.8, 1.45),
            bicycle=(1.7, 0.6, 1.3)))
    size_std: Mapping[str, tuple[float, float, float]] = dataclasses.field(
        default_factory=lambda: _per_class(
            car=(0.45, 0.18, 0.2), truck=(1.8, 0.35, 0.6), bus=(1.5, 0.2, 0.3),
            trailer=(3.0, 0.3, 0.5), pedestrian=(0.15, 0.12, 0.15), motorcycle=(0.25, 0.12, 0.2),
            bicycle=(0.2, 0.1, 0.15)))
    size_clip: tuple[float, float] = (0.6, 1.6)  # sizes stay within these multiples of the mean


@dataclasses.dataclass(frozen=True)
class OcclusionConfig:
    """Visibility = geometric (ray-shadow by nearer agents) x random episodes (buildings, vegetation)."""

    episode_rate: float = 0.5  # mean random occlusion episodes per agent per 40 frames
    episode_frames: tuple[int, int] = (1, 8)
    full_prob: float = 0.35  # an episode hides the object completely (no LiDAR points)
    partial_visibility: tuple[float, float] = (0.15, 0.7)
    min_depth_gap: float = 1.0  # an occluder must be this much nearer than the occluded object
    sensor_height: float = 1.84  # roof LiDAR height above the ground (nuScenes)
    # Share of the rays an occluder of the class blocks (glass, frames and gaps let points through).
    opacity: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=0.7, truck=0.9, bus=0.95, trailer=0.9, pedestrian=0.5, motorcycle=0.4, bicycle=0.25))


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """CenterPoint-like detector model."""

    # Position/size noise = r_scale x sqrt(PT-2020 R) (MEGVII): CenterPoint's errors are smaller.
    r_scale: float = 0.6
    # Non-flip yaw noise (rad); the pi-flip rate is derived so the total yaw variance matches
    # (r_scale^2 x R_yaw): p_flip = (r_scale^2 R_yaw - yaw_std^2) / pi^2.
    yaw_std: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=0.12, truck=0.12, bus=0.08, trailer=0.15, pedestrian=0.45, motorcycle=0.25, bicycle=0.3))
    # Velocity error per axis (m/s); mean L2 error (AVE) = std * sqrt(pi / 2) (CenterPoint ~0.3-1).
    vel_std: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=0.32, truck=0.4, bus=0.6, trailer=0.55, pedestrian=0.3, motorcycle=0.45, bicycle=0.35))
    noise_range_gain: tuple[float, float] = (0.7, 0.6)  # std factor = a + b * range / class_range
    noise_occlusion_gain: float = 0.5  # std factor *= 1 + gain * (1 - visibility)
    error_correlation: float = 0.5  # AR(1) coefficient of an object's detection error across frames
    detection_range: float = 54.0  # square half-size of the detector's BEV grid (ego frame)
    annotation_range: float = 60.0  # GT boxes are written within this BEV distance of the ego
    lidar_density: float = 4000.0  # expected points = density * (l + w) * h * visibility / range^2
    min_range: float = 1.5  # range floor in the point model
    p_max: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=0.97, truck=0.9, bus=0.9, trailer=0.7, pedestrian=0.95, motorcycle=0.9, bicycle=0.85))
    # Detection probability = p_max * (1 - exp(-points / pts_scale)): range, size and occlusion all
    # act through the LiDAR point count.
    pts_scale: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=3.0, truck=5.0, bus=6.0, trailer=12.0, pedestrian=2.0, motorcycle=3.0, bicycle=4.0))
    # Score logit = score_bias[c] + score_pts * log1p(points) - score_error * |pos error| / std + noise
    score_bias: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=-1.0, truck=-1.8, bus=-1.4, trailer=-2.4, pedestrian=-1.2, motorcycle=-1.6, bicycle=-2.0))
    score_pts: float = 0.7
    score_error: float = 0.3
    score_noise: float = 1.0
    # False positives.
    clutter_per_frame: float = 18.0  # Poisson mean of low-score clutter boxes per frame
    clutter_score_bias: float = -2.6
    clutter_class: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=0.35, pedestrian=0.3, truck=0.1, trailer=0.05, bus=0.03, motorcycle=0.07, bicycle=0.1))
    ghosts_per_scene: float = 6.0  # persistent FP objects (poles, bushes) near the road
    ghost_detect_prob: float = 0.6
    ghost_frames: tuple[int, int] = (2, 12)
    ghost_score_bias: float = -1.0
    ghost_area: tuple[float, float] = (45.0, 15.0)  # +/- along / across the road around the ego
    fp_height_std: float = 0.3  # clutter/ghost box centre height scatter around the ground
    duplicate_prob: float = 0.06  # near-duplicate box next to a true detection
    duplicate_offset: float = 0.8  # m, std of the duplicate's centre offset
    duplicate_score: tuple[float, float] = (0.2, 0.8)  # multiplies the true detection's score
    confusion_prob: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=0.01, truck=0.08, bus=0.0, trailer=0.0, pedestrian=0.0, motorcycle=0.06, bicycle=0.06))
    confusion_pairs: Mapping[str, str] = dataclasses.field(default_factory=lambda: {
        "car": "truck", "truck": "car", "motorcycle": "bicycle", "bicycle": "motorcycle"})
    max_boxes_per_sample: int = 500  # the nuScenes detection challenge's limit
    decimals: int = 4  # JSON float rounding (0.1 mm: well below every noise level)


@dataclasses.dataclass(frozen=True)
class LatentConfig:
    """Compact per-detection feature latents (expanded to F3D / F2D by ``features.FeatureSource``)."""

    dim3d: int = 16
    dim2d: int = 16
    class_similarity: float = 0.5  # share of an identity that is its class prototype
    # Identity persistence per frame (AR(1) coefficient); pedestrians drift fastest (pose change).
    persistence: Mapping[str, float] = dataclasses.field(default_factory=lambda: _per_class(
        car=0.985, truck=0.985, bus=0.99, trailer=0.99, pedestrian=0.75, motorcycle=0.95, bicycle=0.93))
    # Nuisance norm (identity norm = 1): 3D a + b * range / class_range + c * (1 - visibility);
    # 2D a + b * range / (class_range * sqrt(w * h)) + c * (1 - visibility) (blur of far/small boxes).
    nuisance3d: tuple[float, float, float] = (0.3, 0.6, 0.6)
    nuisance2d: tuple[float, float, float] = (0.25, 0.9, 0.6)
    objectness_shift3d: float = 0.12  # +/- along a fixed direction: real objects vs false positives
    objectness_shift2d: float = 0.09
    duplicate_nuisance: float = 0.3  # extra nuisance of a duplicate box's latent
    camera_count: int = 6  # 60 degrees each, nuScenes camera order (front, front-right, ...)
    camera_range: float = 55.0
    camera_min_visibility: float = 0.3


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Sizes of the expanded features (paper sizes by default)."""

    f3d_channels: int = 512
    f3d_spatial: int = 3
    f2d_dim: int = 1024


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Everything that determines a generated world (with the seed)."""

    frames: int = 40
    density_scale: float = 1.0
    layout: LayoutConfig = LayoutConfig()
    motion: MotionConfig = MotionConfig()
    classes: ClassConfig = ClassConfig()
    occlusion: OcclusionConfig = OcclusionConfig()
    detector: DetectorConfig = DetectorConfig()
    latent: LatentConfig = LatentConfig()
    features: FeatureConfig = FeatureConfig()

    @property
    def class_range(self) -> dict[str, float]:
        return dict(NUSCENES_CLASS_RANGE)


def config_to_dict(cfg: WorldConfig) -> dict:
    """JSON-able dict of a config (nested dataclasses and mappings)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_overrides(overrides: Mapping | None, base: WorldConfig | None = None) -> WorldConfig:
    """Apply nested overrides (``{"detector": {"r_scale": 0.5}, "frames": 20}``) to a config.

    Unknown keys raise ``KeyError`` naming the key (a typo must fail loudly).
    """
    return _replace(base or WorldConfig(), overrides or {}, "world")


def _replace(obj, overrides: Mapping, where: str):
    if not dataclasses.is_dataclass(obj):
        raise KeyError(f"{where}: not a config section")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in overrides.items():
        if key not in fields:
            raise KeyError(f"{where}.{key}: unknown world parameter; expected one of {sorted(fields)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _replace(current, value, f"{where}.{key}")
        elif isinstance(current, Mapping):
            merged = dict(current)
            for k, v in value.items():
                if k not in merged and set(merged) == set(NUSCENES_CLASSES):
                    raise KeyError(f"{where}.{key}.{k}: unknown class")
                merged[k] = dict(v) if isinstance(v, Mapping) else v
            changes[key] = merged
        elif isinstance(current, tuple):
            changes[key] = tuple(value)
        else:
            changes[key] = type(current)(value)
    return dataclasses.replace(obj, **changes)
