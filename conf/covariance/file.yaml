# Load covariances from a file written by experiments/estimate_covariance.py (layout of pt2020.yaml).
source: file
path: ???
