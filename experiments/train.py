"""Train the learned modules G1-G4 (two stages) on a dataset's train split.

    python experiments/train.py data=tiny model.mode=2d3d hydra.run.dir=OUT
        -> OUT/checkpoints/<epoch>/ (orbax), OUT/train_metrics.json
    python experiments/track.py data=tiny model.checkpoint=OUT/checkpoints hydra.run.dir=TRACK

``data=kitti`` trains on KITTI train in the descriptor mode (geometric + RRC cues, not deep features).
An interrupted run resumes from OUT/checkpoints when started again with the same hydra.run.dir.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from mmot_jax.config import to_settings  # (importing it registers the schemas before composing)
from mmot_jax.console import start_command
from mmot_jax.errors import clean_exit, run
from mmot_jax.experiments_lib.learned import run_train
from mmot_jax.settings import TrainOutput


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    s = to_settings(cfg, output=TrainOutput)
    run_train(s, s.output.dir or HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    run(main)
