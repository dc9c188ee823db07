# @package _global_
# Ours, mode 3d, DC+TI: the learned modules of model.mode=3d tracking with use_dc=true, use_ti=true.
# The modules are trained once per mode (both switches on) and switched at tracking time, so the DC-only
# and TI-only rows reuse the DC+TI checkpoint (see mmot_jax/experiments_lib/ablation.py).
model:
  mode: 3d
row:
  label: Ours 3D (DC+TI)
  learned: true
  use_dc: true
  use_ti: true
