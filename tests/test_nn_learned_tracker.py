"""Learned path in the core tracker: neutral modules == baseline, births gated by G4, stored track
projections == those of the last matched detection, pair labels of a hand-made scene, load_for_tracking."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import tracker
from mmot_jax.errors import InputError
from mmot_jax.nn import learned_tracker as lt
from mmot_jax.nn import modules as mod
from mmot_jax.nn import pair_lists as pl
from mmot_jax.nn import pairs, train
from mmot_jax.types import Detections, SceneGT, TrackerConfig, TrackerParams

CFG = mod.ModelConfig(
    mode="2d3d", f3d_channels=4, f3d_size=3, f2d_dim=6, g1_hidden=8, conv_channels=6, mlp_hidden=5
)
C = 2
TCONF = TrackerConfig(capacity=8, num_classes=C)


def tparams(threshold=11.0):
    eye = lambda d, v: np.broadcast_to(np.eye(d) * v, (C, d, d)).astype(np.float32)
    return TrackerParams(
        P0=jnp.asarray(eye(11, 1.0)),
        Q=jnp.asarray(eye(11, 0.1)),
        R=jnp.asarray(eye(9, 0.1)),
        obs_mask=jnp.ones(9, jnp.float32),
        threshold=jnp.float32(threshold),
        centre_gate=jnp.ones(C, jnp.float32),
        max_age=jnp.int32(2),
        min_hits=jnp.int32(1),
        min_score=jnp.float32(0.0),
    )


def scenes(s=2, t=5, n=6, seed=0):
    """Objects moving at constant velocity, detected with small noise, some missed; GT alongside."""
    rng = np.random.default_rng(seed)
    box = np.zeros((s, t, n, 7), np.float32)
    box[..., 4:7] = [4.0, 2.0, 1.5]
    start = rng.uniform(-20, 20, (s, 1, n, 2))
    vel = rng.uniform(-1, 1, (s, 1, n, 2))
    xy = start + vel * np.arange(t)[None, :, None, None]
    box[..., :2] = xy + rng.normal(0, 0.05, xy.shape)
    valid = rng.random((s, t, n)) < 0.85
    label = np.broadcast_to(rng.integers(0, C, (s, 1, n)), (s, t, n)).astype(np.int32)
    dets = Detections(
        box=box,
        vel=np.broadcast_to(vel, (s, t, n, 2)).astype(np.float32),
        score=rng.uniform(0.2, 1, (s, t, n)).astype(np.float32),
        label=label,
        valid=valid,
        frame_valid=np.ones((s, t), bool),
    )
    gts = []
    for i in range(s):
        gbox = np.zeros((t, n, 7))
        gbox[..., :2] = xy[i]
        gts.append(
            SceneGT(
                box=gbox,
                vel=np.zeros((t, n, 2)),
                track_id=np.broadcast_to(np.arange(n) + 100, (t, n)),
                label=label[i],
                valid=np.ones((t, n), bool),
            )
        )
    rng2 = np.random.default_rng(seed + 1)
    latents = {
        "f3d": rng2.normal(size=(s, t, n, *CFG.f3d_shape)).astype(np.float32),
        "f2d": rng2.normal(size=(s, t, n, CFG.f2d_dim)).astype(np.float32),
    }
    return dets, gts, latents


def _set(params, name, path, fn):
    p = jax.tree.map(lambda x: x, params)
    node = p[name]
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = fn(node[path[-1]])
    return p


def _assert_same(a, b):
    for f in ("track_id", "reported", "det_index"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    np.testing.assert_allclose(a.box, b.box, rtol=1e-5, atol=1e-5)


def test_neutral_modules_reproduce_the_baseline():
    dets, _, latents = scenes()
    base = tracker.track_batch(tparams(), jax.tree.map(jnp.asarray, dets), TCONF)
    params = mod.init_params(jax.random.key(0), CFG)
    # alpha = beta = 0 (G3 output layer zero) and P = sigmoid(large) = 1: D = D_mah, every birth allowed.
    params = _set(params, "g3", ("trunk", "out", "kernel"), jnp.zeros_like)
    params = _set(params, "g3", ("trunk", "out", "bias"), jnp.zeros_like)
    params = _set(params, "g4", ("out", "kernel"), jnp.zeros_like)
    params = _set(params, "g4", ("out", "bias"), lambda b: b + 50.0)
    model = lt.LearnedModel(params, CFG, {})
    out = lt.track_batch(tparams(), dets, TCONF, model, latents, train.RawFeatures())
    _assert_same(out, base)
    off = lt.track_batch(
        tparams(), dets, TCONF, model.with_switches(False, False), latents, train.RawFeatures()
    )
    _assert_same(off, base)


def test_scene_chunking_does_not_change_outputs():
    # lax.map over chunks of vmapped scenes vs one vmap over all: the same per-scene computation.
    dets, _, latents = scenes(s=5, seed=3)
    model = lt.LearnedModel(mod.init_params(jax.random.key(1), CFG), CFG, {})
    whole = lt.track_batch(tparams(), dets, TCONF, model, latents, train.RawFeatures(), scene_chunk=None)
    for chunk in (1, 2):
        out = lt.track_batch(tparams(), dets, TCONF, model, latents, train.RawFeatures(), scene_chunk=chunk)
        _assert_same(out, whole)
        np.testing.assert_array_equal(out.overflow, whole.overflow)


def _trained_like(seed=0):
    """Module weights with a non-trivial G3 (alpha, beta != 0): the learned cost departs from D_mah."""
    params = mod.init_params(jax.random.key(seed), CFG)
    return _set(params, "g3", ("trunk", "out", "kernel"),
                lambda k: 3.0 * jax.random.normal(jax.random.key(seed + 7), k.shape))


def _candidate_counts(dets, out, min_score=0.0):
    """[S, T] same-class (active detection, live track) pairs of each frame, from the run's own outputs
    (the live tracks before frame t are those of the table after frame t - 1)."""
    active = np.asarray(dets.valid) & (np.asarray(dets.score) >= min_score)
    active = active & np.asarray(dets.frame_valid)[..., None]
    live = np.asarray(out.track_id) >= 0  # [S, T, M]
    label = np.asarray(out.label)
    counts = np.zeros(active.shape[:2], np.int64)
    for s in range(active.shape[0]):
        for t in range(1, active.shape[1]):
            same = np.asarray(dets.label)[s, t][:, None] == label[s, t - 1][None, :]
            counts[s, t] = (active[s, t][:, None] & live[s, t - 1][None, :] & same).sum()
    return counts


@pytest.mark.parametrize("block", [None, 7])
def test_pair_list_equals_dense_form(block):
    # 12 detections x 32 slots: the data-sized budget (pair_lists.class_pair_bound) is below N x M.
    # block 7: several trips of the pairwise MLPs per frame, the last one overlapping its neighbour.
    dets, _, latents = scenes(s=3, t=7, n=12, seed=4)
    config = TrackerConfig(capacity=32, num_classes=C)
    model = lt.LearnedModel(_trained_like(), CFG, {})
    dense = lt.track_batch(tparams(), dets, config, model, latents, train.RawFeatures())
    sized = model.sized_pairs(dets, config, max_age=2, min_score=0.0)
    assert sized.pairs.budget is not None and sized.pairs.budget < 12 * 32
    if block is not None:
        sized = sized.with_pairs(dataclasses.replace(sized.pairs, block=block))
    listed = lt.track_batch(tparams(), dets, config, sized, latents, train.RawFeatures())
    _assert_same(listed, dense)
    np.testing.assert_array_equal(listed.pair_overflow, 0)
    assert dense.pair_overflow is None
    # the learned cost matters here: the baseline tracks differently
    base = tracker.track_batch(tparams(), jax.tree.map(jnp.asarray, dets), config)
    assert not np.array_equal(np.asarray(base.det_index), np.asarray(dense.det_index))
    # the budget bounds every frame's candidate pairs
    assert _candidate_counts(dets, dense).max() <= pl.class_pair_bound(
        np.asarray(dets.valid) & (np.asarray(dets.score) >= 0), dets.label, dets.frame_valid, 2, 32)


def test_encoding_the_valid_detections_before_the_scan_equals_the_scan():
    dets, _, latents = scenes(s=3, t=7, n=12, seed=8)
    config = TrackerConfig(capacity=32, num_classes=C)
    model = lt.LearnedModel(_trained_like(2), CFG, {})
    in_scan = lt.track_batch(tparams(), dets, config, model, latents, train.RawFeatures())
    sized = model.sized_encoder(dets)
    most = np.asarray(dets.valid).reshape(3, -1).sum(axis=1).max()
    assert sized.encode_rows % lt.ENCODE_BLOCK == 0 and most <= sized.encode_rows < most + lt.ENCODE_BLOCK
    before = lt.track_batch(tparams(), dets, config, sized, latents, train.RawFeatures(), scene_chunk=2)
    _assert_same(before, in_scan)
    # the per-chunk encodings [T, N, 4K + 1] over the memory cap: encoded in the scan
    assert model.sized_encoder(dets, memory_bytes=100).encode_rows is None


def test_pair_budget_overflow_is_counted():
    dets, _, latents = scenes(s=2, t=6, n=12, seed=5)
    config = TrackerConfig(capacity=32, num_classes=C)
    model = lt.LearnedModel(_trained_like(1), CFG, {}).with_pairs(pl.PairPlan(budget=5))
    out = lt.track_batch(tparams(), dets, config, model, latents, train.RawFeatures())
    want = np.maximum(_candidate_counts(dets, out) - 5, 0)
    assert want.sum() > 0
    np.testing.assert_array_equal(out.pair_overflow, want)


def test_class_pair_bound_hand_cases():
    # frame 0: class 0 x2, class 1 x1; frame 1: class 0 x1, class 1 x3; max_age 1 (window: frame 0).
    label = np.array([[[0, 0, 1, -1], [0, 1, 1, 1]]])
    active = label >= 0
    fv = np.ones((1, 2), bool)
    # capacity 10: 1 x 2 + 3 x 1 = 5; capacity 2: class 1 (3 dets) takes its 1 track, class 0 one: 3 + 1
    assert pl.class_pair_bound(active, label, fv, 1, 10) == 5
    assert pl.class_pair_bound(active, label, fv, 1, 2) == 4
    assert pl.class_pair_bound(active, label, fv, 0, 10) == 0
    assert pl.sized_budget(5, 12, 32) == pl.BUDGET_MULTIPLE
    assert pl.sized_budget(5, 4, 8) is None  # no smaller than the 4 x 8 grid: dense


def test_class_pair_bound_is_attained_when_nothing_matches():
    # Nothing is admissible (T < 0): every detection starts a track that lives max_age frames, so frame t
    # has n(t) (n(t-1) + n(t-2)) candidate pairs: the bound.
    dets, _, _ = scenes(s=2, t=8, n=10, seed=6)
    dets = dets.replace(label=np.zeros_like(dets.label))
    config = TrackerConfig(capacity=64, num_classes=C)
    out = tracker.track_batch(tparams(threshold=-1.0), jax.tree.map(jnp.asarray, dets), config)
    counts = _candidate_counts(dets, out)
    n = np.asarray(dets.valid).sum(axis=2)
    want = np.zeros_like(counts)
    want[:, 1] = n[:, 1] * n[:, 0]
    want[:, 2:] = n[:, 2:] * (n[:, 1:-1] + n[:, :-2])
    np.testing.assert_array_equal(counts, want)
    assert pl.class_pair_bound(np.asarray(dets.valid), dets.label, dets.frame_valid, 2, 64) == want.max()


def test_birth_gate_and_cost_shift():
    dets, _, latents = scenes()
    params = mod.init_params(jax.random.key(0), CFG)
    never = _set(
        _set(params, "g4", ("out", "kernel"), jnp.zeros_like), "g4", ("out", "bias"), lambda b: b - 50.0
    )
    out = lt.track_batch(
        tparams(),
        dets,
        TCONF,
        lt.LearnedModel(never, CFG, {}).with_switches(use_dc=False),
        latents,
        train.RawFeatures(),
    )
    assert (np.asarray(out.track_id) == -1).all()
    # alpha = 100, beta = -10 everywhere: D = D_mah + 100 (D_feat + 9.5) > T, nothing ever matches.
    far = _set(params, "g3", ("trunk", "out", "kernel"), jnp.zeros_like)
    far = _set(far, "g3", ("trunk", "out", "bias"), lambda b: jnp.array([100.0, -10.0]))
    out = lt.track_batch(
        tparams(),
        dets,
        TCONF,
        lt.LearnedModel(far, CFG, {}).with_switches(use_ti=False),
        latents,
        train.RawFeatures(),
    )
    base = tracker.track_batch(tparams(), jax.tree.map(jnp.asarray, dets), TCONF)
    assert (np.asarray(base.det_index) >= 0).sum() > 0
    # No pair is ever admissible: every valid detection starts a track (or overflows the capacity).
    births = (np.asarray(out.det_index) >= 0).sum() + np.asarray(out.overflow).sum()
    assert births == np.asarray(dets.valid).sum()


def test_ti_mode_paper_reports_g4_births_at_once():
    # G4 accepts every birth (P = sigmoid(50)), min_hits 3. "gate": G4 in front of the PT rule, so the
    # baseline with min_hits 3; "paper": every track is born by G4 and reported from its first frame,
    # which is the baseline's rule with min_hits 1 (every live track with tsu < max_age).
    dets, _, latents = scenes(s=3, t=8, seed=4)
    params = mod.init_params(jax.random.key(0), CFG)
    params = _set(params, "g4", ("out", "kernel"), jnp.zeros_like)
    params = _set(params, "g4", ("out", "bias"), lambda b: b + 50.0)
    model = lt.LearnedModel(params, CFG, {}).with_switches(use_dc=False)
    three = tparams().replace(min_hits=jnp.int32(3))
    jdets = jax.tree.map(jnp.asarray, dets)
    for ti_mode, baseline_hits in (("gate", 3), ("paper", 1)):
        m = model.with_switches(ti_mode=ti_mode)
        assert m.hooks.birth_confirms == (ti_mode == "paper")
        out = lt.track_batch(three, dets, TCONF, m, latents, train.RawFeatures())
        base = tracker.track_batch(tparams().replace(min_hits=jnp.int32(baseline_hits)), jdets, TCONF)
        _assert_same(out, base)
    gated = model.with_switches(ti_mode="gate")
    gate = lt.track_batch(three, dets, TCONF, gated, latents, train.RawFeatures())
    paper = lt.track_batch(three, dets, TCONF, model, latents, train.RawFeatures())
    assert np.asarray(paper.reported).sum() > np.asarray(gate.reported).sum()  # the modes do differ here
    assert model.cfg.ti_mode == "paper"  # the default
    with pytest.raises(InputError, match="ti_mode"):
        model.with_switches(ti_mode="always")


def test_tracks_store_projections_of_last_matched_detection():
    dets, _, latents = scenes(s=1)
    params = mod.init_params(jax.random.key(1), CFG)
    cfg = dataclasses.replace(CFG, use_ti=False)
    params = {k: v for k, v in params.items() if k != "g4"}
    frame = jax.tree.map(lambda x: jnp.asarray(x[0]), dets)
    lat = jax.tree.map(lambda x: jnp.asarray(x[0]), latents)
    hooks = lt.make_hooks(cfg)
    state = tracker.init_state(tparams(), TCONF, lt._encoding_template(cfg, frame.valid.shape[-1]))
    # jitted (one program each): op by op, the frames' steps and projections were thousands of compiles
    step = jax.jit(tracker.step, static_argnums=(3, 4))
    encode = jax.jit(lambda p, lat_t: mod.encode_detections(p, cfg, *train.RawFeatures()(None, lat_t)))
    g2_module = mod.build_modules(cfg)["g2"]
    project = jax.jit(lambda p, f3, f2: g2_module.apply(
        {"params": p["g2"]}, mod.fuse(p, cfg, f3, f2), method="project_trk"))
    last = {}
    for t in range(frame.valid.shape[0]):
        f = jax.tree.map(lambda x, t=t: x[t], frame)
        enc = encode(params, {k: v[t] for k, v in lat.items()})
        state, out = step(tparams(), state, f, TCONF, hooks, enc, params)
        for m, d in enumerate(np.asarray(out.det_index)):
            if d >= 0:
                last[m] = (t, d)
        for m, (tt, d) in last.items():
            if bool(state.valid[m]):
                g2 = project(params, lat["f3d"][tt, d][None], lat["f2d"][tt, d][None])
                np.testing.assert_allclose(state.feature.g2_trk[m], g2[0], rtol=1e-5, atol=1e-5)


def test_pair_labels_of_a_hand_made_scene():
    # Two objects 30 m apart, detected exactly at the GT positions; object 1 missed at frame 1.
    t, n = 3, 3
    box = np.zeros((1, t, n, 7), np.float32)
    box[..., 4:7] = [4.0, 2.0, 1.5]
    box[0, :, 0, 0] = [0.0, 1.0, 2.0]
    box[0, :, 1, 0] = [30.0, 30.0, 30.0]
    box[0, :, 2, :2] = [[0.0, 1.5], [1.0, 1.5], [2.0, 1.5]]  # a duplicate of object 0, 1.5 m aside
    valid = np.ones((1, t, n), bool)
    valid[0, 1, 1] = False
    dets = Detections(
        box=box,
        vel=np.zeros((1, t, n, 2), np.float32),
        score=np.ones((1, t, n), np.float32),
        label=np.zeros((1, t, n), np.int32),
        valid=valid,
        frame_valid=np.ones((1, t), bool),
    )
    gbox = np.zeros((t, 2, 7))
    gbox[:, 0, 0] = [0.0, 1.0, 2.0]
    gbox[:, 1, 0] = 30.0
    gt = SceneGT(
        box=gbox,
        vel=np.zeros((t, 2, 2)),
        track_id=np.array([[7, 9]] * t),
        label=np.zeros((t, 2), np.int32),
        valid=np.ones((t, 2), bool),
    )
    p = tparams(threshold=100.0)  # everything matches the baseline gate
    ds = pairs.record_pairs(p, dets, [gt], TCONF, pairs.PairConfig(match_radius=2.0, record_gate=1e6))
    assert list(ds.frame) == [0, 1, 2]  # frame 0: births only (G4 targets), no pairs
    assert not ds.pair_mask[0].any()
    np.testing.assert_array_equal(ds.init_mask[0], [True, True, True])
    # both objects are free; the duplicate (1.5 m aside) is the second detection of object 7 this frame
    np.testing.assert_array_equal(ds.init_target[0], [1.0, 1.0, 0.0])
    old = pairs.record_pairs(p, dets, [gt], TCONF, pairs.PairConfig(record_gate=1e6, init_target="near_gt"))
    np.testing.assert_array_equal(old.init_target[0], [1.0, 1.0, 1.0])  # near_gt: within 2 m of a GT box
    # Frame 1: tracks from frame-0 births in slots 0, 1, 2 (det order). Det 1 invalid.
    f1 = 1
    np.testing.assert_array_equal(ds.trk_frame[f1][:3], [0, 0, 0])
    np.testing.assert_array_equal(ds.trk_det[f1][:3], [0, 1, 2])
    pos = ds.positive[f1][:, :3]
    # det 0 (object 7) vs track 0 (object 7) and track 2 (duplicate, closest GT = object 7): positive
    np.testing.assert_array_equal(pos, [[True, False, True], [False, False, False], [True, False, True]])
    assert ds.pair_mask[f1][1].sum() == 0  # invalid detection: no pairs
    # Frame 2: object 1 coasted one frame, its track stored frame 0's detection.
    f2 = 2
    assert ds.positive[f2][1, 1] and ds.trk_frame[f2][1] == 0 and ds.trk_det[f2][1] == 1
    st = ds.stats()
    assert st["pairs_pos"] == int((ds.positive & ds.pair_mask).sum())


def _g4_scene():
    """Hand-built scene for G4's targets (one class, 3 frames, 4 detection slots, GT objects A-D).

    t=0: a0 on A, f0 a false positive at (50, 50).  t=1: a1 on A, d1 a duplicate of A 1 m aside, c1 on C
    (new).  t=2: A missed (its track coasts), e2 a duplicate of A 1.5 m aside, b2 on B (never tracked so
    far), c2 on C, g2 on D (new) 3 m from the false positive's coasting track.
    """
    xy = {0: [(0, 0), (50, 50)], 1: [(0, 0), (1, 0), (20, 0)], 2: [(0, 1.5), (10, 0), (20, 0), (50, 53)]}
    t, n = 3, 4
    box = np.zeros((1, t, n, 7), np.float32)
    box[..., 4:7] = [1.0, 1.0, 1.5]
    valid = np.zeros((1, t, n), bool)
    for f, rows in xy.items():
        box[0, f, : len(rows), :2] = rows
        valid[0, f, : len(rows)] = True
    dets = Detections(box=box, vel=np.zeros((1, t, n, 2), np.float32), score=np.ones((1, t, n), np.float32),
                      label=np.zeros((1, t, n), np.int32), valid=valid, frame_valid=np.ones((1, t), bool))
    gbox = np.zeros((t, 4, 7))
    gbox[:, :, :2] = [(0, 0), (10, 0), (20, 0), (50, 53)]  # A, B, C, D
    gvalid = np.array([[1, 1, 0, 0], [1, 1, 1, 0], [1, 1, 1, 1]], bool)
    gt = SceneGT(box=gbox, vel=np.zeros((t, 4, 2)), track_id=np.broadcast_to([11, 12, 13, 14], (t, 4)),
                 label=np.zeros((t, 4), np.int32), valid=gvalid)
    return dets, gt


def test_g4_target_is_the_decision_on_a_hand_built_scene():
    dets, gt = _g4_scene()
    # T = 0.3: only the exact re-detections match (a1, c2); every duplicate stays unmatched
    p = tparams(threshold=0.3).replace(max_age=jnp.int32(3))
    ds = pairs.record_pairs(p, dets, [gt], TCONF)
    old = pairs.record_pairs(p, dets, [gt], TCONF, pairs.PairConfig(init_target="near_gt"))
    assert list(ds.frame) == [0, 1, 2]
    mask = [[1, 1, 0, 0], [0, 1, 1, 0], [1, 1, 0, 1]]
    np.testing.assert_array_equal(ds.init_mask[:, :4], np.array(mask, bool))
    # t=0: A free -> a0 1; f0 near no GT -> 0.  t=1: d1 duplicates A, held by the track that took a1 -> 0;
    # C free -> 1.  t=2: e2 duplicates A, held by its coasting track -> 0; B free -> 1; D free (the
    # false positive's track holds no object) -> 1.
    want = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 1]], np.float32)
    np.testing.assert_array_equal(np.where(ds.init_mask, ds.init_target, 0)[:, :4], want)
    want_old = np.array([[1, 0, 0, 0], [0, 1, 1, 0], [1, 1, 0, 1]], np.float32)  # every near-GT one is 1
    np.testing.assert_array_equal(np.where(old.init_mask, old.init_target, 0)[:, :4], want_old)
    assert ds.stats()["init_pos"] == 4 and old.stats()["init_pos"] == 6


def test_free_gt_target_one_birth_per_free_object():
    gt = {"xy": jnp.array([[0.0, 0.0], [5.0, 0.0], [9.0, 0.0]]), "track_id": jnp.array([0, 1, 2]),
          "label": jnp.array([0, 0, 1]), "valid": jnp.array([True, True, True])}
    det_xy = jnp.array([[0.5, 0.0], [-0.2, 0.0], [5.0, 1.0], [9.0, 0.0], [5.5, 0.0], [30.0, 0.0]])
    det_label = jnp.array([0, 0, 0, 0, 0, 0])
    candidate = jnp.array([True, True, True, True, False, True])
    # object 1 held by a track; det 4 (on object 1, not a candidate) plays no part; det 3 is class 0
    # but object 2 is class 1
    held = jnp.array([1, pairs.NO_GT])
    got = pairs.free_gt_target(det_xy, det_label, candidate, gt, held, 2.0)
    np.testing.assert_array_equal(got, [0.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # det 1 is the closest to object 0
    free = pairs.free_gt_target(det_xy, det_label, candidate, gt, jnp.array([pairs.NO_GT] * 2), 2.0)
    np.testing.assert_array_equal(free, [0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    assert pairs.free_gt_target(det_xy[:0], det_label[:0], candidate[:0], gt, held, 2.0).shape == (0,)


def test_load_for_tracking_round_trip(tmp_path):
    dets, gts, latents = scenes(s=2)
    ds = pairs.record_pairs(tparams(), dets, gts, TCONF)
    st = ds.stats()
    assert st["pairs_pos"] > 0 and st["pairs_neg"] >= 0
    tcfg = train.TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=4, progress=False)
    res = train.train(ds, latents, train.RawFeatures(), CFG, tcfg, checkpoint_dir=tmp_path / "ck")
    model = lt.load_for_tracking(tmp_path / "ck")
    assert model.cfg == CFG
    jax.tree.map(np.testing.assert_array_equal, model.params, res.params)
    out = lt.track_batch(tparams(), dets, TCONF, model, latents, train.RawFeatures())
    assert out.track_id.shape == (2, 5, TCONF.capacity)
    with pytest.raises(InputError, match="lacks"):
        model.with_switches(use_dc=False).with_switches(use_dc=True)
    with pytest.raises(InputError):
        lt.load_for_tracking(tmp_path / "missing")


@pytest.mark.parametrize("size,block", [(10, 4), (12, 4), (3, 8), (7, 1)])
def test_map_prefix_computes_the_blocks_the_prefix_fills(size, block):
    # NumPy reference: fn on every row, kept on the rows of the blocks [0, ceil(count / b) b) (the last
    # block clipped to the list), zero past them; counts differ per scene under vmap.
    rng = np.random.default_rng(size * block)
    rows = {"a": rng.normal(size=(3, size, 2)).astype(np.float32), "k": rng.integers(0, 9, (3, size))}
    counts = np.array([0, min(size, block + 1), size], np.int32)

    def fn(x):
        return {"y": x["a"].sum(-1) * 2.0 + x["k"], "z": x["a"] ** 2}

    out = jax.jit(jax.vmap(lambda r, c: pl.map_prefix(fn, r, c, block)))(rows, counts)
    b = min(block, size)
    for i, count in enumerate(counts):
        done = min(size, -(-int(count) // b) * b)
        keep = np.arange(size) < done
        want_y = np.where(keep, rows["a"][i].sum(-1) * 2.0 + rows["k"][i], 0.0)
        np.testing.assert_allclose(np.asarray(out["y"][i]), want_y, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(out["z"][i]), np.where(keep[:, None], rows["a"][i] ** 2, 0.0),
                                   rtol=1e-6)


@pytest.mark.parametrize("block", [1, 4, 16])
@pytest.mark.parametrize("batched_weights", [False, True])
def test_gathered_prefix_pooled_over_a_batch_equals_each_scene_alone(block, batched_weights):
    # NumPy reference per scene: fn on the rows gathered at the first count list entries. Under vmap
    # the lists are pooled (or, with per-scene weights, vmapped); either way each scene's used rows
    # must equal its own computation. Tables: det rows [N, 3], a [N, M] table indexed by (det, trk).
    rng = np.random.default_rng(block + 10 * batched_weights)
    s, n, m, p = 4, 5, 6, 12
    det_tab = rng.normal(size=(s, n, 3)).astype(np.float32)
    pair_tab = rng.normal(size=(s, n, m)).astype(np.float32)
    det = rng.integers(0, n, (s, p)).astype(np.int32)
    trk = rng.integers(0, m, (s, p)).astype(np.int32)
    counts = np.array([0, 5, p, 1], np.int32)
    w = rng.normal(size=(s, 3) if batched_weights else (3,)).astype(np.float32)

    def fn(weights, g):
        return g["det"] @ weights + g["pair"]

    def one(wi, dt, pt, d, t, c):
        return pl.map_gathered_prefix(fn, wi, {"det": dt, "pair": pt}, {"det": d, "pair": (d, t)}, c, block)

    w_axis = 0 if batched_weights else None
    out = np.asarray(jax.jit(jax.vmap(one, in_axes=(w_axis, 0, 0, 0, 0, 0)))(w, det_tab, pair_tab, det, trk,
                                                                            counts))
    alone = np.asarray(jax.jit(one)(w[1] if batched_weights else w, det_tab[1], pair_tab[1], det[1], trk[1],
                                    counts[1]))
    for i, c in enumerate(counts):
        wi = w[i] if batched_weights else w
        want = det_tab[i][det[i]] @ wi + pair_tab[i][det[i], trk[i]]
        np.testing.assert_allclose(out[i, :c], want[:c], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(alone[:counts[1]], out[1, :counts[1]], rtol=1e-5, atol=1e-6)


def test_pair_plan_block_must_be_positive():
    with pytest.raises(ValueError, match="block"):
        pl.PairPlan(budget=64, block=0)


def test_encoding_in_small_blocks_encodes_every_valid_detection():
    rng = np.random.default_rng(2)
    valid = rng.random((5, 6)) < 0.6
    lat = {"x": rng.normal(size=(5, 6, 3)).astype(np.float32)}
    score = rng.random((5, 6)).astype(np.float32)
    rows = 32  # >= the 5 x 6 slots, several blocks of 4 rows (the valid ones fill about 5 of them)

    def encode(lat_rows, score_rows):
        return {"e": lat_rows["x"] * 3.0 + score_rows[:, None]}

    enc = jax.jit(lambda la, sc, va: lt._encode_valid(encode, la, sc, va, rows, block=4))(lat, score, valid)
    want = np.where(valid[..., None], lat["x"] * 3.0 + score[..., None], 0.0)
    np.testing.assert_allclose(np.asarray(enc["e"]), want, rtol=1e-6, atol=1e-6)
