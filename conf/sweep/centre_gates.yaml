# @package _global_
# CenterPoint-style tracker: scale every per-class centre gate of conf/tracker/centerpoint.yaml.
# (_global_ because it also switches the tracker group; the sweep settings live under ``sweep:``.)
defaults:
  - optional /schema/sweep@sweep: sweep
  - override /tracker: centerpoint
sweep:
  mode: grid
  learned: false
  axes:
    centre_gate_scale: {start: 0.25, stop: 2.0, num: 15}
  chunk_size: 4  # grid points vmapped together (see conf/sweep/threshold.yaml)
  pointwise: true
  equality_atol: 1.0e-4
  train_dir: train
  dir: null
  job_key: train.c_contr
  metric: amota
