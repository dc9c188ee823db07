"""Acceptance: the JAX tracker equals the independent NumPy oracle on >= 200 randomised scenes.

Scenes include empty frames, all-false-positive frames, crossing objects, headings near +-pi and pi
flips of the detector, capacity overflow, several classes, padded frames and masked velocity rows.
The comparison runs in float64 (jax.enable_x64) so that discrete decisions (gates, greedy order) are
those of the float64 oracle; a float32 run is checked separately on its agreement rate.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import kalman_axes, lifecycle, tracker
from mmot_jax.errors import InputError
from mmot_jax.types import NO_ID, Detections, TrackerConfig, TrackerParams
from tests.reference import numpy_tracker as ref

T, N, M, C = 14, 10, 8, 3


def make_params(rng: np.random.Generator, masked: bool, dtype=np.float64, axes: bool = False):
    """Random per-class SPD P0, Q, R; ``axes``: zero off the axis blocks (kalman_axes), with random
    position-rate cross terms (a principal block of a PSD matrix is PSD, so the masked sum stays SPD)."""
    def spd(diag, off):
        a = rng.normal(size=(len(diag), len(diag))) * off
        cross = a @ a.T
        if axes:
            cross = cross * (kalman_axes.STATE_PATTERN if len(diag) == 11 else kalman_axes.OBS_PATTERN)
        return np.diag(diag) + cross

    P0 = np.stack([spd(np.r_[rng.uniform(0.05, 0.5, 7), rng.uniform(1, 20, 4)], 0.05) for _ in range(C)])
    Q = np.stack([spd(np.r_[rng.uniform(0.01, 0.2, 7), rng.uniform(0.01, 0.2, 4)], 0.02) for _ in range(C)])
    R = np.stack([spd(rng.uniform(0.05, 0.5, 9), 0.05) for _ in range(C)])
    obs_mask = np.ones(9)
    if masked:
        obs_mask[7:] = 0.0
    host = ref.Params(
        P0=P0,
        Q=Q,
        R=R,
        obs_mask=obs_mask,
        threshold=11.0,
        centre_gate=np.array([1.0, 2.0, 3.0]),
        max_age=int(rng.integers(1, 4)),
        min_hits=int(rng.integers(1, 4)),
        min_score=0.1,
    )
    return host, to_jax_params(host, dtype)


def to_jax_params(p: ref.Params, dtype) -> TrackerParams:
    f = lambda a: jnp.asarray(a, dtype)
    return TrackerParams(
        P0=f(p.P0),
        Q=f(p.Q),
        R=f(p.R),
        obs_mask=f(p.obs_mask),
        threshold=f(p.threshold),
        centre_gate=f(p.centre_gate),
        max_age=jnp.int32(p.max_age),
        min_hits=jnp.int32(p.min_hits),
        min_score=f(p.min_score),
    )


def make_scene(rng: np.random.Generator) -> dict:
    """One padded random scene (NumPy, float64)."""
    n_obj = int(rng.integers(0, 11))
    t_valid = int(rng.integers(T // 2, T + 1))
    start = rng.integers(0, T, n_obj)
    end = np.minimum(T, start + rng.integers(2, T + 1, n_obj))
    pos = rng.uniform(-15, 15, (n_obj, 3)) * [1, 1, 0.1]
    vel = rng.uniform(-1.5, 1.5, (n_obj, 3)) * [1, 1, 0.05]
    if n_obj >= 2:  # a crossing pair: both reach the same point in the middle of the scene
        meet, mid = rng.uniform(-5, 5, 3) * [1, 1, 0], T // 2
        pos[:2] = meet - vel[:2] * mid
        start[:2], end[:2] = 0, T
    yaw = np.where(rng.random(n_obj) < 0.4, math.pi - rng.uniform(0, 0.1, n_obj), rng.uniform(-3, 3, n_obj))
    yaw = yaw * np.where(rng.random(n_obj) < 0.5, 1, -1)
    dyaw = rng.normal(0, 0.05, n_obj)
    size = rng.uniform(0.5, 5, (n_obj, 3))
    label = rng.integers(0, C, n_obj)
    box = np.zeros((T, N, 7))
    dvel = np.zeros((T, N, 2))
    score = rng.uniform(0, 1, (T, N))
    lab = rng.integers(0, C, (T, N))
    valid = np.zeros((T, N), bool)
    for t in range(T):
        rows = []
        kind = rng.random()
        if kind > 0.1:  # else: an empty frame
            for k in range(n_obj):
                if start[k] <= t < end[k] and (kind > 0.2 and rng.random() < 0.85):
                    p = pos[k] + vel[k] * t + rng.normal(0, 0.15, 3)
                    a = yaw[k] + dyaw[k] * t + rng.normal(0, 0.05)
                    if rng.random() < 0.1:
                        a += math.pi  # detector front/back confusion
                    b = np.r_[p, ref.wrap(a), size[k] + rng.normal(0, 0.05, 3)]
                    rows.append((b, vel[k, :2] + rng.normal(0, 0.1, 2), label[k]))
            for _ in range(rng.poisson(1.0)):  # false positives
                b = np.r_[rng.uniform(-20, 20, 2), 0, rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 5, 3)]
                rows.append((b, rng.normal(0, 1, 2), rng.integers(0, C)))
        order = rng.permutation(len(rows))[:N]
        for i, j in enumerate(order):
            box[t, i], dvel[t, i], lab[t, i] = rows[j][0], rows[j][1], rows[j][2]
            valid[t, i] = True
        box[t, ~valid[t]] = rng.uniform(-1, 1, (int((~valid[t]).sum()), 7))  # garbage in padding
    frame_valid = np.arange(T) < t_valid
    return dict(
        box=box, vel=dvel, score=score, label=lab.astype(np.int32), valid=valid, frame_valid=frame_valid
    )


def stack(scenes: list[dict], dtype) -> Detections:
    g = lambda k, dt=dtype: jnp.asarray(np.stack([s[k] for s in scenes]), dt)
    return Detections(
        box=g("box"),
        vel=g("vel"),
        score=g("score"),
        label=g("label", jnp.int32),
        valid=g("valid", bool),
        frame_valid=g("frame_valid", bool),
    )


def scan_with_states(params, dets, config, hooks=tracker.NO_HOOKS, det_feat=None):
    """Per-frame outputs plus the full state table (means [M, 11], covariances [M, 11, 11]) of one scene."""
    template = None if det_feat is None else jax.tree.map(lambda x: x[0], det_feat)
    state = tracker.init_state(params, config, template, hooks)

    def body(state, xs):
        frame, feat = xs
        state, out = tracker.step(params, state, frame, config, hooks, feat)
        # the table stores slots last ([11, M], [11, 11, M]); the oracle lists them first
        cov = jnp.moveaxis(lifecycle.full_cov(state), -1, 0)
        return state, (out, state.mean.T, cov, state.valid, state.track_id)

    return jax.lax.scan(body, state, (dets, det_feat))[1]


def compare(scene, expected, got, tol) -> list[str]:
    """Differences between the oracle's frames and the JAX outputs of one scene (empty = equal)."""
    out, mean, cov, valid, tid = got
    errs = []
    for t, fr in enumerate(expected):
        o = jax.tree.map(lambda x, t=t: np.asarray(x[t]), out)
        if not scene["frame_valid"][t]:  # padding: nothing reported, nothing born
            if o.reported.any() or int(o.overflow) or (o.det_index != -1).any():
                errs.append(f"t={t}: padded frame produced output")
            continue
        live = {int(tid[t, s]): s for s in range(M) if valid[t, s]}
        if set(live) != set(fr.tracks):
            errs.append(f"t={t}: live ids {sorted(live)} != oracle {sorted(fr.tracks)}")
            continue
        rep = {int(o.track_id[s]) for s in range(M) if o.reported[s]}
        rep_ref = {i for i, tr in fr.tracks.items() if tr["reported"]}
        if rep != rep_ref:
            errs.append(f"t={t}: reported {sorted(rep)} != oracle {sorted(rep_ref)}")
        if int(o.overflow) != fr.overflow:
            errs.append(f"t={t}: overflow {int(o.overflow)} != oracle {fr.overflow}")
        for i, tr in fr.tracks.items():
            s = live[i]
            if s != tr["slot"] or int(o.det_index[s]) != tr["det"] or int(o.label[s]) != tr["label"]:
                errs.append(f"t={t} id={i}: slot/det/label differ")
            x = np.asarray(mean[t, s])
            dx = x - tr["x"]
            dx[3] = ref.wrap(dx[3])
            if not np.allclose(dx, 0, atol=tol) or not np.allclose(cov[t, s], tr["P"], atol=tol, rtol=tol):
                errs.append(f"t={t} id={i}: state differs by {np.abs(dx).max():.2e}")
            if not np.allclose(o.box[s], x[:7]) or not math.isclose(
                float(o.score[s]), tr["score"], rel_tol=1e-6
            ):
                errs.append(f"t={t} id={i}: output box/score differ")
    return errs


