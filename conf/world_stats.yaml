# python experiments/world_stats.py data=small|medium|tiny|nuscenes [split=val] hydra.run.dir=OUT
# writes OUT/stats.json and OUT/stats.md (the world's statistics report, acceptance 2 of issue 4).
defaults:
  - data: small
  - _self_
split: null  # null: data.split
seed: 0  # subsampling of feature pairs / probe rows
hydra:
  run:
    dir: outputs/world_stats/${data.preset}
  job:
    chdir: false

# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
