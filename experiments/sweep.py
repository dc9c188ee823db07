"""Hyperparameter sweeps: a vmapped grid over traced tracker parameters, or a multirun summary.

    python experiments/sweep.py sweep=threshold hydra.run.dir=OUT       (64 values of T, data=small val)
        -> OUT/sweep.json, OUT/sweep.md, OUT/sweep.csv, OUT/sweep.png
    python experiments/sweep.py -m sweep=margins train.c_contr=3,6 hydra/launcher=joblib
    python experiments/sweep.py sweep=summarize sweep.dir=MULTIRUN_DIR hydra.run.dir=OUT
        -> OUT/summary.{json,md,csv}, OUT/summary_heatmap.png

Returns the best overall AMOTA (what an optimising sweeper such as Optuna maximises).
"""

from __future__ import annotations

import hydra
import yaml
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from mmot_jax.config import to_settings  # (importing it registers the schemas before composing)
from mmot_jax.console import start_command
from mmot_jax.errors import clean_exit, run
from mmot_jax.experiments_lib import sweep as sweep_lib
from mmot_jax.settings import SweepJob, SweepOutput


def _job_overrides() -> dict:
    """The job's command-line overrides {key: value} (a multirun's choices, for the summary step)."""
    out = {}
    for item in HydraConfig.get().overrides.task:
        key, _, value = item.partition("=")
        out[key.lstrip("+~")] = yaml.safe_load(value) if value else None
    return out


@hydra.main(version_base="1.3", config_path="../conf", config_name="sweep")
@clean_exit
def main(cfg: DictConfig) -> float | None:
    start_command(cfg)
    s = to_settings(cfg, output=SweepOutput, job=SweepJob)
    out_dir = s.output.dir or HydraConfig.get().runtime.output_dir
    if s.sweep.mode == "summarize":
        sweep_lib.run_summarize_command(s, out_dir)
        return None
    report = sweep_lib.run_grid_command(s, out_dir, _job_overrides())
    best = report["best"]["overall"]
    return None if best is None else float(best["amota"])


if __name__ == "__main__":
    run(main)
