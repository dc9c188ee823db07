# CenterPoint-style baseline: velocity-compensated BEV centre distance with per-class gates (metres),
# greedy matching. Gates from CenterPoint's nuScenes tracker (shared/reference, per 0.5 s keyframe);
# KITTI's cyclist takes the bicycle gate. Life cycle kept as PT's so only the distance differs.
defaults:
  - optional /schema/tracker@_here_: tracker
  - _self_
distance: centre
matcher: greedy
threshold: 0.0  # unused by distance=centre (the per-class gate decides)
centre_gate: {car: 4.0, truck: 4.0, bus: 5.5, trailer: 3.0, pedestrian: 1.0, motorcycle: 13.0, bicycle: 3.0,
  cyclist: 3.0}
max_age: 2
min_hits: 3
min_score: null
capacity: null  # sized from the detections (mmot_jax.lifecycle.sized_capacity)
