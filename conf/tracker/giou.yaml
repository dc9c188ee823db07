# AB3DMOT (2022) baseline: cost -GIoU_3D, Hungarian matching, admissible iff GIoU_3D > -0.2 (its Car setting).
defaults:
  - optional /schema/tracker@_here_: tracker
  - _self_
distance: giou
matcher: hungarian
threshold: 0.2  # cost = -GIoU < 0.2
centre_gate: null
max_age: 2
min_hits: 3
min_score: null
capacity: null  # sized from the detections (mmot_jax.lifecycle.sized_capacity)
