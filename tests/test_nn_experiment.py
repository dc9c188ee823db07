"""The train command's configs compose; config -> dataclass mapping; KITTI descriptors by hand."""

import json
import logging
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from mmot_jax.config import Settings, to_settings
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib import learned
from mmot_jax.nn import descriptors, inputs
from mmot_jax.nn import modules as mod
from mmot_jax.settings import (
    KittiData,
    LearnedModel,
    NoModel,
    PairConfig,
    TrackerSettings,
    TrainOutput,
    WorldData,
)

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def _train_settings(overrides: list[str]) -> Settings:
    """conf/train.yaml composed with ``overrides``, as the typed settings experiments/train.py passes."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides)
    return to_settings(cfg, output=TrainOutput)


@pytest.mark.parametrize(
    "overrides",
    [[], ["model.mode=3d"], ["data=kitti", "model.mode=2d3d"], ["train=quick", "model.use_ti=false"]],
)
def test_train_config_composes(overrides):
    cfg = _train_settings(overrides)
    feats = inputs.FeatureInputs({}, None, None, (16, 3, 3), 38, "test")
    m = inputs.model_config(cfg.model, feats)
    assert (m.f3d_channels, m.f3d_size, m.f2d_dim) == (16, 3, 38)
    assert m.mode == cfg.model.mode and m.g1_hidden == 1536
    t = cfg.train
    assert t.learning_rate == pytest.approx(1e-3) and t.c_contr == 6.0
    assert cfg.pairs.match_radius == 2.0


def test_model_none_is_baseline():
    cfg = _train_settings(["model=none"])
    assert isinstance(cfg.model, NoModel)
    assert learned.load_model(cfg.model) is None


def test_model_size_mismatch_is_an_input_error():
    feats = inputs.FeatureInputs({}, None, None, (16, 3, 3), 38, "test")
    with pytest.raises(InputError, match="f3d_channels"):
        inputs.model_config(LearnedModel(f3d_channels=512), feats)
    with pytest.raises(InputError, match="mode"):
        inputs.model_config(LearnedModel(mode="2d"), feats)


def test_rrc_descriptor_hand_case():
    dcfg = descriptors.DescriptorConfig()
    proj = np.array([[0.0, 0.0, 10.0, 10.0], [100.0, 100.0, 110.0, 120.0]])
    rrc = np.array([[5.0, 0.0, 15.0, 10.0], [0.0, 0.0, 10.0, 10.0], [300.0, 300.0, 310.0, 310.0]])
    score = np.array([0.9, 0.7, 0.5])
    out = descriptors.rrc_descriptor(proj, rrc, score, dcfg)
    # Box 0: IoU 1/3 with rrc 0, 1 with rrc 1 -> best rrc 1, score 0.7, overlaps above 0.3: both (2 / 3).
    np.testing.assert_allclose(out[0], [1.0, 0.7, 2 / 3, 1.0, 0.0, 0.0], atol=1e-6)
    # Box 1 overlaps nothing: IoU 0, score 0, count 0, flag 1.
    np.testing.assert_allclose(out[1], [0, 0, 0, 1, 0, 0], atol=1e-6)
    none = descriptors.rrc_descriptor(proj, None, None, dcfg)
    assert not none.any()
    assert descriptors.geometric_descriptor(
        np.array([[3.0, 4.0, 1.0, 0.0, 4.0, 2.0, 1.5]]), np.array([0.0]), np.array([0.0]), proj[:1], dcfg
    ).shape == (1, descriptors.D3)
    assert descriptors.iou_2d(proj[:1], rrc[:1])[0, 0] == pytest.approx(50 / 150)


def test_paper_sizes_parameter_total():
    shapes = jax.eval_shape(lambda: mod.init_params(jax.random.key(0), mod.ModelConfig()))
    counts = {k: mod.count_params(v) for k, v in shapes.items()}
    # Written out from the layer sizes: G1 1030-1536-4608; G2/G3 conv 3x3x1024->256, 256-128-{1,2}; G4
    # conv 3x3x512->256, (256 + the score)-128-1 (weights + biases); the paper's G4 has 128 fewer.
    assert counts == {"g1": 8_666_112, "g2": 2_392_577, "g3": 2_392_706, "g4": 1_213_057}
    paper_g4 = mod.init_params(jax.random.key(0), mod.ModelConfig(g4_score=False))["g4"]
    assert mod.count_params(paper_g4) == 1_212_929


def test_training_examples_are_recorded_once_per_data_config():
    # The ablation trains modes 3d and 2d3d from the same baseline-tracker records: the second
    # run_train of a process reuses them; another pairs / data config records afresh.
    cfg = _train_settings(["data=tiny", "model.mode=3d"])
    cfg_2d3d = _train_settings(["data=tiny", "model.mode=2d3d"])
    other = _train_settings(["data=tiny", "pairs.record_gate=11.0"])
    first, _ = learned.training_examples(cfg)
    again, (t0, t1, t2) = learned.training_examples(cfg_2d3d)
    assert again[3] is first[3] and t0 == t1 == t2
    fresh, _ = learned.training_examples(other)
    assert fresh[3] is not first[3]
    # a smaller record gate records a subset of the pairs
    assert fresh[3].stats()["pairs_pos"] + fresh[3].stats()["pairs_neg"] < (
        first[3].stats()["pairs_pos"] + first[3].stats()["pairs_neg"])


def test_kitti_pairs_are_labelled_with_the_training_gt(monkeypatch):
    # KITTI: record_pairs sees descriptors.training_gt (category + the evaluator's neighbour class);
    # any other dataset its loader's GT. The loaders, tracker and features are stand-ins.
    from mmot_jax import covariance_source, datasets
    from mmot_jax.nn import pairs as pairs_lib

    seen = []
    monkeypatch.setattr(learned, "_EXAMPLES_MEMO", {})
    tconfig = SimpleNamespace(distance="mahalanobis")
    monkeypatch.setattr(learned, "tracker_config", lambda tracker, num_classes, dets=None, cov=None: tconfig)
    monkeypatch.setattr(covariance_source, "resolve", lambda cov, data, classes: (None, {}))
    monkeypatch.setattr(learned, "tracker_params", lambda cov, tracker: None)
    monkeypatch.setattr(inputs, "feature_inputs", lambda *args, **kwargs: None)
    monkeypatch.setattr(descriptors, "training_gt", lambda ds: ("with neighbours", ds.name))
    monkeypatch.setattr(pairs_lib, "record_pairs", lambda params, dets, gts, tconfig, pcfg: seen.append(gts))
    for name, data in ((datasets.KITTI, KittiData()), (datasets.WORLD, WorldData())):
        ds = SimpleNamespace(name=name, metas=["scene"], dets=None, gts=("loader", name), classes=("car",),
                             split="train")
        monkeypatch.setattr(datasets, "load_data", lambda data, train, ds=ds: ds)
        cfg = Settings(data=data, tracker=TrackerSettings(), pairs=PairConfig())
        learned.training_examples(cfg)
    assert seen == [("with neighbours", datasets.KITTI), ("loader", datasets.WORLD)]


def test_train_command_records_the_data_guard(tmp_path, caplog):
    # run_train on the tiny world with a births threshold above any count: train_metrics.json says TI
    # is off (with the counts), DC stays on (threshold 0), one warning line; the checkpoint then tracks
    # with DC only through load_model (experiments/track.py's path).
    cfg = _train_settings([
        "data=tiny", "model.mode=3d", "train=quick", "train.stage1_epochs=1", "train.stage2_epochs=1",
        "model.conv_channels=8", "model.mlp_hidden=8", "train.progress=false",
        "train.min_positive_pairs=0", "train.min_positive_births=1000000000"])
    with caplog.at_level(logging.WARNING, logger=learned.__name__):
        metrics = learned.run_train(cfg, tmp_path)
    written = json.loads((tmp_path / "train_metrics.json").read_text())
    guard = written["data_guard"]
    assert guard["init_pos"] == written["data_stats"]["init_pos"] > 0
    assert (guard["use_dc"], guard["use_ti"], guard["min_positive_births"]) == (True, False, 1_000_000_000)
    assert written["data_stats"]["guard"]["use_ti"] is False and metrics["data_guard"] == guard
    lines = [r.getMessage() for r in caplog.records if r.name == learned.__name__]
    assert lines == [guard["warning"]] and "track initialisation (G4) off" in lines[0]
    assert (tmp_path / "checkpoints").is_dir()
    assert written["resumed_from_step"] is None  # trained from scratch
    model = learned.load_model(NoModel(checkpoint=str(tmp_path / "checkpoints")))
    assert (model.cfg.use_dc, model.cfg.use_ti) == (True, False)


def _track_settings(overrides: list[str]) -> Settings:
    from mmot_jax.settings import TrackOutput

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="track", overrides=overrides)
    return to_settings(cfg, output=TrackOutput)


def test_track_command_pair_list_equals_dense_and_is_reported(tmp_path):
    # experiments/track.py's path with a trained checkpoint: the default pair list (budget sized from the
    # data) writes the same results as the dense form (model.pair_list=false); a budget of one pair per
    # frame is counted, never silent; an invalid budget is an input error naming the key.
    from mmot_jax.experiments_lib import track_command

    cfg = _train_settings([
        "data=tiny", "model.mode=3d", "train=quick", "train.stage1_epochs=1", "train.stage2_epochs=1",
        "model.conv_channels=8", "model.mlp_hidden=8", "train.progress=false", "train.min_positive_pairs=0",
        "train.min_positive_births=0"])
    ckpt = learned.run_train(cfg, tmp_path / "train")["checkpoints"]
    runs = {}
    variants = [("listed", []), ("dense", ["model.pair_list=false"]), ("one", ["model.pair_budget=1"])]
    for name, extra in variants:
        out = tmp_path / name
        track_command.run_track(_track_settings(["data=tiny", f"model.checkpoint={ckpt}", *extra]), out)
        runs[name] = json.loads((out / "summary.json").read_text())
    listed, dense, one = (runs[k]["learned"]["pair_list"] for k in ("listed", "dense", "one"))
    assert dense["budget"] is None and dense["overflow"] is None
    assert listed["budget"] is not None and listed["overflow"]["total"] == 0
    assert one["budget"] == 1 and one["overflow"]["total"] > 0
    files = sorted(p.relative_to(tmp_path / "dense") for p in (tmp_path / "dense").rglob("*.json")
                   if p.name != "summary.json")
    assert files
    for rel in files:
        assert (tmp_path / "listed" / rel).read_bytes() == (tmp_path / "dense" / rel).read_bytes(), rel
    with pytest.raises(InputError, match="model.pair_budget"):
        _track_settings(["data=tiny", f"model.checkpoint={ckpt}", "model.pair_budget=0"])
