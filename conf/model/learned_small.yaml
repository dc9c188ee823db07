# The learned modules G1-G4 at the sizes of the synthetic presets' features (small / medium:
# F3D 64 x 3 x 3, F2D 128 + 6): G1 MLP 134 -> 256 -> 576, pairwise conv 64 channels, MLP hidden 64.
# The ablation job's default (conf/ablation.yaml); the paper's sizes: model=learned.
defaults:
  - learned
  - _self_
g1_hidden: 256
conv_channels: 64
mlp_hidden: 64
