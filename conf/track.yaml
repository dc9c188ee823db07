# python experiments/track.py data=kitti data.split=val data.category=Car hydra.run.dir=OUT
# python experiments/track.py data=nuscenes_json data.detections=DET.json data.gt=GT.json hydra.run.dir=OUT
defaults:
  - data: kitti
  - tracker: mahalanobis
  - covariance: estimate
  - model: none  # model=learned model.checkpoint=DIR tracks with G1-G4 (experiments/train.py)
  - _self_

output:
  dir: null  # null: the Hydra run dir (hydra.run.dir=OUT)
  summary: summary.json
  covariance: covariance.yaml  # the covariances used, in the covariance-file layout (null: not written)

run:
  # chunk: mmot_jax.tracker.track_batch, scene_chunk scenes vmapped together, chunks in sequence;
  # vmap: the whole batch vectorised at once; map: one scene at a time (lax.map). Same outputs.
  batch_mode: chunk
  scene_chunk: 16
  # scenes of unequal length (KITTI) laid end to end in lanes, each from a fresh table (mmot_jax.lanes):
  # the same outputs, 2.7x fewer scanned frames on KITTI val; false: every scene padded to the longest
  pack_lanes: true

# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
