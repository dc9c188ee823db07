# @package _global_
# PT-style 3D baseline (Chiu et al. 2020): Mahalanobis distance, greedy matching, T = 11, covariances
# estimated on the train split. The ablation config's defaults already are this tracker: no deltas
# beyond the row's label.
row:
  label: PT-style Mahalanobis (3D)
