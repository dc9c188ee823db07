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
# G2 / G3 evaluated on each frame's candidate pairs (same class, active detection, live track) instead
# of all N x M pairs; the budget (pairs per frame) null = sized from the data so that no frame overflows
# (then the costs equal the dense form's); pair_gate: also require D_mah < pair_gate x T (faster with a
# small pair_budget, an approximation). Pairs that did not fit are counted (summary.json "pair_overflow").
pair_list: true
pair_budget: null
pair_gate: null
