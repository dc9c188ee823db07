# Synthetic nuScenes-like world, preset "small" (40/20/10/20 train/val/test/tune scenes, nuScenes-like density, features 64x3x3 / 128+6: the ablation job's default).
# Generated on first use into cache_dir (keyed by a hash of preset, scene count, world config, seed,
# generator version) by mmot_jax.data.world.ensure_split, then read through the nuScenes JSON path.
defaults:
  - optional /schema/data@_here_: world
  - _self_
name: world
preset: small
seed: 0
split: val  # tracked split
train_split: train  # split on which covariance=estimate estimates Q/R/P0 and the learned modules train
tune_split: tune  # held-out split for choosing tracker hyperparameters (neither train_split nor split)
cache_dir: ${oc.env:MMOT_CACHE,.cache}/worlds
has_velocity: true  # the synthetic CenterPoint-like detector reports velocity
scenes: {}  # optional per-split scene counts overriding the preset, e.g. {val: 10}
world: {}  # optional WorldConfig overrides (mmot_jax/data/synthetic_config.py), e.g. {detector: {r_scale: 0.5}}
