"""The Hydra config tree: every config composes, and the schemas (mmot_jax.config) reject bad input.

- every entry point's primary config x every option of each of its groups composes (real conf/);
- every group file validates against its schema (OmegaConf merge onto the structured schema);
- a typo'd key and a wrong type fail at composition with Hydra's error, both for a group file with a
  typo and for a command-line override;
- the launcher / sweeper configs compose (submitit local + Slurm with the installed plugin; Ray and
  Optuna only where their plugins are installed, skipped otherwise).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import re
import shutil
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from mmot_jax import config as schemas
from mmot_jax import settings as st
from mmot_jax.errors import InputError

CONF = Path(__file__).resolve().parents[1] / "conf"
PRIMARIES = sorted(p.stem for p in CONF.glob("*.yaml"))
# Group files that need an optional Hydra plugin to compose, with the plugin's module.
NEEDS_PLUGIN = {("sweep", "optuna"): "hydra_plugins.hydra_optuna_sweeper"}
LAUNCHERS = {  # hydra/launcher option -> plugin module (None: Hydra's own)
    "basic": None,
    "joblib": "hydra_plugins.hydra_joblib_launcher",
    "local_parallel": "hydra_plugins.hydra_joblib_launcher",
    "submitit_local": "hydra_plugins.hydra_submitit_launcher",
    "submitit_slurm": "hydra_plugins.hydra_submitit_launcher",
    "slurm_example": "hydra_plugins.hydra_submitit_launcher",
    "ray_local": "hydra_plugins.hydra_ray_launcher",
}
COMPOSE_ERRORS = (HydraException, OmegaConfBaseException)
# Combinations the schemas reject on purpose: conf/ablation.yaml sizes the learned modules
# (model.g1_hidden, ...), which model=none (the baseline) has no place for; the learned rows need them.
REJECTED: set[tuple[str, str, str]] = set()  # (primary, group, option) that must not compose

FILE_SCHEMAS = schemas.FILE_SCHEMAS  # group -> {file: schema option}
GLOBAL_FILES = {("sweep", "optuna")}  # @package _global_: validated through the file it includes


def _has(module: str | None) -> bool:
    return module is None or importlib.util.find_spec(module) is not None


def _groups(primary: str) -> list[str]:
    """Config groups named in a primary config's defaults list."""
    defaults = yaml.safe_load((CONF / f"{primary}.yaml").read_text()).get("defaults", [])
    keys = [next(iter(d)) for d in defaults if isinstance(d, dict)]
    return [k for k in keys if not k.startswith("override")]


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def _cases() -> list[tuple[str, str, str]]:
    cases = []
    for primary in PRIMARIES:
        for group in _groups(primary):
            cases += [(primary, group, option) for option in _options(group)]
    return cases


@pytest.mark.parametrize(("primary", "group", "option"), [c for c in _cases() if c not in REJECTED])
def test_every_config_composes(primary: str, group: str, option: str) -> None:
    plugin = NEEDS_PLUGIN.get((group, option))
    if plugin and not _has(plugin):
        pytest.skip(f"{group}={option} needs {plugin}")
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name=primary, overrides=[f"{group}={option}"])
    assert group in cfg


@pytest.mark.parametrize("row", _options("experiment"))
def test_ablation_rows_compose(row: str) -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="ablation", overrides=[f"+experiment={row}"])
    assert "row" in cfg and "tracker" in cfg


@pytest.mark.parametrize("launcher", sorted(LAUNCHERS))
def test_launchers_compose(launcher: str) -> None:
    if not _has(LAUNCHERS[launcher]):
        pytest.skip(f"hydra/launcher={launcher} needs {LAUNCHERS[launcher]}")
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="sweep", overrides=[f"hydra/launcher={launcher}", "sweep=margins"],
                      return_hydra_config=True)
    assert "_target_" in cfg.hydra.launcher
    if launcher == "slurm_example":
        assert cfg.hydra.launcher.cpus_per_task == 8 and "slurm" in cfg.hydra.launcher._target_.lower()


