"""One group file of conf/ as the typed settings the library functions take (mmot_jax.settings).

For tests that need a single group (a tracker, a dataset) rather than a composed command config (those
compose with Hydra and go through :func:`mmot_jax.config.to_settings`). The file's Hydra ``defaults:``
list is dropped, so a group that composes another file into itself (``covariance/estimate.yaml``'s
``fallback`` preset, ``train/quick.yaml`` on ``paper.yaml``) has only its own keys here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from mmot_jax import config, settings

CONF = Path(__file__).resolve().parents[1] / "conf"

CONVERTERS = {
    "tracker": lambda node: config.settings_from(settings.TrackerSettings, node, "tracker"),
    "data": config.data_settings,
    "covariance": config.covariance_settings,
    "model": config.model_settings,
    "train": lambda node: config.settings_from(settings.TrainConfig, node, "train"),
}


def group_node(group: str, option: str) -> Any:
    """conf/<group>/<option>.yaml as a DictConfig without its ``defaults:`` list."""
    node = OmegaConf.load(CONF / group / f"{option}.yaml")
    node.pop("defaults", None)
    return node


def group_settings(group: str, option: str, **changes: Any) -> Any:
    """conf/<group>/<option>.yaml (with ``changes`` merged on top) as its settings dataclass."""
    node = OmegaConf.merge(group_node(group, option), changes)
    return CONVERTERS[group](node)
