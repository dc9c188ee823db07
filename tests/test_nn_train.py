"""Training: one step decreases each stage's loss, determinism, resume == uninterrupted, checkpoints."""

import dataclasses
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax.errors import InputError
from mmot_jax.nn import checkpoint, losses, train
from mmot_jax.nn import modules as mod
from mmot_jax.nn.pairs import PairDataset, pair_list_size, take

CFG = mod.ModelConfig(
    mode="2d3d", f3d_channels=4, f3d_size=3, f2d_dim=6, g1_hidden=8, conv_channels=6, mlp_hidden=5
)
TCFG = train.TrainConfig(stage1_epochs=2, stage2_epochs=2, batch_size=4, progress=False)
S, T, N, M, E = 2, 3, 4, 5, 7


def random_data(seed=0):
    rng = np.random.default_rng(seed)
    latents = {
        "f3d": rng.normal(size=(S, T, N, *CFG.f3d_shape)).astype(np.float32),
        "f2d": rng.normal(size=(S, T, N, CFG.f2d_dim)).astype(np.float32),
    }
    pair_mask = rng.random((E, N, M)) < 0.7
    ds = PairDataset(
        scene=rng.integers(0, S, E).astype(np.int32),
        frame=rng.integers(0, T, E).astype(np.int32),
        trk_frame=rng.integers(0, T, (E, M)).astype(np.int32),
        trk_det=rng.integers(0, N, (E, M)).astype(np.int32),
        positive=(rng.random((E, N, M)) < 0.3) & pair_mask,
        pair_mask=pair_mask,
        d_mah=(rng.random((E, N, M)) * 22).astype(np.float32),
        init_target=(rng.random((E, N)) < 0.5).astype(np.float32),
        init_mask=rng.random((E, N)) < 0.8,
    )
    return ds, latents


@pytest.mark.parametrize("stage", [train.STAGE1, train.STAGE2])
def test_one_step_decreases_loss(stage):
    ds, latents = random_data()
    latents = (None, jax.tree.map(jnp.asarray, latents))
    params = mod.init_params(jax.random.key(0), CFG)
    batch = take(ds, np.arange(E), pair_list_size(ds, E))
    if stage == train.STAGE1:
        aux = jax.tree.map(jnp.float32, train.class_weights(ds, TCFG))
        loss = lambda p: train.stage1_loss(p, batch, latents, aux, CFG, train.RawFeatures())[0]
    else:
        aux = losses.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0)
        loss = lambda p: train.stage2_loss(p, batch, latents, aux, CFG, train.RawFeatures())[0]
    tx = train.make_optimizer(TCFG)
    trainable, frozen = train.split_params(params, stage)
    before = float(loss(params))
    new_tr, _, total, _ = train.train_step(
        trainable, tx.init(trainable), frozen, batch, latents, aux, stage, CFG, train.RawFeatures(), tx
    )
    assert float(total) == pytest.approx(before, rel=1e-5)
    after = float(loss({**frozen, **new_tr}))
    assert after < before
    # Frozen modules are untouched by construction; the trainable ones moved.
    assert set(new_tr) == set(train.STAGE1_MODULES if stage == 1 else train.STAGE2_MODULES)


def test_stage2_freezes_g1_g2_and_runs_end_to_end(tmp_path):
    ds, latents = random_data()
    res = train.train(ds, latents, train.RawFeatures(), CFG, TCFG)
    assert [h["stage"] for h in res.history] == [1, 1, 2, 2]
    assert all(np.isfinite(h["loss"]) for h in res.history)
    # Train stage 1 only (stop after 2), then compare G1/G2 after stage 2: unchanged.
    res1 = train.train(ds, latents, train.RawFeatures(), CFG, TCFG, stop_after=2)
    for name in ("g1", "g2", "g4"):
        jax.tree.map(np.testing.assert_array_equal, res1.params[name], res.params[name])
    assert not all(
        jax.tree.leaves(
            jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), res1.params["g3"], res.params["g3"])
        )
    )