BATCH = 100  # every jitted oracle run is padded to this many scenes: one compiled shape per config/dtype


@functools.partial(jax.jit, static_argnums=(2, 3))
def scan_batch(params, dets, config, hooks=tracker.NO_HOOKS, det_feat=None):
    """Jitted vmap of :func:`scan_with_states`; params traced (not baked in) so compiles are shared."""
    return jax.vmap(lambda d, f: scan_with_states(params, d, config, hooks, f))(dets, det_feat)


def run_scenes(params, scenes, config, dtype, hooks=tracker.NO_HOOKS):
    """Outputs and states of the scenes, run as one [BATCH]-scene batch (extra rows repeat scene 0;
    with hooks, a compile of its own anyway, unpadded). With a birth hook the scenes' ``birth_prob``
    [T, N] is the detection feature it reads."""
    pad = [scenes[0]] * (-len(scenes) % BATCH) if scenes and hooks == tracker.NO_HOOKS else []
    feat = None
    if hooks.birth_prob is not None:
        feat = {"p": jnp.asarray(np.stack([sc["birth_prob"] for sc in scenes + pad]), dtype)}
    got = scan_batch(params, stack(scenes + pad, dtype), config, hooks, feat)
    return jax.tree.map(lambda x: np.asarray(x)[: len(scenes)], got)


