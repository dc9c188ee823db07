# @package _global_
# CenterPoint-style baseline: velocity-compensated BEV centre distance, per-class gates (conf/tracker/centerpoint.yaml).
defaults:
  - override /tracker: centerpoint
row:
  label: CenterPoint-style (centre)
