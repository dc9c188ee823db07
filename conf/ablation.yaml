# python experiments/ablation.py hydra.run.dir=OUT
#   -> OUT/tables.json {"table1": {row: {"overall": amota, class: amota}}, "table4": {...}},
#      OUT/table1.md, OUT/table4.md, OUT/table*.csv, OUT/config.yaml, OUT/figures/*.png, OUT/rows/<row>/
# python experiments/ablation.py data=kitti hydra.run.dir=OUT
#   -> OUT/tables.json {"table3": {row: {"sAMOTA", "MOTA", <category>: {"sAMOTA", "MOTA"}}}}, OUT/table3.md
# python experiments/ablation.py data=nuscenes hydra.run.dir=OUT   (the nuScenes-sized world)
#
# Every row is conf/experiment/<row>.yaml (deltas only), composed on top of THIS config with the
# command line's overrides, so a row equals `experiments/track.py` + `experiments/evaluate.py` run with
# the same groups. Learned rows train through mmot_jax.experiments_lib.learned.run_train, cached under cache_dir by a
# hash of everything that determines the weights (data, covariance, baseline tracker, model, train, pairs).
defaults:
  - data: small  # 40/20 train/val scenes: the default that fits 15 min on 2 cores; data=tiny (tests),
  # data=medium (~2.5x the training: over 15 min on 2 cores) | nuscenes (paper-sized) for larger worlds
  - tracker: mahalanobis
  - covariance: estimate
  - model: learned_small  # the modules at the presets' feature sizes; model=learned: the paper's sizes
  - train: paper  # the paper's 10 + 10 epochs; train=quick: 2 + 2
  - _self_

# Table layouts: rows (conf/experiment names), in print order. A row shared by two tables runs once.
tables:
  table1: [ab3dmot, pt_baseline, centerpoint, ours_3d, ours_2d3d]
  table4: [pt_baseline, ours_3d_dc, ours_3d_ti, ours_3d, ours_2d3d_dc, ours_2d3d_ti, ours_2d3d]
# data=kitti: the paper's Table III layout (KITTI val, trained / estimated on KITTI train only).
kitti:
  tables:
    table3: [pt_baseline, ab3dmot, ours_2d3d]
  categories: [Car, Pedestrian, Cyclist]
  iou_threshold: "0.25"  # metrics/kitti.py key: 3D IoU of a true positive (AB3DMOT's sAMOTA/MOTA setting)
  # {row: {category: [overrides]}} after the row's config. AB3DMOT's code picks its association per
  # category (AB3DMOT_libs/model.py get_param, PointRCNN detections): GIoU_3D > -0.2, Hungarian for Car;
  # GIoU_3D > -0.4, greedy, min_hits 1, max_age 4 for Pedestrian; 3D centre distance < 6 m, Hungarian,
  # max_age 4 for Cyclist (small boxes seldom overlap after a frame of motion).
  category_overrides:
    ab3dmot:
      Car: [tracker=giou, "row.label='AB3DMOT-style (its per-category association)'"]
      Pedestrian: [tracker=giou, tracker.matcher=greedy, tracker.threshold=0.4, tracker.min_hits=1,
                   tracker.max_age=4, "row.label='AB3DMOT-style (its per-category association)'"]
      Cyclist: [tracker=dist3d, "row.label='AB3DMOT-style (its per-category association)'"]

ablation:
  tune: true  # every row's free knobs tuned on held-out data (`tuning`); false: the configs' fixed knobs
  seeds: 1  # learned rows trained with train.seed, +1, ...: tables print mean ± std over the seeds
  baseline: pt_baseline  # the row the others' gaps and ordering claims are measured against

