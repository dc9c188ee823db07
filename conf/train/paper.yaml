# Two-stage training as in the paper (§III-D): Adam 1e-3, 10 epochs per stage.
defaults:
  - optional /schema/train@_here_: train
  - _self_
seed: 0
learning_rate: 0.001
stage1_epochs: 10
stage2_epochs: 10
batch_size: 16  # frame examples per jit-compiled step
max_pos_weight: 100.0  # class balancing: rare-class weight n_neg / n_pos, clipped
threshold: 11.0  # T of L_pos / L_neg (the tracker's Mahalanobis gate)
c_contr: 6.0
c_pos: 3.0
c_neg: 3.0
max_to_keep: 2
progress: true
# Data-sufficiency guard (mmot_jax.nn.train.data_guard): a module trained from fewer positive examples
# than this is trained but NOT used when tracking (the baseline rule runs instead; train_metrics.json
# "data_guard", one warning line, the ablation's row summary and a table note say so). Chosen between
# the counts of KITTI train (descriptor mode) where the learned switch failed and where it worked on val:
#   Cyclist: 364 positive pairs -> DC-only 42.54 sAMOTA (baseline 80.30); 17 positive births -> TI 0.00
#   Pedestrian: 1136 pairs -> DC-only 77.67 (baseline 76.19); 50 births -> TI-only 77.73
#   Car (+Van): 16575 pairs, 467 births; synthetic tiny world: 3270 pairs, 406 births.
# (roughly the geometric means of the failing and working counts; 0 turns the guard off)
min_positive_pairs: 600  # DC (G2 + G3): positive track-detection pairs (K = 0)
min_positive_births: 30  # TI (G4): unmatched detections with target 1 (pairs.init_target)
