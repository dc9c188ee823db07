"""Training: one step decreases each stage's loss, determinism, resume == uninterrupted, checkpoints;
the data-sufficiency guard on hand-counted examples, recorded at training and applied when tracking."""

import dataclasses
import logging
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax.errors import InputError
from mmot_jax.experiments_lib.learned import load_model
from mmot_jax.nn import checkpoint, guard, losses, train
from mmot_jax.nn import learned_tracker as lt
from mmot_jax.nn import modules as mod
from mmot_jax.nn.pairs import PairDataset, pair_list_size, take
from mmot_jax.settings import NoModel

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
        det_score=rng.random((E, N)).astype(np.float32),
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


def hand_counted_examples():
    """Two frame examples with 3 positive pairs and 2 positive births, counted by hand below.

    Pairs (example, n, m) in the mask: (0,0,0)+ (0,0,1)- (1,0,0)+ (1,1,1)+ -> 3 positives; (0,1,1) is
    marked positive but outside the mask (not recorded), so it must not count. Births (example, n) in
    the mask: (0,0)=1 (0,1)=0 (1,0)=1 -> 2 positives; (1,1)=1 is outside the mask.
    """
    pair_mask = np.zeros((2, N, M), bool)
    positive = np.zeros((2, N, M), bool)
    for e, n, m, pos in [(0, 0, 0, True), (0, 0, 1, False), (1, 0, 0, True), (1, 1, 1, True)]:
        pair_mask[e, n, m], positive[e, n, m] = True, pos
    positive[0, 1, 1] = True
    init_mask = np.zeros((2, N), bool)
    init_target = np.zeros((2, N), np.float32)
    init_mask[0, :2] = init_mask[1, 0] = True
    init_target[0, 0] = init_target[1, 0] = init_target[1, 1] = 1.0
    _, latents = random_data()
    ds = PairDataset(
        scene=np.array([0, 1], np.int32), frame=np.array([1, 2], np.int32),
        trk_frame=np.zeros((2, M), np.int32), trk_det=np.zeros((2, M), np.int32),
        positive=positive, pair_mask=pair_mask, d_mah=np.full((2, N, M), 5.0, np.float32),
        init_target=init_target, init_mask=init_mask, det_score=np.full((2, N), 0.5, np.float32),
    )
    return ds, latents


def test_data_guard_thresholds_by_hand():
    # KITTI train's Cyclist counts (364 positive pairs, 17 positive births) against the defaults.
    cyclist = train.data_guard({"pairs_pos": 364, "init_pos": 17}, train.TrainConfig())
    assert cyclist == {"use_dc": False, "use_ti": False, "pairs_pos": 364, "init_pos": 17,
                       "min_positive_pairs": 600, "min_positive_births": 30}
    # a count equal to its threshold is enough; threshold 0 never guards
    edge = train.TrainConfig(min_positive_pairs=364, min_positive_births=18)
    assert [train.data_guard({"pairs_pos": 364, "init_pos": 17}, edge)[k] for k in ("use_dc", "use_ti")] == [
        True, False]
    off = train.TrainConfig(min_positive_pairs=0, min_positive_births=0)
    assert train.data_guard({"pairs_pos": 0, "init_pos": 0}, off)["use_ti"] is True
    reasons = train.guard_reasons(cyclist)
    assert reasons == ["distance combination (G2+G3) off: 364 positive pairs < train.min_positive_pairs=600",
                       "track initialisation (G4) off: 17 positive births < train.min_positive_births=30"]
    assert train.guard_reasons(cyclist, use_dc=False, use_ti=False) == []  # nothing requested, nothing cut


def test_train_records_the_guard_of_hand_counted_examples(tmp_path):
    ds, latents = hand_counted_examples()
    tcfg = dataclasses.replace(TCFG, stage1_epochs=1, stage2_epochs=1, min_positive_pairs=4,
                               min_positive_births=2)
    res = train.train(ds, latents, train.RawFeatures(), CFG, tcfg, checkpoint_dir=tmp_path / "ck")
    want = {"use_dc": False, "use_ti": True, "pairs_pos": 3, "init_pos": 2, "min_positive_pairs": 4,
            "min_positive_births": 2}
    assert res.data_stats["guard"] == want
    # both modules are still trained (the guard acts when tracking) and the meta carries the guard
    assert set(res.params) == {"g1", "g2", "g3", "g4"}
    abstract = lambda meta: train.abstract_state(*train.configs_from_meta(meta, "x"), train.STAGE2)
    _, meta, _ = checkpoint.restore(tmp_path / "ck", abstract)
    assert meta["data_stats"]["guard"] == want and meta["train"]["min_positive_pairs"] == 4


