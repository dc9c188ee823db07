"""The caches of traced programs (mmot_jax.program_cache) and derived results
(mmot_jax.derived_cache): a hit gives what a fresh computation gives, every key part matters, and a
damaged entry is recomputed."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import covariance_source, derived_cache, program_cache, runner
from mmot_jax.settings import RunSettings
from mmot_jax.types import TrackerConfig
from tests.conf_settings import group_node, group_settings
from tests.test_tracker import C, M, make_params, make_scene, stack


@pytest.fixture()
def programs(tmp_path, monkeypatch):
    monkeypatch.setattr(program_cache, "program_dir", lambda: tmp_path / "programs")
    return tmp_path / "programs"


def _batch(seed=0, n=3):
    rng = np.random.default_rng(seed)
    _, params = make_params(rng, masked=False, dtype=np.float32)
    return params, stack([make_scene(rng) for _ in range(n)], jnp.float32)


def _track(params, dets, config):
    return runner.track(params, dets, config, runner.baseline_inputs(config), RunSettings(pack_lanes=False))


def test_a_loaded_program_gives_the_traced_programs_outputs(programs):
    params, dets = _batch()
    config = TrackerConfig(capacity=M, num_classes=C)
    first, info1 = _track(params, dets, config)
    second, info2 = _track(params, dets, config)
    assert (info1["program_cache"], info2["program_cache"]) == ("miss", "hit")
    direct = jax.jit(lambda p, d: tracker_batch(p, d, config))(params, dets)
    for a, b, c in zip(jax.tree.leaves(first), jax.tree.leaves(second), jax.tree.leaves(direct), strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, np.asarray(c))
    assert len(list(programs.iterdir())) == 1


def tracker_batch(params, dets, config):
    from mmot_jax import tracker

    return tracker.track_batch(params, dets, config, scene_chunk=None)


def test_every_key_part_changes_the_program(programs):
    params, dets = _batch()
    config = TrackerConfig(capacity=M, num_classes=C)
    _track(params, dets, config)
    _track(params, dets, TrackerConfig(capacity=M + 1, num_classes=C))  # static config: a second program
    assert len(list(programs.iterdir())) == 2
    args = (params, dets)
    key = program_cache.program_key("a", args)
    assert key != program_cache.program_key("b", args)  # the caller's description
    assert key != program_cache.program_key("a", (params, jax.tree.map(lambda x: x[:2], dets)))  # shapes
    assert key != program_cache.program_key("a", (params, jax.tree.map(lambda x: x.astype(jnp.float16)
                                                                       if x.dtype == jnp.float32 else x,
                                                                       dets)))  # dtypes


def test_a_damaged_program_is_traced_again(programs):
    params, dets = _batch()
    config = TrackerConfig(capacity=M, num_classes=C)
    first, _ = _track(params, dets, config)
    (path,) = programs.iterdir()
    path.write_bytes(path.read_bytes()[:100])
    again, info = _track(params, dets, config)
    assert info["program_cache"] == "miss"
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    assert _track(params, dets, config)[1]["program_cache"] == "hit"  # rewritten whole


def test_a_host_callback_is_compiled_directly(programs):
    params, dets = _batch()
    config = TrackerConfig(capacity=M, num_classes=C, matcher="hungarian")  # scipy through a callback
    _, info = _track(params, dets, config)
    assert info["program_cache"] == "unsupported" and not programs.exists()


def test_the_covariance_estimate_is_reused_until_an_input_changes(tmp_path, monkeypatch):
    monkeypatch.setattr(derived_cache, "folder", lambda kind: tmp_path / kind)
    data = group_settings("data", "tiny")
    cov_settings = covariance_source_settings()
    classes = tuple(covariance_source.training_split(data, None, "test").classes)
    fresh, info = covariance_source.resolve(cov_settings, data, classes)
    again, info2 = covariance_source.resolve(cov_settings, data, classes)
    assert "cached" not in info and info2.pop("cached") is True and info2 == info
    for name in ("P0", "Q", "R", "obs_mask"):
        np.testing.assert_array_equal(getattr(fresh, name), getattr(again, name))
    # a touched training file (a new modification time) is a new key: estimated again
    gt = next(p for p in covariance_source.datasets.train_inputs(data) if p.name.endswith(".json"))
    stat = gt.stat()
    os.utime(gt, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))
    try:
        _, info3 = covariance_source.resolve(cov_settings, data, classes)
    finally:
        os.utime(gt, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert "cached" not in info3
    assert len(list((tmp_path / "covariance").iterdir())) == 2


def covariance_source_settings():
    from mmot_jax import config

    node = group_node("covariance", "estimate")
    node.fallback = group_node("covariance", "pt2020")
    return config.covariance_settings(node)


def test_an_unwritable_cache_folder_warns_and_the_run_goes_on(programs, tmp_path, monkeypatch):
    def refuse(path, data):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(program_cache, "atomic_write_bytes", refuse)
    monkeypatch.setattr(derived_cache, "atomic_write_bytes", refuse)
    monkeypatch.setattr(derived_cache, "folder", lambda kind: tmp_path / kind)
    params, dets = _batch()
    config = TrackerConfig(capacity=M, num_classes=C)
    with pytest.warns(UserWarning, match="program cache: could not write"):
        out, info = _track(params, dets, config)
    assert info["program_cache"] == "miss" and not programs.exists()
    direct = jax.jit(lambda p, d: tracker_batch(p, d, config))(params, dets)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(direct), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    with pytest.warns(UserWarning, match="derived cache: could not write"):
        derived_cache.save("covariance", "x", {"a": 1})
    assert derived_cache.load("covariance", "x") is None
