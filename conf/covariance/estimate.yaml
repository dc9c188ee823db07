# Estimate P0/Q/R on the training split of the SAME dataset before tracking (PT-2020 method,
# mmot_jax/covariance.py). KITTI: the 10 train sequences of data.train_split; nuscenes_json: the files
# data.train_detections / data.train_gt (without them the run falls back to the `fallback` preset and
# summary.json says so). Never estimated on the split that is tracked.
defaults:
  - optional /schema/covariance@_here_: estimate
  - pt2020@fallback  # the preset used when the dataset has no train split (conf/covariance/pt2020.yaml)
  - _self_
source: estimate
# P0 velocity block: gt_motion = mean square of the GT per-frame motion on train (the prior of a new
# object's velocity; reaches AB3DMOT's level on KITTI Car), pt = variance of the frame-to-frame change
# of the detection error (PT-2020's value; too tight a gate for the second detection of a moving car).
p0_velocity: gt_motion
# Heading residual det - GT for R and P0: raw (PT's script: plain subtraction), wrap ([-pi, pi)),
# mod_pi ([-pi/2, pi/2], the residual the tracker's distance uses).
yaw_residual: wrap
match_distance_m: 2.0  # Hungarian BEV centre-distance acceptance (PT)
min_samples: 10  # fewer -> the statistic pooled over classes (counted, warned)
default_variance: 1.0  # last resort when even the pool is too small