def run_case(seed: int, n_scenes: int, masked: bool, distance="mahalanobis", matcher="greedy", jit=True,
             covariance="full"):
    rng = np.random.default_rng(seed)
    host, params = make_params(rng, masked, axes=covariance == "axes")
    if distance == "dist3d":  # metres: a gate the random scenes' pairs fall on both sides of
        host = dataclasses.replace(host, threshold=2.5)
        params = params.replace(threshold=jnp.asarray(2.5, params.threshold.dtype))
    scenes = [make_scene(rng) for _ in range(n_scenes)]
    config = TrackerConfig(capacity=M, num_classes=C, distance=distance, matcher=matcher,
                           covariance=covariance)
    if jit:
        got = run_scenes(params, scenes, config, jnp.float64)
    else:
        fn = jax.vmap(lambda d: scan_with_states(params, d, config))
        got = jax.tree.map(np.asarray, fn(stack(scenes, jnp.float64)))
    bad = {}
    for k, scene in enumerate(scenes):
        expected = ref.track_scene(host, scene, M, distance, matcher)
        errs = compare(scene, expected, jax.tree.map(lambda x, k=k: x[k], got), 1e-6)
        if errs:
            bad[k] = errs[:3]
    overflow = int(np.asarray(got[0].overflow).sum())
    return bad, overflow, scenes, params, config, got