def test_resume_gives_same_weights_as_uninterrupted(tmp_path):
    ds, latents = random_data()
    full = train.train(ds, latents, train.RawFeatures(), CFG, TCFG, checkpoint_dir=tmp_path / "a")
    # Interrupted mid-stage-1 (after epoch 1) and mid-stage-2 (after epoch 3), each resumed.
    for stop in (1, 3):
        d = tmp_path / f"b{stop}"
        part = train.train(ds, latents, train.RawFeatures(), CFG, TCFG, checkpoint_dir=d, stop_after=stop)
        assert len(part.history) == stop and checkpoint.latest_step(d) == stop
        resumed = train.train(ds, latents, train.RawFeatures(), CFG, TCFG, checkpoint_dir=d)
        jax.tree.map(np.testing.assert_array_equal, full.params, resumed.params)
        assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]


def test_checkpoint_round_trip_bit_exact_and_errors(tmp_path):
    ds, latents = random_data()
    d = tmp_path / "ck"
    res = train.train(ds, latents, train.RawFeatures(), CFG, TCFG, checkpoint_dir=d, stop_after=3)
    abstract = lambda meta: train.abstract_state(*train.configs_from_meta(meta, "x"), train.STAGE2)
    state, meta, step = checkpoint.restore(d, abstract)
    assert step == 3 and meta["epochs_done"] == 3 and meta["model"] == dataclasses.asdict(CFG)
    jax.tree.map(np.testing.assert_array_equal, state["params"], res.params)
    assert type(state["opt_state"]) is type(train.make_optimizer(TCFG).init({"g3": res.params["g3"]}))

    # Shape mismatch: a checkpoint of another size asked for with this config.
    other = dataclasses.replace(CFG, conv_channels=7)
    with pytest.raises(InputError, match="differs"):
        train.train(ds, latents, train.RawFeatures(), other, TCFG, checkpoint_dir=d)
    wrong = lambda meta: train.abstract_state(other, TCFG, train.STAGE2)
    with pytest.raises(InputError, match=str(d)):
        checkpoint.restore(d, wrong)
    # Missing folder / empty folder.
    with pytest.raises(InputError, match="no checkpoint"):
        checkpoint.restore(tmp_path / "nope", abstract)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no complete checkpoint"):
        checkpoint.restore(tmp_path / "empty", abstract)
    # Corrupt: truncate every array file of the latest step.
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    for f in (bad / "3" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and f.suffix != ".json" and "metadata" not in f.name:
            f.write_bytes(b"\0garbage")
    with pytest.raises(InputError, match="bad"):
        checkpoint.restore(bad, abstract)
    # Partial: the meta item removed.
    part = tmp_path / "partial"
    shutil.copytree(d, part)
    shutil.rmtree(part / "3" / "meta")
    with pytest.raises(InputError, match="partial"):
        checkpoint.restore(part, abstract)


def test_pair_list_losses_equal_dense_forms():
    ds, latents = random_data(seed=3)
    lat = (None, jax.tree.map(jnp.asarray, latents))
    params = mod.init_params(jax.random.key(2), CFG)
    batch = take(ds, np.arange(E), pair_list_size(ds, E))
    weights = {"pair": jnp.float32(2.5), "init": jnp.float32(1.5)}
    _, parts = train.stage1_loss(params, batch, lat, weights, CFG, train.RawFeatures())
    margins = losses.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0)
    _, parts2 = train.stage2_loss(params, batch, lat, margins, CFG, train.RawFeatures())
    # Dense reference: every (n, m) of every example through the module's broadcasting __call__.
    (f3d_d, f2d_d), (f3d_t, f2d_t) = train._gather_features(lat, train.RawFeatures(), batch)
    fd, ft = mod.fuse(params, CFG, f3d_d, f2d_d), mod.fuse(params, CFG, f3d_t, f2d_t)
    m = mod.build_modules(CFG)
    logits = m["g2"].apply({"params": params["g2"]}, fd, ft)
    want = losses.feature_distance_loss(logits, batch["positive"], batch["pair_mask"], weights["pair"])
    assert float(parts["feat"]) == pytest.approx(float(want), rel=1e-5)
    alpha, beta = m["g3"].apply({"params": params["g3"]}, fd, ft)
    d = mod.combined_distance(batch["d_mah"], jax.nn.sigmoid(logits), alpha, beta)
    want2 = losses.coefficient_loss(d, batch["positive"], batch["pair_mask"], margins)
    for k in ("contr", "pos", "neg"):
        assert float(parts2[k]) == pytest.approx(float(want2[k]), rel=1e-5, abs=1e-6)
