# Slurm through hydra-submitit-launcher: one array task per job (an example to copy and edit).
#   python experiments/sweep.py -m hydra/launcher=slurm_example hydra.launcher.partition=cpu \
#       sweep=margins train.c_contr=2,4,6,8 data=nuscenes
# submitit_local (installed) runs the same jobs locally: hydra/launcher=submitit_local.
defaults:
  - submitit_slurm
  - _self_
partition: null  # your cluster's partition (e.g. hydra.launcher.partition=cpu)
timeout_min: 240
cpus_per_task: 8  # XLA on CPU uses every core of the task
mem_gb: 32
tasks_per_node: 1
nodes: 1
array_parallelism: 32
setup:  # shell lines run in each task before Python starts
  - export JAX_PLATFORMS=cpu
  - export OPENBLAS_NUM_THREADS=1
