"""mmot_jax: a JAX functional probabilistic multi-modal 3D multi-object tracker.

Chiu, Li, Ambrus, Bohg, "Probabilistic 3D Multi-Modal, Multi-Object Tracking for Autonomous Driving",
ICRA 2021. The public API of the tracker core is re-exported here; the data formats
(``mmot_jax.data``), metrics (``mmot_jax.metrics.nuscenes`` / ``.kitti`` / ``.hota`` /
``.kitti_hota``) and learned modules (``mmot_jax.nn``) are imported from their subpackages.
"""

# First: importing mmot_jax.errors before JAX lets an entry point of experiments/ that is interrupted
# while still importing end with one line (mmot_jax.errors.guard_imports).
from mmot_jax.errors import InputError  # isort: split

from mmot_jax.covariance import Covariances, estimate, preset
from mmot_jax.distances import mahalanobis_matrix_table
from mmot_jax.geometry import giou_3d_matrix, iou_3d_matrix, iou_bev_matrix
from mmot_jax.kalman import innovation_table, inverse_cholesky_table, predict_table, update_table
from mmot_jax.lifecycle import TrackState
from mmot_jax.matching import greedy_match, hungarian_match
from mmot_jax.tracker import Hooks, init_state, step, track_batch, track_scene
from mmot_jax.types import (
    Detections,
    SceneGT,
    SceneMeta,
    TrackerConfig,
    TrackerParams,
    TrackOutputs,
    tracker_config,
    tracker_params,
)

__version__ = "0.1.0"

__all__ = [
    "Covariances",
    "Detections",
    "Hooks",
    "InputError",
    "SceneGT",
    "SceneMeta",
    "TrackOutputs",
    "TrackState",
    "TrackerConfig",
    "TrackerParams",
    "estimate",
    "giou_3d_matrix",
    "greedy_match",
    "hungarian_match",
    "init_state",
    "innovation_table",
    "inverse_cholesky_table",
    "iou_3d_matrix",
    "iou_bev_matrix",
    "mahalanobis_matrix_table",
    "predict_table",
    "preset",
    "step",
    "track_batch",
    "track_scene",
    "tracker_config",
    "tracker_params",
    "update_table",
]
