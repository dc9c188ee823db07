"""Statistics report of a synthetic world split (counts, detector quality, ambiguity, features).

    python experiments/world_stats.py data=small [split=val] hydra.run.dir=OUT

generates the split into the cache if needed and writes OUT/stats.json and OUT/stats.md.
"""

from __future__ import annotations

import os
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from mmot_jax.config import data_settings  # (importing it registers the schemas before composing)
from mmot_jax.console import start_command
from mmot_jax.data import world
from mmot_jax.data.synthetic_stats import markdown_report, world_statistics
from mmot_jax.errors import InputError, clean_exit, run
from mmot_jax.io import atomic_write_json, atomic_write_text


@hydra.main(config_path="../conf", config_name="world_stats", version_base="1.3")
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    out = Path(HydraConfig.get().runtime.output_dir)
    data = data_settings(cfg.data)
    if data.name != "world":
        raise InputError(f"data.name: world_stats needs a synthetic world preset, got {data.name!r}")
    split = str(cfg.split or data.split)
    files = world.ensure_split(data, split, progress=True)
    _, wcfg = world.preset_config(data.preset, data.world)
    stats = world_statistics(wcfg, files, seed=int(cfg.seed))
    stats["split"] = {"preset": data.preset, "split": split, "seed": data.seed, "dir": str(files["dir"])}
    atomic_write_json(out / "stats.json", stats)
    atomic_write_text(out / "stats.md", markdown_report(stats, f"World {data.preset} / {split}"))


if __name__ == "__main__":
    run(main)
