# python experiments/estimate_covariance.py data=kitti data.category=Car out=cov_car.yaml
# then: python experiments/track.py covariance=file covariance.path=cov_car.yaml
defaults:
  - data: kitti
  - covariance: estimate
  - _self_

out: covariance.yaml  # relative paths are taken from the directory the command was started in

# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
