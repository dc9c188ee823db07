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
