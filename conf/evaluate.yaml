# python experiments/evaluate.py data=kitti data.split=val data.category=Car results_dir=RES hydra.run.dir=OUT
# python experiments/evaluate.py data=kitti ... metrics=[clear3d,hota2d,hota3d]
# python experiments/evaluate.py data=nuscenes_json data.gt=GT.json results=PRED.json hydra.run.dir=OUT
defaults:
  - data: kitti
  - _self_

results_dir: null  # KITTI: folder of <seq>.txt result files (KITTI tracking + score, 18 columns)
results: null  # nuScenes: tracking submission JSON
# KITTI: clear3d = AB3DMOT 3D-MOT metrics (keys "0.25", "0.5", "0.7"); hota2d = TrackEval's Kitti2DBox
# (the leaderboard's HOTA, CLEAR, IDF1 on 2D boxes; Car, Pedestrian); hota3d = the same steps on 3D IoU
metrics: [clear3d]
iou_thresholds: [0.25, 0.5, 0.7]  # KITTI: 3D IoU a true positive needs (AB3DMOT protocol)
allow_missing: true  # KITTI: a missing <seq>.txt is an empty sequence (listed); false: an error
output: metrics.json  # written in the Hydra run dir

# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
