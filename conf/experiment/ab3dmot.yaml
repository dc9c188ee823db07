# @package _global_
# AB3DMOT-style baseline: cost -IoU_3D, Hungarian matching (conf/tracker/iou.yaml).
defaults:
  - override /tracker: iou
row:
  label: AB3DMOT-style (3D IoU)