@pytest.mark.parametrize("masked", [False, True])
def test_oracle_agreement_200_scenes(masked):
    with jax.enable_x64(True):
        bad, overflow, scenes, params, config, got = run_case(100 + masked, 100, masked)
        assert not bad, bad
        assert overflow > 0, "the randomised scenes should exercise the capacity overflow"
        # the public batched API gives the same outputs as the explicit scan, chunked (16 scenes per
        # vectorised chunk, 100 = 6 x 16 + 4) or vmapped whole
        for chunk in (tracker.DEFAULT_SCENE_CHUNK, None):
            out = tracker.track_batch(params, stack(scenes, jnp.float64), config, scene_chunk=chunk)
            for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(got[0]), strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("masked", [False, True])
def test_oracle_agreement_axis_block_covariances(masked):
    """The axis-block covariance form (kalman_axes) against the full-matrix float64 oracle: same ids,
    reports, matches and states (covariances compared as full matrices), P0 / Q / R with random
    position-rate cross terms; the full form on the same params is checked by the same oracle."""
    with jax.enable_x64(True):
        bad, overflow, scenes, params, config, got = run_case(300 + masked, 100, masked, covariance="axes")
        assert kalman_axes.axis_structured(params.P0, params.Q, params.R)
        assert not bad, bad
        assert overflow > 0
        full = dataclasses.replace(config, covariance="full")
        out = tracker.track_batch(params, stack(scenes, jnp.float64), full)
        np.testing.assert_array_equal(np.asarray(out.track_id), np.asarray(got[0].track_id))
        np.testing.assert_array_equal(np.asarray(out.det_index), np.asarray(got[0].det_index))


def test_axis_block_form_refuses_other_covariances():
    """covariance='axes' with P0 / Q / R that have entries off the axis blocks: a clear error."""
    rng = np.random.default_rng(4)
    _, params = make_params(rng, False, np.float32)  # full random SPD
    config = TrackerConfig(capacity=M, num_classes=C, covariance="axes")
    with pytest.raises(InputError, match="off the per-axis blocks"):
        tracker.track_batch(params, stack([make_scene(rng)], jnp.float32), config)
    with pytest.raises(ValueError, match="covariance must be one of"):
        TrackerConfig(covariance="diagonal")


def test_oracle_agreement_without_jit():
    with jax.enable_x64(True):
        bad, *_ = run_case(7, 6, masked=False, jit=False)
    assert not bad, bad


@pytest.mark.parametrize("distance,matcher", [("centre", "greedy"), ("mahalanobis", "hungarian"),
                                             ("dist3d", "hungarian")])
def test_oracle_agreement_other_distance_and_matcher(distance, matcher):
    with jax.enable_x64(True):
        bad, *_ = run_case(11, 30, masked=False, distance=distance, matcher=matcher)
    assert not bad, bad


@dataclasses.dataclass(frozen=True)
class GivenBirthProb:
    """Birth hook returning the probability given per detection (the det feature ``p``)."""

    def __call__(self, det_feat, ctx):
        return det_feat["p"]


@pytest.mark.parametrize("ti_mode", ["gate", "paper"])
def test_oracle_agreement_birth_decision(ti_mode):
    # Births decided by a probability per detection (exactly 0.5 on some: refused), min_hits 2-3 so
    # that reporting at once ("paper") and after min_hits ("gate") differ.
    hooks = tracker.Hooks(birth_prob=GivenBirthProb(), birth_confirms=ti_mode == "paper")
    with jax.enable_x64(True):
        rng = np.random.default_rng(23)
        host, params = make_params(rng, masked=False)
        host = dataclasses.replace(host, min_hits=int(rng.integers(2, 4)))
        params = params.replace(min_hits=jnp.int32(host.min_hits))
        scenes = [make_scene(rng) for _ in range(40)]
        for sc in scenes:
            p = rng.uniform(0, 1, (T, N))
            p[rng.random((T, N)) < 0.1] = 0.5
            sc["birth_prob"] = p
        config = TrackerConfig(capacity=M, num_classes=C)
        got = run_scenes(params, scenes, config, jnp.float64, hooks)
        bad, early = {}, 0
        for k, scene in enumerate(scenes):
            expected = ref.track_scene(host, scene, M, birth_mode=ti_mode)
            errs = compare(scene, expected, jax.tree.map(lambda x, k=k: x[k], got), 1e-6)
            if errs:
                bad[k] = errs[:3]
            for t in range(host.min_hits, len(expected)):  # ids are never reused: new id = born at t
                born = set(expected[t].tracks) - set(expected[t - 1].tracks)
                early += sum(expected[t].tracks[i]["reported"] for i in born)
    assert not bad, bad
    # newborn tracks reported at birth after the first min_hits frames: only when the decision confirms
    assert (early > 0) == (ti_mode == "paper"), early


