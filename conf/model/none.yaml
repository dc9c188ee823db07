# No learned modules: the baseline tracker. experiments/track.py ... model.checkpoint=OUT/checkpoints
# tracks with the modules trained by experiments/train.py; use_dc / use_ti switch them off per run
# (null: as trained) — the ablation rows DC only / TI only / both of the paper's Table IV.
defaults:
  - optional /schema/model@_here_: none
  - _self_
checkpoint: null
use_dc: null
use_ti: null
ti_mode: null  # paper | gate (see conf/model/learned.yaml); null: as in the checkpoint
