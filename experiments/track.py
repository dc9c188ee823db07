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

from mmot_jax.config import to_settings  # (importing it registers the schemas before composing)
from mmot_jax.console import start_command
from mmot_jax.errors import clean_exit, run
from mmot_jax.experiments_lib.track_command import run_track
from mmot_jax.settings import TrackOutput


@hydra.main(version_base="1.3", config_path="../conf", config_name="track")
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    s = to_settings(cfg, output=TrackOutput)
    run_track(s, s.output.dir or HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    run(main)
