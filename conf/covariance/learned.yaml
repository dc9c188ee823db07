# Learn P0/Q/R on the training split of the SAME dataset by maximising the marginal (innovation)
# likelihood of the GT-associated detection sequences under the tracker's own filter
# (mmot_jax/covariance_learn.py). Starts from the PT-2020 estimate (covariance=estimate settings below),
# fitted once per data + settings and cached in ${MMOT_CACHE}/covariances/<hash>; summary.json holds
# the loss curve, the fit time and the initial and learned diagonals of every class.
defaults:
  - optional /schema/covariance@_here_: learned
  - _self_
source: learned
steps: 300  # Adam steps per class (one compiled scan)
learning_rate: 0.05  # on the log-variances
# Missed frames a sequence predicts through; a longer gap starts a new sequence, as the tracker deletes
# a track after tracker.max_age misses (max_age 2 bridges 1 frame). null: never cut.
max_gap: 1
lanes: 64  # rows the sequences of a class are packed into (vmapped)
min_variance: 1.0e-6  # floor of every learned variance
min_sequences: 5  # fewer sequences -> the class keeps its initial estimate (listed in fallbacks)
cache: true
# The initial estimate and the GT association (as covariance=estimate)
init_p0_velocity: gt_motion
yaw_residual: wrap
match_distance_m: 2.0
min_samples: 10
default_variance: 1.0
