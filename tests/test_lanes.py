"""Scenes packed into lanes (mmot_jax.lanes) track exactly as each scene alone: against the NumPy
oracle scene by scene, and against the padded batch through the runner (run.pack_lanes)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import lanes, runner
from mmot_jax.settings import RunSettings
from mmot_jax.types import TrackerConfig
from tests.reference import numpy_tracker as ref
from tests.test_tracker import C, M, T, make_params, make_scene, stack


def test_plan_is_first_fit_decreasing_and_keeps_every_frame():
    length = np.array([447, 270, 390, 294, 78, 340, 106, 376, 209, 339, 1059])  # KITTI val
    p = lanes.plan(np.arange(1059) < length[:, None])
    assert p.lane_frames == 1059 and p.num_lanes == 4 and p.saves_frames
    for k in range(p.num_lanes):  # scenes of a lane do not overlap and fit in it
        spans = sorted((p.offset[s], p.offset[s] + p.length[s]) for s in np.flatnonzero(p.lane == k))
        assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False)) and spans[-1][1] <= 1059
    assert lanes.plan(np.array([[True, False, True]])) is None  # not a prefix: not packable
    assert not lanes.plan(np.ones((3, 5), bool)).saves_frames  # equal lengths: nothing to save


def _reported(out, t_valid):
    """{frame: {track id: box}} of the reported tracks of one scene's outputs."""
    return {t: {int(out.track_id[t, s]): np.asarray(out.box[t, s]) for s in range(M) if out.reported[t, s]}
            for t in range(t_valid)}


@pytest.mark.parametrize("seed", [0])
def test_lanes_equal_the_oracle_and_the_padded_batch(seed):
    rng = np.random.default_rng(seed)
    with jax.enable_x64(True):
        host, params = make_params(rng, masked=False)
    scenes = [make_scene(rng) for _ in range(9)]
    for k, sc in enumerate(scenes):  # unequal lengths, so that packing saves frames
        sc["frame_valid"] = np.arange(T) < [3, T, 5, 7, 2, T // 2, 4, 6, 3][k]
    config = TrackerConfig(capacity=M, num_classes=C)
    with jax.enable_x64(True):
        dets = stack(scenes, jnp.float64)
        inputs = runner.baseline_inputs(config)
        packed, info = runner.track(params, dets, config, inputs, RunSettings(pack_lanes=True))
        padded, _ = runner.track(params, dets, config, inputs, RunSettings(pack_lanes=False))
    assert 1 < info["lanes"] < len(scenes)
    for k, sc in enumerate(scenes):
        t_valid = int(sc["frame_valid"].sum())
        one = jax.tree.map(lambda x, k=k: np.asarray(x)[k], packed)
        pad = jax.tree.map(lambda x, k=k: np.asarray(x)[k], padded)
        for name in ("track_id", "reported", "det_index", "label", "overflow"):  # the discrete outputs
            np.testing.assert_array_equal(getattr(one, name)[:t_valid], getattr(pad, name)[:t_valid])
        np.testing.assert_allclose(one.box[:t_valid], pad.box[:t_valid], rtol=0, atol=1e-9)
        assert not one.reported[t_valid:].any() and not one.overflow[t_valid:].any()
        expected = ref.track_scene(host, sc, M, "mahalanobis", "greedy")
        got = _reported(one, t_valid)
        for t in range(t_valid):
            want = {i: tr["x"][:7] for i, tr in expected[t].tracks.items() if tr["reported"]}
            assert set(got[t]) == set(want), (k, t)
            for i, x in want.items():
                d = got[t][i] - x
                d[3] = ref.wrap(d[3])
                np.testing.assert_allclose(d, 0, atol=1e-6)
