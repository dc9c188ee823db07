# python experiments/train.py data=<world preset | kitti> model.mode=3d|2d3d hydra.run.dir=OUT
#   -> OUT/checkpoints (orbax: params + optimizer state + config per epoch), OUT/train_metrics.json
# then: python experiments/track.py ... model.checkpoint=OUT/checkpoints
defaults:
  - data: tiny
  - tracker: mahalanobis
  - covariance: estimate
  - model: learned
  - train: paper
  - _self_

pairs:  # training examples recorded by running the baseline tracker on the train split (§III-D)
  match_radius: 2.0  # metres: GT association radius of the pair labels and of the G4 targets
  # record a pair iff its Mahalanobis distance < this; null: every same-class pair (the paper's
  # "pairs at every frame"; a gate re-weights L_neg towards hard negatives: see mmot_jax/nn/pairs.py)
  record_gate: null
  # G4's target: free_gt = 1 iff the unmatched detection is near a GT object no live track holds (the
  # decision G4 makes; a duplicate of a tracked object is 0); near_gt = 1 iff near any same-class GT box
  init_target: free_gt

output:
  dir: null  # null: the Hydra run dir (hydra.run.dir=OUT)
  checkpoints: checkpoints
  metrics: train_metrics.json

# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
