"""The Hydra side of the typed settings: schemas in Hydra's ConfigStore, and the one conversion.

Every group dataclass of :mod:`mmot_jax.settings` is stored in the ConfigStore as ``schema/<group>``
(a schema stored in the group itself would be a second choice of that group, which Hydra refuses:
"Multiple values for tracker"). A group file opts in with a first defaults line naming its schema,
e.g. conf/tracker/mahalanobis.yaml::

    defaults:
      - optional /schema/tracker@_here_: tracker
      - _self_

Hydra then merges the file onto the schema: a key the schema lacks (a typo in a group file or in a
deltas-only experiment file) or a value of the wrong type (``tracker.threshold=abc``) fails at
composition with Hydra's own message, and values are converted to the declared type. ``optional``
keeps a composition that never imported this module working (without validation); every entry
point imports it before ``hydra.main`` composes, and tests/test_config.py checks that they do.

:func:`to_settings` is the boundary: an entry point calls it once on the composed config, and every
library function below takes the typed objects it returns.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from mmot_jax import settings as st
from mmot_jax.errors import InputError

SCHEMA_ROOT = "schema"  # schemas are stored in the groups schema/<group>

# (config group, schema option, dataclass) of every registered schema.
SCHEMAS: tuple[tuple[str, str, type], ...] = (
    ("tracker", "tracker", st.TrackerSettings),
    ("covariance", "estimate", st.EstimateCovariance),
    ("covariance", "file", st.FileCovariance),
    ("covariance", "preset", st.PresetCovariance),
    ("covariance", "learned", st.LearnedCovariance),
    ("data", "world", st.WorldData),
    ("data", "kitti", st.KittiData),
    ("data", "nuscenes_json", st.NuscenesJsonData),
    ("model", "learned", st.LearnedModel),
    ("model", "none", st.NoModel),
    ("train", "train", st.TrainConfig),
    ("sweep", "sweep", st.SweepSettings),
)

# group -> {group file (conf/<group>/<file>.yaml) -> schema option}: which schema each file opts into.
FILE_SCHEMAS: dict[str, dict[str, str]] = {
    "tracker": {name: "tracker" for name in ("mahalanobis", "centerpoint", "iou", "giou", "dist3d")},
    "covariance": {"estimate": "estimate", "file": "file", "pt2020": "preset", "learned": "learned"},
    "data": {**{name: "world" for name in ("tiny", "small", "medium", "nuscenes")},
             "kitti": "kitti", "nuscenes_json": "nuscenes_json"},
    "model": {"learned": "learned", "learned_small": "learned", "none": "none"},
    "train": {"paper": "train", "quick": "train"},
    "sweep": {name: "sweep" for name in ("threshold", "gate_score", "centre_gates", "margins", "summarize",
                                         "optuna")},
}

# Blocks of a primary config (not groups) with one dataclass each.
BLOCKS: dict[str, type] = {
    "tracker": st.TrackerSettings, "train": st.TrainConfig, "pairs": st.PairConfig, "run": st.RunSettings,
    "sweep": st.SweepSettings,
}
# Groups with several schemas: the key that tells which.
DATA_KINDS = {st.WORLD: st.WorldData, st.KITTI: st.KittiData, st.NUSCENES_JSON: st.NuscenesJsonData}
COVARIANCE_KINDS = {
    "preset": st.PresetCovariance, "estimate": st.EstimateCovariance, "file": st.FileCovariance,
    "learned": st.LearnedCovariance,
}


def schema_class(group: str, option: str) -> type:
    """The dataclass registered as ``schema/<group>`` option ``option``."""
    return next(node for g, name, node in SCHEMAS if g == group and name == option)


def defaults_line(group: str, option: str, package: str = "_here_") -> str:
    """The defaults-list entry a group file adds to opt into its schema (see the module docstring)."""
    return f"optional /{SCHEMA_ROOT}/{group}@{package}: {option}"


def register() -> ConfigStore:
    """Store every schema in Hydra's ConfigStore (idempotent: storing again replaces the entry)."""
    cs = ConfigStore.instance()
    for group, name, node in SCHEMAS:
        cs.store(group=f"{SCHEMA_ROOT}/{group}", name=name, node=node)
    return cs


