# Load covariances from a file written by experiments/estimate_covariance.py (layout of pt2020.yaml).
defaults:
  - optional /schema/covariance@_here_: file
  - _self_
source: file
path: ???