def test_optuna_sweeper_composes() -> None:
    if not _has(NEEDS_PLUGIN[("sweep", "optuna")]):
        pytest.skip("hydra-optuna-sweeper is not installed (optional extra)")
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="sweep", overrides=["sweep=optuna"], return_hydra_config=True)
    assert cfg.sweep.learned and "optuna" in cfg.hydra.sweeper._target_.lower()


@pytest.mark.parametrize(("group", "option"), [(g, o) for g in FILE_SCHEMAS for o in _options(g)])
def test_group_file_matches_schema(group: str, option: str) -> None:
    if (group, option) in GLOBAL_FILES:
        pytest.skip("a _global_ file: composed in test_optuna_sweeper_composes")
    assert option in FILE_SCHEMAS[group], f"conf/{group}/{option}.yaml has no schema in mmot_jax/config.py"
    schema = schemas.schema_class(group, FILE_SCHEMAS[group][option])
    path = CONF / group / f"{option}.yaml"
    node = OmegaConf.load(path)
    node.pop("defaults", None)
    if path.read_text().startswith("# @package _global_"):
        node = node[group]  # the group's settings of a file that also sets other groups
    if group == "train" and option == "quick":  # its own defaults pull in paper.yaml
        paper = OmegaConf.load(CONF / "train" / "paper.yaml")
        paper.pop("defaults", None)
        node = OmegaConf.merge(paper, node)
    merged = OmegaConf.merge(OmegaConf.structured(schema), node)
    assert set(node) <= set(merged)


def test_schemas_are_registered() -> None:
    from hydra.core.config_store import ConfigStore

    repo = ConfigStore.instance().repo
    for group, name, _ in schemas.SCHEMAS:
        assert f"{name}.yaml" in repo[schemas.SCHEMA_ROOT][group], (group, name)


# ---------------------------------------------------------------------------------------------
# Bad keys and types fail at composition (a copy of conf/ with the schema lines in its group files,
# so the test checks the schemas whether or not the real group files carry the lines yet).


@pytest.fixture(scope="module")
def schema_conf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("conf") / "conf"
    shutil.copytree(CONF, root)
    for group, files in FILE_SCHEMAS.items():
        for option, name in files.items():
            path = root / group / f"{option}.yaml"
            text = path.read_text()
            defaults = (yaml.safe_load(text) or {}).get("defaults", [])
            inherits = [d for d in defaults if isinstance(d, str) and d in files]
            if f"/{schemas.SCHEMA_ROOT}/" in text or text.startswith("# @package _global_") or inherits:
                continue  # opted in already / includes a file of its group that opts in (quick: paper)
            line = f"  - {schemas.defaults_line(group, name)}\n"
            if "defaults:\n" in text:
                text = text.replace("defaults:\n", "defaults:\n" + line, 1)
            else:
                text = "defaults:\n" + line + "  - _self_\n" + text
            path.write_text(text)
    return root


