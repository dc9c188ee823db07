# nuScenes-format JSON files: detection results + the project's GT JSON (scene/frame order).
name: nuscenes_json
detections: null  # detection results JSON (required)
gt: null  # GT JSON giving scenes and frame order (required)
train_detections: null  # training-split files for covariance=estimate (else the fallback preset)
train_gt: null
has_velocity: true  # nuScenes detectors report velocity: observe dx, dy
