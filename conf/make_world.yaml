# python experiments/make_world.py preset=tiny|small|medium|nuscenes seed=S hydra.run.dir=OUT
# writes OUT/<split>/{detections.json, gt.json, features.npz, features.json, world.json}.
preset: tiny
seed: 0
splits: [train, val, test, tune]  # tune: held-out tuning split (its own seed stream)
scenes: {}   # optional per-split scene counts, e.g. {val: 10}
world: {}    # optional world-config overrides, e.g. {detector: {r_scale: 0.5}, density_scale: 0.8}
progress: true
hydra:
  run:
    dir: outputs/make_world/${preset}-s${seed}
  job:
    chdir: false

# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
