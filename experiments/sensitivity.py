"""Where the learned modules pay off: the tuned Table IV over feature informativeness x covariance.

    python experiments/sensitivity.py hydra.run.dir=OUT
        -> OUT/sensitivity.json (gap of the best learned row to the tuned baseline per cell, seed
           spread, every row's AMOTA), OUT/sensitivity.png (the heatmap), OUT/cells/<cell>/ (each
           cell's ablation run: tables.json, rows/...)

Each cell is ``experiments/ablation.py`` with ``base`` + the cell's overrides (conf/sensitivity.yaml);
``informativeness=[...]`` / ``covariances=[...]`` / ``base=[...]`` change the study.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import hydra
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from mmot_jax.config import Settings, to_settings  # (importing it registers the schemas)
from mmot_jax.console import start_command
from mmot_jax.errors import clean_exit, run
from mmot_jax.experiments_lib.ablation import run_ablation
from mmot_jax.experiments_lib.sensitivity import run_sensitivity
from mmot_jax.settings import AblationJob, AblationOutput, SensitivityJob, SensitivityOutput


def _ablation(overrides: Sequence[str]) -> Settings:
    return to_settings(compose(config_name="ablation", overrides=list(overrides)), output=AblationOutput,
                       job=AblationJob)


def run_cell(overrides: Sequence[str], folder: Path) -> dict:
    def compose_row(row: str, extra: Sequence[str]) -> Settings:
        return _ablation([*overrides, f"+experiment={row}", *extra])

    return run_ablation(_ablation(overrides), compose_row, folder)


@hydra.main(version_base="1.3", config_path="../conf", config_name="sensitivity")
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    s = to_settings(cfg, output=SensitivityOutput, job=SensitivityJob)
    out_dir = s.output.dir or HydraConfig.get().runtime.output_dir
    content = run_sensitivity(s.job, run_cell, out_dir, s.output)
    for cell in content["cells"]:
        spread = "" if cell["spread"] is None else f" ± {cell['spread']:.3f}"
        print(f"covariance={cell['covariance']:<8} k={cell['informativeness']:<4g} {cell['best_row']:<14} "
              f"gap {cell['gap']:+.3f}{spread}")
    print(f"wrote {out_dir}")


if __name__ == "__main__":
    run(main)