def test_track_time_guard_reads_the_checkpoint(tmp_path, caplog):
    # what experiments/track.py does with model.checkpoint=...: load_model applies the guard
    ds, latents = hand_counted_examples()
    tcfg = dataclasses.replace(TCFG, stage1_epochs=1, stage2_epochs=1, min_positive_pairs=4,
                               min_positive_births=2)
    d = tmp_path / "ck"
    train.train(ds, latents, train.RawFeatures(), CFG, tcfg, checkpoint_dir=d)
    with caplog.at_level(logging.WARNING, logger=guard.__name__):
        model = load_model(NoModel(checkpoint=str(d)))
    assert (model.cfg.use_dc, model.cfg.use_ti) == (False, True)  # 3 < 4 positive pairs; 2 >= 2 births
    assert set(model.params) == {"g1", "g4"}
    lines = [r.getMessage() for r in caplog.records if r.name == guard.__name__]
    assert len(lines) == 1 and "\n" not in lines[0]
    assert "3 positive pairs < train.min_positive_pairs=4" in lines[0] and "baseline rule" in lines[0]
    record = model.meta["tracking_guard"]
    assert record["requested"] == {"use_dc": True, "use_ti": True}
    assert record["used"] == {"use_dc": False, "use_ti": True} and record["warning"] == lines[0]
    assert guard.uses_learned_modules(model)
    # a row that does not ask for DC loses nothing: no warning
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=guard.__name__):
        ti_only = load_model(NoModel(checkpoint=str(d), use_dc=False))
    assert ti_only.meta["tracking_guard"]["warning"] is None
    assert not [r for r in caplog.records if r.name == guard.__name__]
    # thresholds above both counts (as KITTI Cyclist): nothing learned is left -> the baseline runs
    full = lt.load_for_tracking(d)
    strict = dataclasses.replace(full, meta={**full.meta, "train": {**full.meta["train"],
                                                                   "min_positive_births": 3}})
    guarded, record = guard.apply_data_guard(strict, "hand case")
    assert record["used"] == {"use_dc": False, "use_ti": False}
    assert not guard.uses_learned_modules(guarded) and "2 positive births < train.min_positive_births=3" in (
        record["warning"])


def test_pair_list_size_from_the_batches():
    # P = the largest real pair count of the given batches (rounded up to PAIR_LIST_MULTIPLE), never
    # more than the worst case; every batch then fits take() exactly.
    from mmot_jax.nn import pairs as pairs_lib

    ds, _ = random_data(3)
    counts = ds.pair_mask.reshape(len(ds), -1).sum(axis=1)
    batches = [np.array([0, 1]), np.array([2, 3, 4]), np.array([5])]
    want = max(counts[[0, 1]].sum(), counts[[2, 3, 4]].sum(), counts[[5]].sum())
    mult = pairs_lib.PAIR_LIST_MULTIPLE
    got = pair_list_size(ds, 3, batches)
    assert got == -(-want // mult) * mult
    assert got <= pair_list_size(ds, 3)
    for b in batches:
        batch = take(ds, b, got)
        assert int(np.asarray(batch["pair_valid"]).sum()) == counts[b].sum()


def test_checkpoint_meta_without_g4_score_is_the_papers_g4():
    # Checkpoints written before G4 read the score have no "g4_score" key: their G4 has no score
    # weight, so they must restore as g4_score=False; new metas keep what they say.
    import dataclasses

    from mmot_jax.nn import modules as mod

    old = {k: v for k, v in dataclasses.asdict(mod.ModelConfig()).items() if k != "g4_score"}
    meta = {"model": old, "train": dataclasses.asdict(train.TrainConfig())}
    assert train.configs_from_meta(meta, "ckpt")[0].g4_score is False
    meta["model"] = dataclasses.asdict(mod.ModelConfig())
    assert train.configs_from_meta(meta, "ckpt")[0].g4_score is True


def test_compacted_track_axis_keeps_every_pair_and_both_losses():
    # compact_tracks cuts the track axis to the slots that hold a recorded pair: every example keeps
    # the same multiset of (detection, track source, label, D_mah) pairs, and both stages' losses on
    # the compacted batch equal those on the full one (up to float summation order).
    from mmot_jax.nn.pairs import TRACK_SLOT_MULTIPLE, compact_tracks

    ds, latents = random_data(3)
    wide = 3 * TRACK_SLOT_MULTIPLE
    pad = ((0, 0), (0, 0), (0, wide - M))
    rng = np.random.default_rng(4)
    spread = lambda x: np.concatenate([x, np.zeros((E, wide - M), x.dtype)], axis=1)  # noqa: E731
    full = dataclasses.replace(
        ds, pair_mask=np.pad(ds.pair_mask, pad), positive=np.pad(ds.positive, pad),
        d_mah=np.pad(ds.d_mah, pad), trk_frame=spread(ds.trk_frame), trk_det=spread(ds.trk_det))
    perm = np.stack([rng.permutation(wide) for _ in range(E)])  # used slots scattered over the axis
    rows = np.arange(E)[:, None]
    full = dataclasses.replace(
        full, trk_frame=full.trk_frame[rows, perm], trk_det=full.trk_det[rows, perm],
        **{k: np.take_along_axis(getattr(full, k), perm[:, None, :], axis=2)
           for k in ("pair_mask", "positive", "d_mah")})
    small = compact_tracks(full)
    assert small.trk_det.shape[1] == TRACK_SLOT_MULTIPLE < wide

    def pairs_of(d, e):
        n, m = np.nonzero(d.pair_mask[e])
        return sorted(zip(n.tolist(), d.trk_frame[e, m].tolist(), d.trk_det[e, m].tolist(),
                          d.positive[e, n, m].tolist(), d.d_mah[e, n, m].tolist(), strict=True))

    for e in range(E):
        assert pairs_of(small, e) == pairs_of(full, e)
    lat = (None, jax.tree.map(jnp.asarray, latents))
    params = mod.init_params(jax.random.key(1), CFG)
    weights = jax.tree.map(jnp.float32, train.class_weights(full, TCFG))
    margins = losses.CoefficientMargins.create(11.0, 6.0, 3.0, 3.0)
    got = {}
    for name, d_set in (("full", full), ("small", small)):
        batch = take(d_set, np.arange(E), pair_list_size(d_set, E))
        got[name] = (float(train.stage1_loss(params, batch, lat, weights, CFG, train.RawFeatures())[0]),
                     float(train.stage2_loss(params, batch, lat, margins, CFG, train.RawFeatures())[0]))
    assert got["small"] == pytest.approx(got["full"], rel=1e-5)
