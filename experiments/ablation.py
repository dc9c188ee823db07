"""The main job: regenerate the paper's ablation tables (and figures) with one command.

    python experiments/ablation.py hydra.run.dir=OUT
        -> OUT/tables.json {"table1": {row: {"overall": amota, class: amota}}, "table4": {...}},
           OUT/table1.md, OUT/table4.md, OUT/table*.csv, OUT/config.yaml, OUT/figures/*.png
    python experiments/ablation.py data=kitti hydra.run.dir=OUT
        -> OUT/tables.json {"table3": {row: {"sAMOTA", "MOTA", <category>: {"sAMOTA", "MOTA"}}}}
    python experiments/ablation.py data=nuscenes hydra.run.dir=OUT      (the nuScenes-sized world)

Rows are conf/experiment/<row>.yaml, composed on top of conf/ablation.yaml with this command line's
overrides; trained modules are cached under ``cache_dir`` (default ``$MMOT_CACHE/checkpoints`` or
``.cache/checkpoints``) so a rerun only tracks and evaluates.
"""

from __future__ import annotations

from collections.abc import Sequence

import hydra
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from mmot_jax.config import Settings, to_settings  # (importing it registers the schemas)
from mmot_jax.console import start_command
from mmot_jax.errors import clean_exit, run
from mmot_jax.experiments_lib.ablation import run_ablation
from mmot_jax.settings import AblationJob, AblationOutput

CONFIG_NAME = "ablation"


@hydra.main(version_base="1.3", config_path="../conf", config_name=CONFIG_NAME)
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    hydra_cfg = HydraConfig.get()
    task_overrides = list(hydra_cfg.overrides.task)

    def compose_row(row: str, extra: Sequence[str]) -> Settings:
        row_cfg = compose(config_name=CONFIG_NAME, overrides=[*task_overrides, f"+experiment={row}", *extra])
        return to_settings(row_cfg, output=AblationOutput, job=AblationJob)

    s = to_settings(cfg, output=AblationOutput, job=AblationJob)
    out_dir = s.output.dir or hydra_cfg.runtime.output_dir
    result = run_ablation(s, compose_row, out_dir)
    for text in result["markdown"].values():
        print(text)
    print(f"wrote {out_dir} in {result['summary']['total_s']:.1f} s")


if __name__ == "__main__":
    run(main)
