# KITTI tracking, PointRCNN detections (read in place; MMOT_KITTI_ROOT or ../shared/data/kitti).
defaults:
  - optional /schema/data@_here_: kitti
  - _self_
name: kitti
root: ${oc.env:MMOT_KITTI_ROOT,null}  # null: mmot_jax.data.kitti.default_root()
split: val  # sequences tracked: splits/<split>.txt
category: Car  # Car | Pedestrian | Cyclist
sequences: null  # optional explicit list, e.g. [0001], overriding the split's list
train_split: train  # split on which covariance=estimate estimates Q/R/P0
has_velocity: false  # PointRCNN has no velocity: the two velocity observation rows are switched off
