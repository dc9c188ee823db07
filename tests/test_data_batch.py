"""Padding / splitting of variable-length per-frame arrays (hand-built cases)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mmot_jax.data.batch import (
    CAPACITY_MULTIPLE,
    FrameDets,
    FrameGT,
    empty_frame_dets,
    pad_gt,
    pad_scenes,
    pad_scenes_counted,
    round_capacity,
    split_scenes,
    stack_scenes,
)
from mmot_jax.errors import InputError
from mmot_jax.types import NO_ID


def frame(scores, label=0):
    n = len(scores)
    box = np.arange(n * 7, dtype=np.float32).reshape(n, 7)
    vel = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    score = np.asarray(scores, np.float32)
    return FrameDets(box=box, vel=vel, score=score, label=np.full(n, label, np.int32))


@pytest.mark.parametrize("count,expected", [(0, 8), (1, 8), (8, 8), (9, 16), (17, 24)])
def test_round_capacity(count, expected):
    assert CAPACITY_MULTIPLE == 8
    assert round_capacity(count) == expected


def test_pad_scenes_shapes_masks_and_values():
    scenes = [[frame([0.1, 0.2, 0.3]), empty_frame_dets()], [frame([0.5] * 9)]]
    dets = pad_scenes(scenes)
    assert dets.box.shape == (2, 2, 16, 7) and dets.vel.shape == (2, 2, 16, 2)
    assert dets.score.dtype == np.float32 and dets.label.dtype == np.int32
    np.testing.assert_array_equal(dets.frame_valid, [[True, True], [True, False]])
    np.testing.assert_array_equal(dets.valid.sum(-1), [[3, 0], [9, 0]])
    np.testing.assert_array_equal(dets.box[0, 0, :3], scenes[0][0].box)
    np.testing.assert_allclose(dets.score[0, 0, :3], [0.1, 0.2, 0.3], rtol=1e-6)
    assert not dets.box[0, 0, 3:].any() and not dets.valid[0, 0, 3:].any()


def test_empty_batch_and_all_empty_frames():
    dets = pad_scenes([[empty_frame_dets()]])
    assert dets.box.shape == (1, 1, 8, 7) and not dets.valid.any() and dets.frame_valid.all()
    dets = pad_scenes([])
    assert dets.box.shape == (0, 0, 8, 7)


def test_given_capacity_raise_names_scene_and_frame():
    with pytest.raises(InputError, match="scene 1 frame 0 has 5 rows but the capacity is 4"):
        pad_scenes([[frame([1.0])], [frame([1.0] * 5)]], capacity=4)


def test_given_capacity_drop_keeps_best_in_order_and_counts():
    scores = [0.3, 0.9, 0.1, 0.8, 0.5]
    dets, dropped = pad_scenes_counted([[frame(scores), frame([0.2])]], capacity=3, overflow="drop")
    np.testing.assert_array_equal(dropped, [[2, 0]])
    # best three are 0.9, 0.8, 0.5 at rows 1, 3, 4: kept in file order
    np.testing.assert_allclose(dets.score[0, 0], [0.9, 0.8, 0.5])
    np.testing.assert_array_equal(dets.box[0, 0], frame(scores).box[[1, 3, 4]])
    assert dets.box.shape == (1, 2, 3, 7)


def test_bad_shapes_are_input_errors():
    bad = FrameDets(box=np.zeros((2, 6)), vel=np.zeros((2, 2)), score=np.zeros(2), label=np.zeros(2))
    with pytest.raises(InputError, match="scene 0 frame 0: field 'box'"):
        pad_scenes([[bad]])
    bad = FrameDets(box=np.zeros((2, 7)), vel=np.zeros((2, 2)), score=np.zeros(3), label=np.zeros(2))
    with pytest.raises(InputError, match="'score' has 3 rows"):
        pad_scenes([[bad]])


def test_num_frames_pads_time_axis():
    dets = pad_scenes([[frame([1.0])]], num_frames=4)
    np.testing.assert_array_equal(dets.frame_valid, [[True, False, False, False]])
    with pytest.raises(ValueError):
        pad_scenes([[frame([1.0])] * 3], num_frames=2)


def test_split_scenes_round_trip_and_stack():
    scenes = [[frame([0.1, 0.2]), frame([0.3])], [frame([0.4] * 3)]]
    dets = pad_scenes(scenes)
    parts = split_scenes(dets, num_frames=dets.frame_valid.sum(-1).tolist())
    assert [p.box.shape for p in parts] == [(2, 8, 7), (1, 8, 7)]
    np.testing.assert_allclose(parts[1].score[0, :3], [0.4] * 3, rtol=1e-6)
    again = stack_scenes(parts)
    for name in ("box", "vel", "score", "label", "valid", "frame_valid"):
        np.testing.assert_array_equal(getattr(again, name), getattr(dets, name))


def test_pad_gt_common_slots_and_no_id_padding():
    ids, labels = np.array([4, 7, 9]), np.array([0, 1, 2])
    gt_frame = FrameGT(box=np.ones((3, 7)), vel=np.zeros((3, 2)), track_id=ids, label=labels)
    no_rows = np.zeros(0, int)
    empty = FrameGT(box=np.zeros((0, 7)), vel=np.zeros((0, 2)), track_id=no_rows, label=no_rows)
    gts = pad_gt([[gt_frame, empty], [empty]])
    assert gts[0].box.shape == (2, 8, 7) and gts[1].box.shape == (1, 8, 7)
    np.testing.assert_array_equal(gts[0].track_id[0, :4], [4, 7, 9, NO_ID])
    np.testing.assert_array_equal(gts[0].valid.sum(-1), [3, 0])
    with pytest.raises(InputError, match="ground truth"):
        pad_gt([[gt_frame]], capacity=2)


@settings(max_examples=40, deadline=None)
@given(
    counts=st.lists(st.lists(st.integers(0, 12), min_size=0, max_size=4), min_size=1, max_size=3),
    capacity=st.integers(1, 10),
    seed=st.integers(0, 1000),
)
def test_drop_matches_a_sort_reference(counts, capacity, seed):
    """Against a plain reference: each frame keeps the `capacity` largest scores, drops n - capacity."""
    rng = np.random.default_rng(seed)
    scenes = [[frame(rng.permutation(n) / 10.0) for n in scene] for scene in counts]
    dets, dropped = pad_scenes_counted(scenes, capacity=capacity, overflow="drop")
    assert dets.box.shape[:3] == (len(counts), max(len(s) for s in counts), capacity)
    for s, scene in enumerate(scenes):
        for t, f in enumerate(scene):
            n = len(f)
            assert dropped[s, t] == max(0, n - capacity)
            want = sorted(f.score.tolist(), reverse=True)[:capacity]
            got = dets.score[s, t][dets.valid[s, t]].tolist()
            assert sorted(got, reverse=True) == want
            # kept rows carry their own box and keep file order
            rows = [int(np.flatnonzero(f.score == v)[0]) for v in got]
            assert rows == sorted(rows)
            np.testing.assert_array_equal(dets.box[s, t, : len(rows)], f.box[rows])
