# AB3DMOT (2022) cyclist baseline: cost = 3D distance between the detection's and the predicted track's
# centres (its `dist_3d`), Hungarian matching, admissible iff < 6 m (AB3DMOT_libs/model.py get_param,
# KITTI PointRCNN Cyclist: min_hits 3, max_age 4).
defaults:
  - optional /schema/tracker@_here_: tracker
  - _self_
distance: dist3d
matcher: hungarian
threshold: 6.0  # metres
centre_gate: null
max_age: 4
min_hits: 3
min_score: null
capacity: null  # sized from the detections (mmot_jax.lifecycle.sized_capacity)
