# Short schedule for tests and the tiny preset (same losses, fewer epochs).
defaults:
  - paper
  - _self_
stage1_epochs: 2
stage2_epochs: 2
