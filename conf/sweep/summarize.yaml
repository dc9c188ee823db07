# Collect the sweep.json of every job of a multirun into one table + heatmap (rows: job_key, columns:
# the jobs' 1-D in-job grid, e.g. T).   python experiments/sweep.py sweep=summarize sweep.dir=MULTIRUN_DIR
defaults:
  - optional /schema/sweep@_here_: sweep
  - _self_
mode: summarize
learned: false
axes: {}
chunk_size: 4  # grid points vmapped together (see conf/sweep/threshold.yaml)
pointwise: false
equality_atol: 1.0e-4  # metres: box / velocity tolerance of the pointwise check (decisions: bitwise)
train_dir: train
dir: ???  # the multirun folder (hydra.sweep.dir of the -m run)
job_key: train.c_contr
metric: amota