def settings_from(cls: type, node: Any, where: str) -> Any:
    """``node`` (a config node or a plain mapping) as an instance of the dataclass ``cls``.

    A node that already has the schema's type converts directly; anything else is merged onto the
    schema first, so an unknown key or a wrong type is an InputError naming ``where``.
    """
    if isinstance(node, cls):
        return node
    try:
        if not (isinstance(node, DictConfig) and OmegaConf.get_type(node) is cls):
            node = OmegaConf.merge(OmegaConf.structured(cls), node if node is not None else {})
        return OmegaConf.to_object(node)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        where = f"{where}.{key}" if key and where != "config" else (key or where)
        raise InputError(f"{where}: {str(err).splitlines()[0]}") from None


def _by_key(kinds: Mapping[str, type], node: Any, key: str, where: str) -> Any:
    value = node.get(key) if node is not None else None
    if value not in kinds:
        raise InputError(f"{where}.{key}: expected one of {sorted(kinds)}, got {value!r}")
    return settings_from(kinds[value], node, where)


def data_settings(node: Any) -> st.DataSettings:
    """The ``data`` group as WorldData | KittiData | NuscenesJsonData (by ``data.name``)."""
    return _by_key(DATA_KINDS, node, "name", "data")


def covariance_settings(node: Any) -> st.CovarianceSettings:
    """The ``covariance`` group as PresetCovariance | EstimateCovariance | FileCovariance |
    LearnedCovariance (by ``source``)."""
    return _by_key(COVARIANCE_KINDS, node, "source", "covariance")


def model_settings(node: Any) -> st.ModelSettings:
    """The ``model`` group: LearnedModel (a file that sizes the modules: has ``mode``) or NoModel."""
    cls = st.LearnedModel if node is not None and "mode" in node else st.NoModel
    return settings_from(cls, node, "model")


@dataclasses.dataclass
class Settings:
    """A composed config as typed settings: one attribute per group or block the command has (None where
    it has none); ``job`` holds the command's own top-level keys as its dataclass (e.g. the ablation's
    tables and figures), ``output`` its output block."""

    data: Any = None  # DataSettings
    tracker: st.TrackerSettings | None = None
    covariance: Any = None  # CovarianceSettings
    model: Any = None  # ModelSettings
    train: st.TrainConfig | None = None
    pairs: st.PairConfig | None = None
    run: st.RunSettings | None = None
    sweep: st.SweepSettings | None = None
    output: Any = None
    job: Any = None

    def replace(self, **changes: Any) -> Settings:
        return dataclasses.replace(self, **changes)


def to_settings(cfg: Any, output: type | None = None, job: type | None = None) -> Settings:
    """Turn a composed config into :class:`Settings` (the entry points' one conversion).

    Args:
      cfg: the composed DictConfig (or a plain mapping of the same layout).
      output: dataclass of the command's ``output`` block (None: kept as a plain value).
      job: dataclass of the command's remaining top-level keys (None: they are not kept).
    Raises:
      InputError: an unknown key, a wrong type or a knob out of range, naming the key.
    """
    groups = set(cfg)
    values: dict[str, Any] = {}
    if "data" in groups:
        values["data"] = data_settings(cfg["data"])
    if "covariance" in groups:
        values["covariance"] = covariance_settings(cfg["covariance"])
    if "model" in groups:
        values["model"] = model_settings(cfg["model"])
    for key, cls in BLOCKS.items():
        if key in groups:
            values[key] = settings_from(cls, cfg[key], key)
    if "output" in groups:
        node = cfg["output"]
        values["output"] = settings_from(output, node, "output") if output else _plain(node)
    if job is not None:
        fields = {f.name for f in dataclasses.fields(job)}
        values["job"] = settings_from(job, {k: cfg[k] for k in groups if k in fields}, "config")
    return Settings(**values)


def _plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def as_dict(obj: Any) -> Any:
    """Plain JSON-able value of settings (dataclasses -> dicts), e.g. for summaries and hashes."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: as_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): as_dict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [as_dict(v) for v in obj]
    return _plain(obj)


register()
