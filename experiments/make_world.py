"""Generate the synthetic nuScenes-like world's splits in the nuScenes formats.

    python experiments/make_world.py preset=tiny|small|medium|nuscenes seed=S hydra.run.dir=OUT

writes OUT/<split>/detections.json, OUT/<split>/gt.json, OUT/<split>/features.npz (+ features.json,
world.json) for split in train, val, test, tune, and OUT/make_world.json (summary with timings).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from mmot_jax.console import start_command
from mmot_jax.data.world import SPLITS, preset_config, write_split
from mmot_jax.errors import InputError, clean_exit, run
from mmot_jax.io import atomic_write_json


@hydra.main(config_path="../conf", config_name="make_world", version_base="1.3")
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    preset, world = preset_config(str(cfg.preset), OmegaConf.to_container(cfg.world, resolve=True))
    scenes = {**preset.scenes, **OmegaConf.to_container(cfg.scenes, resolve=True)}
    unknown = set(cfg.splits) - set(SPLITS)
    if unknown:
        raise InputError(f"splits: unknown {sorted(unknown)}; expected a subset of {list(SPLITS)}")
    summary = {"preset": str(cfg.preset), "seed": int(cfg.seed), "splits": {}}
    for split in cfg.splits:
        info = write_split(world, int(cfg.seed), split, int(scenes[split]), out / split,
                           progress=bool(cfg.progress))
        summary["splits"][split] = {k: v for k, v in info.items() if k != "config"}
    atomic_write_json(out / "make_world.json", summary)


if __name__ == "__main__":
    run(main)