# Held-out tuning (mmot_jax/experiments_lib/ablation_tune.py): per row ONE compiled grid sweep on the
# world's data.tune_split (never the split the modules train on, never the reported split), each class taking its
# best point; then one tracking of the reported split at the chosen knobs. A grid per tracker.distance.
tuning:
  per_class: true
  grids:
    mahalanobis: {threshold: [8.0, 11.0, 14.0], min_hits: [1, 3], max_age: [2, 3], min_score: [0.0, 0.1]}
    centre: {centre_gate_scale: [0.75, 1.0, 1.5], min_hits: [1, 3], max_age: [2, 3], min_score: [0.0, 0.1]}
    iou: {threshold: [-0.3, -0.1, -0.01], min_hits: [1, 3], max_age: [2, 3], min_score: [0.0, 0.1]}
    giou: {threshold: [-0.2, 0.2, 0.6], min_hits: [1, 3], max_age: [2, 3], min_score: [0.0, 0.1]}
    dist3d: {threshold: [2.0, 4.0, 6.0], min_hits: [1, 3], max_age: [2, 3], min_score: [0.0, 0.1]}
  # KITTI has no third split: kitti_folds-fold cross-validation over the train sequences (covariances and
  # modules fitted on the other folds, each grid point scored by sAMOTA on the held-out fold, averaged).
  # PointRCNN scores are logits: -1e9 keeps every detection.
  kitti_folds: 2
  # the offline tracklet filter (mmot_jax/tracklet_filter.py: a track whose mean score is under the
  # threshold is deleted from every frame: AB3DMOT's KITTI post-step trk_conf_threshold.py), tuned
  # jointly with each grid point for every row when given, e.g. [-0.5,0.0,0.5,1.0,2.0,3.0] (PointRCNN
  # scores are logits: the train split's Cyclist / Pedestrian median is 0.2-0.25); [] (default): off
  kitti_tracklet_min_score: []
  kitti_grids:
    mahalanobis: {threshold: [8.0, 11.0, 14.0], min_hits: [1, 3], max_age: [2, 3], min_score: [-1.0e9, 0.0]}
    iou: {threshold: [-0.25, -0.1, -0.01], min_hits: [1, 3], max_age: [2, 3], min_score: [-1.0e9, 0.0]}
    centre: {centre_gate_scale: [0.75, 1.0, 1.5], min_hits: [1, 3], max_age: [2, 3], min_score: [-1.0e9, 0.0]}
    # the life-cycle axes are the same for every distance: each row gets the same chance
    giou: {threshold: [-0.2, 0.2, 0.6], min_hits: [1, 3], max_age: [2, 3], min_score: [-1.0e9, 0.0]}
    dist3d: {threshold: [4.0, 6.0, 8.0], min_hits: [1, 3], max_age: [2, 3], min_score: [-1.0e9, 0.0]}

# What a row may set (conf/experiment/<row>.yaml): a label, whether it tracks with the learned modules
# of model.mode, and the tracking-time switches of those modules.
row:
  label: null  # null: the row's name
  learned: false
  use_dc: true
  use_ti: true

# Training examples recorded with the baseline tracker on the train split (as conf/train.yaml).
pairs:
  match_radius: 2.0  # metres: GT association radius of the pair labels and of the G4 targets
  # record a pair iff its Mahalanobis distance < this; null: every same-class pair (the paper's
  # "pairs at every frame"; a gate re-weights L_neg towards hard negatives: see mmot_jax/nn/pairs.py)
  record_gate: null
  # G4's target: free_gt = 1 iff the unmatched detection is near a GT object no live track holds (the
  # decision G4 makes; a duplicate of a tracked object is 0); near_gt = 1 iff near any same-class GT box
  init_target: free_gt

# Every row starts at 256 track slots (the tuned knobs keep many tentative tracks alive: 128 overflowed
# on small/val) and is tracked again at twice the capacity while a new track does not fit (summary.json
# rows.<row>.capacity): no row is scored with part of its output dropped.
tracker:
  capacity: 256
run:
  batch_mode: map  # as conf/track.yaml: lax.map over scenes in the one compiled call (vmap: track_batch)
format:
  amota_decimals: 3  # AMOTA in [0, 1]
  kitti_decimals: 2  # sAMOTA / MOTA in percent

cache_dir: ${oc.env:MMOT_CACHE,.cache}/checkpoints  # <cache_dir>/<hash>/{checkpoints,train_metrics.json}
# JAX persistent compilation cache (mmot_jax.compile_cache); null: off (or MMOT_JAX_CACHE=off)
jax_cache: ${oc.env:MMOT_CACHE,.cache}/jax
progress: true  # tqdm over the rows (and the training bars)

figures:
  enabled: true
  dir: figures  # inside the run dir
  style: {width_in: 8.0, height_in: 5.0, dpi: 100}
  bev:
    scene: null  # scene index into the tracked split; null: the scene with most GT tracks of the class
    class_name: car  # nuScenes class (KITTI: the first category)
    baseline_row: pt_baseline
    ours_row: ours_2d3d
    kitti_class_name: Car
  bars: [table1, table4, table3]  # one grouped bar chart (AMOTA / sAMOTA per class) per table present

output:
  dir: null  # null: the Hydra run dir (hydra.run.dir=OUT)
  tables: tables.json
  summary: ablation_summary.json
  config: config.yaml
  rows: rows  # per-row results, summary.json, metrics.json, resolved row config
