# The learned modules G1-G4 (Chiu et al. 2021, §III-B/C), paper sizes. Feature sizes null = taken from
# the data's features (world: features.json; nuscenes_json: the .npz; kitti: the descriptor layout).
defaults:
  - optional /schema/model@_here_: learned
  - _self_
mode: 2d3d  # 3d (F_fused = F3D, no G1) | 2d3d (F_fused = G1(F2D) + F3D)
use_dc: true  # distance combination: G2 (feature distance) + G3 (alpha, beta)
use_ti: true  # track initialisation: G4 (birth iff P > 0.5)
# how G4's decision enters the life cycle (tracking only): paper = a track born by G4 is reported from
# its first frame (the decision replaces the min_hits probation); gate = G4 gates births, min_hits confirms
ti_mode: paper
f3d_channels: null
f3d_size: null
f2d_dim: null
g1_hidden: 1536
conv_channels: 256
mlp_hidden: 128
# G4 also reads the detection score, appended to its conv output (an extension of the paper: real
# detector features carry the confidence the score comes from; the synthetic latents and the KITTI
# descriptors' geometry do not). false: the paper's G4 on the fused feature alone.
g4_score: true
checkpoint: null  # set by experiments/track.py users: model.checkpoint=OUT/checkpoints
# G2 / G3 evaluated on each frame's candidate pairs (same class, active detection, live track) instead
# of all N x M pairs; the budget (pairs per frame) null = sized from the data so that no frame overflows
# (then the costs equal the dense form's); pair_gate: also require D_mah < pair_gate x T (faster with a
# small pair_budget, an approximation). Pairs that did not fit are counted (summary.json "pair_overflow").
pair_list: true
pair_budget: null
pair_gate: null