def test_float32_agreement_rate():
    """float32 vs the float64 oracle: discrete decisions may flip near a gate, but almost never."""
    rng = np.random.default_rng(5)
    host, params = make_params(rng, False, np.float32)
    scenes = [make_scene(rng) for _ in range(40)]
    config = TrackerConfig(capacity=M, num_classes=C)
    got = run_scenes(params, scenes, config, jnp.float32)
    bad = 0
    for k, scene in enumerate(scenes):
        exp = ref.track_scene(host, scene, M)
        bad += bool(compare(scene, exp, jax.tree.map(lambda x, k=k: x[k], got), 2e-3))
    assert bad <= 1, f"{bad} of 40 float32 scenes differ from the float64 oracle"


def test_padded_frames_leave_state_unchanged():
    rng = np.random.default_rng(3)
    _, params = make_params(rng, False, np.float32)
    scene = make_scene(rng)
    scene["frame_valid"][:] = True
    scene["frame_valid"][5] = False
    config = TrackerConfig(capacity=M, num_classes=C)
    one = jax.tree.map(lambda x: x[0], stack([scene], jnp.float32))
    out, mean, cov, valid, tid = jax.jit(lambda d: scan_with_states(params, d, config))(one)
    np.testing.assert_array_equal(np.asarray(mean[5]), np.asarray(mean[4]))
    np.testing.assert_array_equal(np.asarray(tid[5]), np.asarray(tid[4]))
    assert not np.asarray(out.reported[5]).any() and int(out.overflow[5]) == 0


def test_ids_unique_and_never_reused():
    with jax.enable_x64(True):
        _, _, _, _, _, got = run_case(21, 20, masked=True)
    valid, tid = np.asarray(got[3]), np.asarray(got[4])
    for s in range(tid.shape[0]):
        seen_dead = set()
        prev = set()
        for t in range(tid.shape[1]):
            ids = tid[s, t][valid[s, t]]
            assert len(set(ids)) == len(ids)
            assert not (set(ids) & seen_dead)
            seen_dead |= prev - set(ids)
            prev = set(ids)
        assert (tid[s][~valid[s]] == NO_ID).all()


def test_validate_detections_names_field():
    scene = make_scene(np.random.default_rng(0))
    dets = stack([scene], jnp.float32)
    rng = np.random.default_rng(0)
    _, params = make_params(rng, False, np.float32)
    config = TrackerConfig(capacity=M, num_classes=C)
    box = np.array(dets.box)
    label = np.array(dets.label)
    t, n = np.argwhere(np.asarray(dets.valid[0]))[0]
    box[0, t, n, 0] = np.nan
    with pytest.raises(InputError, match="'box'"):
        tracker.track_batch(params, dets.replace(box=jnp.asarray(box)), config)
    label[0, t, n] = C
    with pytest.raises(InputError, match="'label'"):
        tracker.track_batch(params, dets.replace(label=jnp.asarray(label)), config)


def _scattered_scene(counts: list[int], n: int) -> dict:
    """Detections that never match (each 1 km from every other, in every frame): every one starts a
    track, which lives exactly max_age frames. counts[t] detections in frame t; no padded frame."""
    t_len = len(counts)
    box = np.zeros((t_len, n, 7))
    box[..., 4:] = 1.0
    valid = np.zeros((t_len, n), bool)
    for t, c in enumerate(counts):
        box[t, :c, 0] = 1000.0 * (t * n + np.arange(c))
        valid[t, :c] = True
    return dict(box=box, vel=np.zeros((t_len, n, 2)), score=np.ones((t_len, n)),
                label=np.zeros((t_len, n), np.int32), valid=valid, frame_valid=np.ones(t_len, bool))


