# @package _global_
# Optional (needs hydra-optuna-sweeper, not installed by default): Bayesian search over the margins
# instead of a grid; each trial is one sweep=margins job and returns its best overall AMOTA.
#   python experiments/sweep.py -m sweep=optuna
# hydra-optuna-sweeper 1.3.0 pins optuna < 3; its sqlite storage needs sqlalchemy < 2 (in-memory works).
defaults:
  - margins@sweep  # the sweep settings of conf/sweep/margins.yaml
  - override /hydra/sweeper: optuna
hydra:
  sweeper:
    direction: maximize
    study_name: margins
    n_trials: 20
    n_jobs: 1
    params:
      train.c_contr: interval(1.0, 12.0)
      train.c_pos: interval(0.5, 6.0)
      train.c_neg: interval(0.5, 6.0)
