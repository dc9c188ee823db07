# python experiments/sensitivity.py hydra.run.dir=OUT  -> OUT/sensitivity.json, OUT/sensitivity.png
# Where the learned modules pay off (mmot_jax/experiments_lib/sensitivity.py): one tuned ablation run per
# cell of feature informativeness x covariance, the gap of the best learned row (chosen by its tuning
# score) to the tuned baseline in overall AMOTA on the reported split, with its seed spread.
# Overrides of conf/ablation.yaml applied to every cell: a reduced small world (20/10/10 scenes),
# the 2 + 2 epoch schedule, 2 seeds, only the Table IV rows without the TI-only ones, no figures.
base:
  - data=small
  - ++data.scenes={train:20,val:10,tune:10}
  - train=quick
  - ablation.seeds=2
  - ~tables.table1  # Table I's baselines (IoU, centre) are not part of the study
  - tables={table4:[pt_baseline,ours_3d_dc,ours_3d,ours_2d3d_dc,ours_2d3d]}
  - figures.enabled=false
informativeness: [0.5, 1.0, 2.0]  # k: latent nuisance / k, objectness shift * k (1: the preset); e.g. [0.5,1.0,2.0,4.0] for a wider axis
covariances: [estimate, pt2020]  # the covariance group of every row (one axis value each)
baseline: pt_baseline
learned_rows: [ours_3d_dc, ours_3d, ours_2d3d_dc, ours_2d3d]  # "best learned row" candidates
progress: true
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax  # JAX's persistent compilation cache (null: off)
output:
  dir: null  # null: the Hydra run dir
  json: sensitivity.json
  figure: sensitivity.png
  cells: cells
