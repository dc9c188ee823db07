# python experiments/sweep.py [sweep=threshold] [data=small] hydra.run.dir=OUT
#   -> OUT/sweep.json (every grid point's metrics, the best point overall and per class, timings of the
#      vmapped call vs the point-by-point loop, their equality), OUT/sweep.md, OUT/sweep.csv, OUT/sweep.png
# python experiments/sweep.py -m sweep=margins train.c_contr=3,6,9 [hydra/launcher=joblib]
#   -> one job per margin value, each retraining G3 and sweeping T with the learned modules
# python experiments/sweep.py sweep=summarize sweep.dir=MULTIRUN_DIR hydra.run.dir=OUT
#   -> OUT/summary.{json,md,csv}, OUT/summary_heatmap.png (e.g. T x C_contr -> AMOTA)
# Options of the sweep group: conf/sweep/*.yaml (threshold, gate_score, centre_gates, margins,
# summarize; optuna and the launchers in conf/hydra/launcher/ need their Hydra plugins).
defaults:
  - data: small
  - tracker: mahalanobis
  - covariance: estimate
  - model: learned
  - train: quick
  - sweep: threshold
  - _self_

# Training examples for sweep.learned=true (as conf/train.yaml).
pairs:
  match_radius: 2.0  # metres: GT association radius of the pair labels and of the G4 targets
  # record a pair iff its Mahalanobis distance < this; null: every same-class pair (the paper's
  # "pairs at every frame"; a gate re-weights L_neg towards hard negatives: see mmot_jax/nn/pairs.py)
  record_gate: null
  # G4's target: free_gt = 1 iff the unmatched detection is near a GT object no live track holds (the
  # decision G4 makes; a duplicate of a tracked object is 0); near_gt = 1 iff near any same-class GT box
  init_target: free_gt

run:
  batch_mode: map  # scenes of the whole-batch tracker (pointwise check, points layout): lax.map | vmap
  # How the grid call lays out G points x S scenes (mmot_jax/experiments_lib/sweep_grid.py). items: the
  # (point, scene) pairs scanned one by one in grid_lanes independent scans (the cores); points: chunks
  # of sweep.chunk_size points vmapped together. Their measured costs: benchmarks/RESULTS.md.
  grid_layout: items
  grid_lanes: 2
progress: false  # tqdm over the grid points' evaluations

output:
  dir: null  # null: the Hydra run dir (hydra.run.dir=OUT)
  decimals: 3  # AMOTA etc. in the Markdown tables
  files: {json: sweep.json, markdown: sweep.md, csv: sweep.csv, figure: sweep.png}
  summary_files: {json: summary.json, markdown: summary.md, csv: summary.csv, figure: summary_heatmap.png}
  style: {width_in: 8.0, height_in: 5.0, dpi: 100}
  checkpoints: checkpoints  # sweep.learned: OUT/<sweep.train_dir>/checkpoints (mmot_jax.experiments_lib.learned.run_train)
  metrics: train_metrics.json

# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