def _compose(conf: Path, primary: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return compose(config_name=primary, overrides=overrides)


@pytest.mark.parametrize(("primary", "group", "option"),
                         [c for c in _cases() if (c[1], c[2]) not in GLOBAL_FILES and c not in REJECTED])
def test_every_config_composes_with_schemas(schema_conf: Path, primary: str, group: str, option: str) -> None:
    cfg = _compose(schema_conf, primary, [f"{group}={option}"])
    assert OmegaConf.get_type(cfg, group) is not dict or group not in FILE_SCHEMAS


@pytest.mark.parametrize(
    ("primary", "group", "key"),
    [
        ("ablation", "tracker", "thresold"),
        ("ablation", "covariance", "min_sample"),
        ("ablation", "data", "categroy"),
        ("ablation", "model", "g1_hiden"),
        ("ablation", "train", "c_contra"),
        ("sweep", "sweep", "chunk"),
    ],
)
def test_typo_key_in_an_experiment_file_fails(schema_conf: Path, primary: str, group: str, key: str) -> None:
    """A typo in a deltas-only file (conf/experiment/*.yaml) is caught: without the schema it would
    silently add a key nobody reads."""
    bad = schema_conf / "experiment" / "typo.yaml"
    bad.write_text(f"# @package _global_\n{group}:\n  {key}: 3\n")
    try:
        with pytest.raises(COMPOSE_ERRORS, match=key):
            _compose(schema_conf, primary, ["+experiment=typo"])
    finally:
        bad.unlink()


@pytest.mark.parametrize(
    ("primary", "override"), [("track", "tracker.thresold=3"), ("train", "train.c_contra=1")]
)
def test_typo_key_override_fails(schema_conf: Path, primary: str, override: str) -> None:
    with pytest.raises(COMPOSE_ERRORS, match=override.split("=")[0].split(".")[-1]):
        _compose(schema_conf, primary, [override])


@pytest.mark.parametrize(
    ("primary", "override", "word"),
    [
        ("track", "tracker.threshold=eleven", "threshold"),
        ("track", "tracker.max_age=2.5", "max_age"),
        ("track", "data.has_velocity=maybe", "has_velocity"),
        ("train", "train.c_contr=big", "c_contr"),
        ("train", "train.stage1_epochs=many", "stage1_epochs"),
        ("sweep", "sweep.pointwise=sometimes", "pointwise"),
    ],
)
def test_wrong_type_fails(schema_conf: Path, primary: str, override: str, word: str) -> None:
    with pytest.raises(COMPOSE_ERRORS, match=word):
        _compose(schema_conf, primary, [override])


@pytest.mark.parametrize("case", sorted(REJECTED))
def test_rejected_combinations(schema_conf: Path, case: tuple[str, str, str]) -> None:
    primary, group, option = case
    for conf in (schema_conf, CONF):
        with pytest.raises(COMPOSE_ERRORS):
            _compose(conf, primary, [f"{group}={option}"])


def test_typo_in_a_group_file_fails(schema_conf: Path) -> None:
    bad = schema_conf / "tracker" / "typo.yaml"
    line = schemas.defaults_line("tracker", "tracker")
    bad.write_text(f"defaults:\n  - {line}\n  - _self_\ndistance: mahalanobis\nthresold: 9.0\n")
    try:
        with pytest.raises(COMPOSE_ERRORS, match="thresold"):
            _compose(schema_conf, "track", ["tracker=typo"])
    finally:
        bad.unlink()


def test_schema_converts_types(schema_conf: Path) -> None:
    cfg = _compose(schema_conf, "track", ["tracker.threshold=9", "data=tiny"])
    assert isinstance(cfg.tracker.threshold, float) and cfg.tracker.threshold == 9.0
    assert cfg.data.preset == "tiny" and isinstance(cfg.data.seed, int)


def test_sweep_group_carries_its_schema() -> None:
    """The sweep files (owned with the schema) opt in already: a typo fails on the real conf."""
    with pytest.raises(COMPOSE_ERRORS, match="chunk"):
        _compose(CONF, "sweep", ["sweep.chunk=3"])
    with pytest.raises(COMPOSE_ERRORS, match="chunk_size"):
        _compose(CONF, "sweep", ["sweep.chunk_size=lots"])


def test_optuna_file_structure_without_the_plugin(tmp_path: Path) -> None:
    """conf/sweep/optuna.yaml minus its plugin parts composes: it pulls in the margins settings."""
    root = tmp_path / "conf"
    shutil.copytree(CONF, root)
    path = root / "sweep" / "optuna.yaml"
    text = path.read_text()
    text = text.replace("  - override /hydra/sweeper: optuna\n", "").split("\nhydra:\n")[0] + "\n"
    path.write_text(text)
    cfg = _compose(root, "sweep", ["sweep=optuna"])
    assert cfg.sweep.learned and cfg.sweep.mode == "grid" and "threshold" in cfg.sweep.axes


@pytest.mark.parametrize(("group", "option"), [(g, o) for g in FILE_SCHEMAS for o in FILE_SCHEMAS[g]])
def test_real_group_files_opt_into_their_schema(group: str, option: str) -> None:
    text = (CONF / group / f"{option}.yaml").read_text()
    defaults = (yaml.safe_load(text) or {}).get("defaults", [])
    inherits = [d for d in defaults if isinstance(d, str) and d in FILE_SCHEMAS[group]]
    includes_opted_in = text.startswith("# @package _global_") and "@sweep" in text
    assert f"/{schemas.SCHEMA_ROOT}/{group}@" in text or inherits or includes_opted_in, (group, option)


@pytest.mark.parametrize("primary", [p for p in PRIMARIES if _groups(p)])
def test_entry_points_register_the_schemas(primary: str) -> None:
    """``optional`` schema lines are skipped silently where nothing registered them: every entry point
    that composes groups must import mmot_jax.config before hydra.main."""
    source = (CONF.parent / "experiments" / f"{primary}.py").read_text()
    imports = ("import mmot_jax.config", "from mmot_jax import config", "from mmot_jax.config import")
    assert any(line in source for line in imports)


@pytest.mark.parametrize(
    ("primary", "override", "word"),
    [("track", "tracker.threshold=eleven", "threshold"), ("train", "train.c_contr=big", "c_contr"),
     ("track", "data.has_velocity=maybe", "has_velocity"), ("ablation", "model.g1_hidden=wide", "g1_hidden")],
)
def test_wrong_type_fails_on_the_real_conf(primary: str, override: str, word: str) -> None:
    with pytest.raises(COMPOSE_ERRORS, match=word):
        _compose(CONF, primary, [override])


# ---------------------------------------------------------------------------------------------
# The typed settings (mmot_jax.settings): the boundary conversion and the knobs' validation

# primary config -> (output dataclass, job dataclass) its entry point passes to to_settings
ENTRY_SETTINGS = {
    "ablation": (st.AblationOutput, st.AblationJob),
    "estimate_covariance": (None, None),
    "sweep": (st.SweepOutput, st.SweepJob),
    "track": (st.TrackOutput, None),
    "train": (st.TrainOutput, None),
}


@pytest.mark.parametrize("primary", sorted(ENTRY_SETTINGS))
def test_default_configs_convert_to_settings(primary: str) -> None:
    output, job = ENTRY_SETTINGS[primary]
    s = schemas.to_settings(_compose(CONF, primary, []), output=output, job=job)
    for group in _groups(primary):
        if group in {f.name for f in dataclasses.fields(schemas.Settings)}:
            assert dataclasses.is_dataclass(getattr(s, group)), group
    if output is not None:
        assert isinstance(s.output, output)
    if job is not None:
        assert isinstance(s.job, job)


@pytest.mark.parametrize(
    ("cls", "kwargs", "key"),
    [
        (st.TrackerSettings, {"capacity": 0}, "tracker.capacity"),
        (st.TrackerSettings, {"max_age": 0}, "tracker.max_age"),
        (st.TrackerSettings, {"min_hits": -1}, "tracker.min_hits"),
        (st.TrackerSettings, {"threshold": 0.0}, "tracker.threshold"),
        (st.TrackerSettings, {"distance": "iou", "threshold": 0.5}, "tracker.threshold"),
        (st.TrackerSettings, {"distance": "euclid"}, "tracker.distance"),
        (st.TrackerSettings, {"matcher": "auction"}, "tracker.matcher"),
        (st.TrackerSettings, {"centre_gate": {"car": 0.0}}, "tracker.centre_gate.car"),
        (st.RunSettings, {"batch_mode": "pmap"}, "run.batch_mode"),
        (st.RunSettings, {"scene_chunk": 0}, "run.scene_chunk"),
        (st.RunSettings, {"grid_layout": "cells"}, "run.grid_layout"),
        (st.EstimateCovariance, {"p0_velocity": "zero"}, "covariance.p0_velocity"),
        (st.EstimateCovariance, {"min_samples": 0}, "covariance.min_samples"),
        (st.SweepSettings, {"mode": "random"}, "sweep.mode"),
        (st.TrainConfig, {"batch_size": 0}, "train.batch_size"),
    ],
)
def test_settings_reject_bad_knobs(cls: type, kwargs: dict, key: str) -> None:
    with pytest.raises(InputError, match=re.escape(key)):
        cls(**kwargs)


def test_bad_knob_on_the_command_line_is_an_input_error_naming_the_key() -> None:
    cfg = _compose(CONF, "track", ["tracker.capacity=0"])  # the right type: composes
    with pytest.raises(InputError, match=re.escape("tracker.capacity")):
        schemas.to_settings(cfg, output=st.TrackOutput)
    with pytest.raises(InputError, match="tracker"):
        schemas.settings_from(st.TrackerSettings, {"thresold": 3.0}, "tracker")
