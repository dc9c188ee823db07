# The Mahalanobis threshold T: 64 values, one compiled vmapped call over T x scenes, every point
# evaluated (nuScenes AMOTA overall + per class), plus the same points one by one for the timing and
# the equality check.
defaults:
  - optional /schema/sweep@_here_: sweep
  - _self_
mode: grid  # grid: track + evaluate a parameter grid | summarize: collect a multirun (conf/sweep/summarize.yaml)
learned: false  # true: track with the learned modules (trained first unless model.checkpoint is set)
axes:  # axis -> list of values or {start, stop, num} (inclusive); several axes = their Cartesian product
  threshold: {start: 1.0, stop: 32.0, num: 64}
# run.grid_layout=points only: grid points vmapped together, the chunks scanned in the same call. 1: no
# vmap; null: all points at once (costs: benchmarks/RESULTS.md).
chunk_size: 4
pointwise: true  # also run the points one by one (timing + bitwise equality in sweep.json)
equality_atol: 1.0e-4  # metres: box / velocity tolerance of the pointwise check (decisions: bitwise)
train_dir: train  # learned: where the modules are trained, inside the run dir
dir: null  # summarize only: the multirun folder
job_key: train.c_contr  # summarize only: the multirun override along the heatmap's rows
metric: amota  # summarize only: the overall metric of the cells
