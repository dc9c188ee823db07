# The paper's 3D baseline (PT-2020): Mahalanobis distance, greedy matching, threshold T = 11.
defaults:
  - optional /schema/tracker@_here_: tracker
  - _self_
distance: mahalanobis  # mahalanobis | centre | iou | giou
matcher: greedy  # greedy | hungarian
threshold: 11.0  # admissible iff Mahalanobis distance < T
centre_gate: null  # only used by distance=centre
max_age: 2  # delete after this many consecutive misses
min_hits: 3  # hits before a track is reported (or frame index < min_hits)
min_score: null  # detections below this score are ignored (null keeps all: PointRCNN scores are logits)
capacity: null  # track slots M per scene; null: sized from the detections, no birth can overflow
