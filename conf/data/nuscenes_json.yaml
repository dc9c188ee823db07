# nuScenes-format JSON files: detection results + the project's GT JSON (scene/frame order).
defaults:
  - optional /schema/data@_here_: nuscenes_json
  - _self_
name: nuscenes_json
detections: null  # detection results JSON (required)
gt: null  # GT JSON giving scenes and frame order (required)
train_detections: null  # training-split files for covariance=estimate (else the fallback preset)
train_gt: null
has_velocity: true  # nuScenes detectors report velocity: observe dx, dy
features: null  # per-detection features .npz of `detections` (learned modules; mmot_jax/data/features.py)
train_features: null  # the same for the training split (experiments/train.py)