def test_live_track_bound_hand_computed_and_attained():
    """Window sums of max_age frames, by hand: counts 3 5 2 4 0 6 give 8 (max_age 2), 11 (max_age 3).
    A table of exactly that size holds the scattered scene (which fills it: the bound is attained); one
    slot fewer drops a birth (the oracle, unbounded rules otherwise)."""
    from mmot_jax import lifecycle

    counts = [3, 5, 2, 4, 0, 6]
    scene = _scattered_scene(counts, 6)
    assert lifecycle.live_track_bound(scene["valid"], scene["frame_valid"], 2) == 8
    assert lifecycle.live_track_bound(scene["valid"], scene["frame_valid"], 3) == 11
    # a padded frame does not age the table: the window skips it
    padded = np.insert(scene["valid"], 2, False, axis=0)
    fv = np.insert(scene["frame_valid"], 2, False)
    assert lifecycle.live_track_bound(padded, fv, 2) == 8
    assert lifecycle.sized_capacity(scene["valid"], scene["frame_valid"], 2) == lifecycle.CAPACITY_MULTIPLE

    host, params = make_params(np.random.default_rng(5), masked=True, dtype=jnp.float32)
    host = dataclasses.replace(host, max_age=2, min_score=0.0)
    params = to_jax_params(host, jnp.float32)
    config = TrackerConfig(capacity=8, num_classes=C)
    dets1 = jax.tree.map(lambda x: x[0], stack([scene], jnp.float32))
    out = jax.jit(tracker.track_scene, static_argnums=2)(params, dets1, config)
    live = (np.asarray(out.track_id) != NO_ID).sum(axis=1)
    assert int(np.asarray(out.overflow).sum()) == 0 and live.max() == 8
    assert sum(fr.overflow for fr in ref.track_scene(host, scene, 7)) > 0
    assert sum(fr.overflow for fr in ref.track_scene(host, scene, 8)) == 0


@pytest.mark.parametrize("max_age", [1, 2, 3])
def test_live_track_bound_holds_on_random_scenes(max_age):
    """The oracle's live tracks never exceed the bound, so a table of that size never overflows."""
    from mmot_jax import lifecycle

    rng = np.random.default_rng(100 + max_age)
    host, _ = make_params(rng, masked=False, dtype=jnp.float32)
    host = dataclasses.replace(host, max_age=max_age, min_hits=1)
    for _ in range(12):
        scene = make_scene(rng)
        active = scene["valid"] & (scene["score"] >= host.min_score)
        bound = lifecycle.live_track_bound(active, scene["frame_valid"], max_age)
        frames = ref.track_scene(host, scene, max(bound, 1))
        assert max(len(fr.tracks) for fr in frames) <= bound
        assert sum(fr.overflow for fr in frames) == 0


@pytest.mark.parametrize("num,chunk", [(7, 3), (6, 3), (4, None), (4, 9), (5, 1), (150, 16)])
def test_map_chunks_groups_consecutive_items(num, chunk):
    # fn depends on its whole group (the group's sum), so the grouping itself is checked: balanced
    # consecutive groups of at most `chunk` items (ceil(num / chunk) of them), the last one filled up
    # with copies of the last item, against a NumPy loop over the groups.
    x = np.arange(num * 2, dtype=np.float32).reshape(num, 2) ** 1.5
    out = jax.jit(lambda v: tracker.map_chunks(lambda g: g * 2.0 + g.sum(0), v, chunk))(x)
    groups = 1 if chunk is None else -(-num // chunk)
    size = -(-num // groups)
    padded = np.concatenate([x, np.repeat(x[-1:], groups * size - num, axis=0)])
    want = np.concatenate([g * 2.0 + g.sum(0) for g in np.split(padded, groups)])[:num]
    np.testing.assert_allclose(np.asarray(out), want, rtol=1e-6)
