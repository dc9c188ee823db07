# One job of a multirun over the G3 margins: retrain the learned modules with this job's train.c_contr /
# train.c_pos / train.c_neg, then sweep T with them (vmapped) on the val split.
#   python experiments/sweep.py -m sweep=margins train.c_contr=3,6,9 [hydra/launcher=joblib]
#   python experiments/sweep.py sweep=summarize sweep.dir=<the multirun dir>
defaults:
  - sweep_schema
  - _self_
mode: grid
learned: true
axes:
  threshold: {start: 4.0, stop: 20.0, num: 9}
chunk_size: null
pointwise: false  # the equality / timing check is the job of sweep=threshold
train_dir: train
dir: null
job_key: train.c_contr
metric: amota
