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

import mmot_jax.config  # noqa: F401  (registers the Hydra schemas before composing)
from mmot_jax.errors import clean_exit, run
from mmot_jax.nn.run import run_train


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
@clean_exit
def main(cfg: DictConfig) -> None:
    out_dir = cfg.output.dir or HydraConfig.get().runtime.output_dir
    run_train(cfg, out_dir)


if __name__ == "__main__":
    run(main)
