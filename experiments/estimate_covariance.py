"""Estimate PT-2020 covariances on a dataset's train split and write a covariance config file.

python experiments/estimate_covariance.py data=kitti data.category=Car out=cov_car.yaml
python experiments/track.py data=kitti covariance=file covariance.path=cov_car.yaml hydra.run.dir=OUT
"""

from __future__ import annotations

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from mmot_jax.config import to_settings  # (importing it registers the schemas before composing)
from mmot_jax.console import start_command
from mmot_jax.errors import clean_exit, run
from mmot_jax.experiments_lib.track_command import run_estimate


@hydra.main(version_base="1.3", config_path="../conf", config_name="estimate_covariance")
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    run_estimate(to_settings(cfg), to_absolute_path(str(cfg.out)))


if __name__ == "__main__":
    run(main)
