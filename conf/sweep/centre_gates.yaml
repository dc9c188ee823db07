# CenterPoint-style tracker: scale every per-class centre gate of conf/tracker/centerpoint.yaml.
defaults:
  - sweep_schema
  - override /tracker: centerpoint
  - _self_
mode: grid
learned: false
axes:
  centre_gate_scale: {start: 0.25, stop: 2.0, num: 15}
chunk_size: null
pointwise: true
train_dir: train
dir: null
job_key: train.c_contr
metric: amota
