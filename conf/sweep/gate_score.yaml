# A 2-D grid: threshold T x detection min score (both traced leaves), heatmap of AMOTA.
defaults:
  - optional /schema/sweep@_here_: sweep
  - _self_
mode: grid
learned: false
axes:
  threshold: {start: 4.0, stop: 20.0, num: 9}
  min_score: [0.0, 0.05, 0.1, 0.2, 0.3]
chunk_size: 4  # grid points vmapped together (see conf/sweep/threshold.yaml)
pointwise: true
equality_atol: 1.0e-4  # metres: box / velocity tolerance of the pointwise check (decisions: bitwise)
train_dir: train
dir: null
job_key: train.c_contr
metric: amota
