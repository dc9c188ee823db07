# Parallel jobs on this machine (hydra-joblib-launcher): one process per job, JAX imports fine inside.
#   python experiments/sweep.py -m hydra/launcher=local_parallel sweep=margins train.c_contr=3,6
# Each process runs XLA's own thread pool: on 2 cores keep n_jobs <= 2.
defaults:
  - joblib
  - _self_
n_jobs: 2
