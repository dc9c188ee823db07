# AB3DMOT (2020) baseline: cost -IoU_3D, Hungarian matching, a pair admissible iff IoU_3D > 0.1.
defaults:
  - optional /schema/tracker@_here_: tracker
  - _self_
distance: iou
matcher: hungarian
threshold: -0.1  # cost = -IoU < -0.1
centre_gate: null
max_age: 2
min_hits: 3
min_score: null
capacity: null  # sized from the detections (mmot_jax.lifecycle.sized_capacity)
