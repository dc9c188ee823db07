# One job of a multirun over the G3 margins: retrain the learned modules with this job's train.c_contr /
# train.c_pos / train.c_neg, then sweep T with them (vmapped) on the val split.
#   python experiments/sweep.py -m sweep=margins train.c_contr=3,6,9 [hydra/launcher=joblib]
#   python experiments/sweep.py sweep=summarize sweep.dir=<the multirun dir>
defaults:
  - optional /schema/sweep@_here_: sweep
  - _self_
mode: grid
learned: true
axes:
  threshold: [4.0, 6.0, 8.0, 11.0, 14.0, 17.0, 20.0]  # a list: override with sweep.axes.threshold=[6,11]
chunk_size: 4  # grid points vmapped together (see conf/sweep/threshold.yaml)
pointwise: false  # the equality / timing check is the job of sweep=threshold
equality_atol: 1.0e-4  # metres: box / velocity tolerance of the pointwise check (decisions: bitwise)
train_dir: train
dir: null
job_key: train.c_contr
metric: amota
