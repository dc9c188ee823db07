"""Track a dataset split with the PT-2020 tracker and write results + summary.json.

    python experiments/track.py data=kitti data.split=val data.category=Car hydra.run.dir=OUT
        -> OUT/results/<seq>.txt (KITTI tracking + score), OUT/summary.json
    python experiments/track.py data=nuscenes_json data.detections=DET.json data.gt=GT.json hydra.run.dir=OUT
        -> OUT/results.json (nuScenes tracking submission), OUT/summary.json

Covariances default to an estimate on the same dataset's train split (conf/covariance/estimate.yaml);
``covariance=pt2020`` or ``covariance=file covariance.path=...`` choose a preset or a written file.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

import mmot_jax.config  # noqa: F401  (registers the Hydra schemas before composing)
from mmot_jax.errors import clean_exit, run
from mmot_jax.pipeline import run_track


@hydra.main(version_base="1.3", config_path="../conf", config_name="track")
@clean_exit
def main(cfg: DictConfig) -> None:
    out_dir = cfg.output.dir or HydraConfig.get().runtime.output_dir
    run_track(cfg, out_dir)


if __name__ == "__main__":
    run(main)
