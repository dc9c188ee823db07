# Optional (needs hydra-ray-launcher: pip install hydra-ray-launcher, pulls ray, ~420 MB): run jobs as
# Ray tasks, on this machine or an existing Ray cluster (set hydra.launcher.ray.init.address=auto).
#   python experiments/sweep.py -m hydra/launcher=ray_local sweep=margins train.c_contr=3,6
defaults:
  - ray
  - _self_
ray:
  init:
    num_cpus: 2  # without it Ray sizes its pool from the machine (measured: needed on 2-core boxes)
  remote:
    num_cpus: 1
