"""Property-based tests (hypothesis) of the core tracker: invariants under random detection streams.

Streams mix moving objects (detected or missed per frame, sometimes with the heading flipped by pi),
exact duplicate detections, clutter, empty frames, padded frames, objects at and beyond the range edge,
headings at and near +-pi, and tiny (1 mm) and huge (30 m) boxes. After every frame the test checks,
against quantities recomputed here in NumPy float64 from the pre-frame track table (never from the
tracker's own intermediate results):

- matching is one-to-one: a detection updates or creates at most one track;
- every matched pair respects the gate (recomputed Mahalanobis / centre distance < gate, same class,
  detection active) and the assignment is maximal: no unmatched active detection and unmatched track
  of the same class are left with a recomputed distance clearly below the gate;
- track ids are unique among live tracks and never reused after a track dies; a track survives iff it
  was matched or has fewer than ``max_age`` consecutive misses (miss counter kept here);
- every output box, velocity and score is finite; every live covariance is symmetric positive definite
  (float64 eigenvalues of the float32 matrix);
- capacity overflow is exact: births that did not fit = max(0, wanted - free slots), with "wanted" the
  active unmatched detections and "free" the capacity minus the surviving old ids; the births that did
  fit are the lowest-index wanted detections.

Hypothesis runs derandomised with no example database (CI-stable); sizes are fixed so each tracker
config compiles once. ``MMOT_PROPERTY_EXAMPLES`` raises the example count for a longer local profile.
"""

from __future__ import annotations

import functools
import math
import os

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from scipy.optimize import linear_sum_assignment

from mmot_jax import matching, tracker
from mmot_jax.types import NO_DET, NO_ID, Detections, TrackerConfig, TrackerParams

T, N, M, C = 8, 6, 5, 2  # frames, detection slots, track capacity (small: overflow is common), classes
EXAMPLES = int(os.environ.get("MMOT_PROPERTY_EXAMPLES", "20"))
PROFILE = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
# float32 tracker vs float64 recomputation: a pair within this relative margin of the gate may go
# either way; outside it the decision must agree.
GATE_RTOL = 1e-3
GATE_ATOL = 1e-3
PI = math.pi
EDGE = [50.0, -50.0, 49.999, -54.9, 54.9, 200.0, -200.0]  # nuScenes class range 50 m, and beyond
YAW_EDGE = [PI, -PI, PI - 1e-6, -PI + 1e-6, np.nextafter(np.float32(PI), 0).item(), 0.0, 0.5 * PI]
SIZES = {"tiny": (1e-3, 1e-3, 1e-3), "normal": (4.5, 1.9, 1.6), "huge": (30.0, 10.0, 5.0)}


# ---------------------------------------------------------------------------------------------
# Independent NumPy definitions (float64)


def wrap(a):
    return (np.asarray(a, np.float64) + PI) % (2 * PI) - PI


def transition() -> np.ndarray:
    a = np.eye(11)
    a[0, 7] = a[1, 8] = a[2, 9] = a[3, 10] = 1.0
    return a


def predicted_innovation(mean, cov, q, r, mask):
    """o_hat [9] and S [9, 9] of one track after a constant-velocity predict (paper §III-A)."""
    a = transition()
    m = a @ mean
    m[3] = wrap(m[3])
    p = a @ cov @ a.T + q
    s = p[:9, :9] + r
    s = s * np.outer(mask, mask) + np.diag(1.0 - mask)
    return m[:9], s


def mahalanobis(obs, o_hat, s, mask) -> float:
    y = obs - o_hat
    d = wrap(obs[3] - o_hat[3])
    y[3] = wrap(d + PI) if abs(d) > 0.5 * PI else d  # heading residual reduced modulo pi
    y = y * mask
    return float(np.sqrt(y @ np.linalg.solve(s, y)))


def centre_distance(obs, prev_xy, mask) -> float:
    back = obs[:2] - obs[7:9] * mask[7:9]
    return float(np.linalg.norm(back - prev_xy))


# ---------------------------------------------------------------------------------------------
# Random streams


@st.composite
def scenes(draw):
    """(detections dict of [T, N, ...] arrays, frame_valid [T], knobs dict)."""
    n_obj = draw(st.integers(0, 5))
    objects = []
    for _ in range(n_obj):
        coord = st.one_of(st.floats(-20, 20), st.sampled_from(EDGE))
        objects.append(
            dict(
                xy=np.array([draw(coord), draw(coord)]),
                yaw=draw(st.one_of(st.sampled_from(YAW_EDGE), st.floats(-PI, PI))),
                size=SIZES[draw(st.sampled_from(sorted(SIZES)))],
                vel=np.array([draw(st.floats(-1.5, 1.5)), draw(st.floats(-1.5, 1.5))]),
                label=draw(st.integers(0, C - 1)),
            )
        )
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    t_valid = draw(st.integers(1, T))
    box = np.zeros((T, N, 7))
    vel = np.zeros((T, N, 2))
    score = np.zeros((T, N))
    label = np.zeros((T, N), np.int32)
    valid = np.zeros((T, N), bool)
    for t in range(t_valid):
        rows = []
        for obj in objects:
            if not draw(st.booleans()):  # missed this frame
                continue
            xy = obj["xy"] + obj["vel"] * t + rng.normal(0, 0.1, 2)
            yaw = obj["yaw"] + (PI if draw(st.integers(0, 5)) == 0 else 0.0)  # front/back confusion
            row = (np.r_[xy, 0.5, yaw, obj["size"]], obj["vel"], rng.uniform(0, 1), obj["label"])
            rows.append(row)
            if draw(st.integers(0, 4)) == 0:  # exact duplicate detection
                rows.append(row)
        for _ in range(draw(st.integers(0, 2))):  # clutter
            size = SIZES[draw(st.sampled_from(sorted(SIZES)))]
            xy = rng.uniform(-60, 60, 2)
            rows.append((np.r_[xy, 0.0, rng.uniform(-PI, PI), size], rng.normal(0, 1, 2), rng.uniform(0, 1),
                         int(rng.integers(0, C))))
        if draw(st.integers(0, 6)) == 0:
            rows = []  # an empty frame
        for n, (b, v, s, lab) in enumerate(rows[:N]):
            box[t, n], vel[t, n], score[t, n], label[t, n], valid[t, n] = b, v, s, lab, True
    knobs = dict(
        masked=draw(st.booleans()),
        max_age=draw(st.integers(1, 3)),
        min_hits=draw(st.integers(1, 3)),
        min_score=draw(st.sampled_from([0.0, 0.3])),
        threshold=draw(st.sampled_from([11.0, 3.0, 60.0])),
        cov_seed=draw(st.integers(0, 2**16)),
    )
    frame_valid = np.arange(T) < t_valid
    return dict(box=box, vel=vel, score=score, label=label, valid=valid), frame_valid, knobs


def host_params(knobs) -> dict:
    """Random SPD per-class covariances (correlated entries) and the knobs, float64 host arrays."""
    rng = np.random.default_rng(knobs["cov_seed"])

    def spd(diag):
        a = rng.normal(size=(len(diag), len(diag))) * 0.05
        return np.diag(diag) + a @ a.T

    mask = np.ones(9)
    if knobs["masked"]:
        mask[7:] = 0.0
    return dict(
        P0=np.stack([spd(np.r_[rng.uniform(0.05, 1, 7), rng.uniform(1, 20, 4)]) for _ in range(C)]),
        Q=np.stack([spd(rng.uniform(0.01, 0.3, 11)) for _ in range(C)]),
        R=np.stack([spd(rng.uniform(0.02, 0.5, 9)) for _ in range(C)]),
        obs_mask=mask,
        threshold=knobs["threshold"],
        centre_gate=np.array([1.5, 3.0]),
        max_age=knobs["max_age"],
        min_hits=knobs["min_hits"],
        min_score=knobs["min_score"],
    )


def jax_params(p: dict) -> TrackerParams:
    f = lambda a: jnp.asarray(a, jnp.float32)
    return TrackerParams(
        P0=f(p["P0"]), Q=f(p["Q"]), R=f(p["R"]), obs_mask=f(p["obs_mask"]), threshold=f(p["threshold"]),
        centre_gate=f(p["centre_gate"]), max_age=jnp.int32(p["max_age"]), min_hits=jnp.int32(p["min_hits"]),
        min_score=f(p["min_score"]),
    )


@functools.cache
def jitted_step():
    return jax.jit(tracker.step, static_argnames=("config", "hooks"))


# ---------------------------------------------------------------------------------------------
# The invariant checker


def slot_major(state):
    """Host copy of a track table with slots first (mean [M, 11], cov [M, 11, 11]) for the checks."""
    state = jax.device_get(state)
    return state.replace(mean=np.asarray(state.mean).T, cov=np.moveaxis(np.asarray(state.cov), -1, 0))


def check_stream(dets: dict, frame_valid: np.ndarray, hp: dict, config: TrackerConfig) -> dict:
    """Run the tracker frame by frame and check every invariant; returns counters for coverage."""
    params = jax_params(hp)
    step = jitted_step()
    state = tracker.init_state(params, config)
    mask = hp["obs_mask"]
    dead: set[int] = set()
    seen: set[int] = set()
    misses: dict[int, int] = {}
    stats = dict(matched=0, born=0, overflow=0, deaths=0)
    for t in range(T):
        frame = Detections(
            box=jnp.asarray(dets["box"][t], jnp.float32), vel=jnp.asarray(dets["vel"][t], jnp.float32),
            score=jnp.asarray(dets["score"][t], jnp.float32), label=jnp.asarray(dets["label"][t]),
            valid=jnp.asarray(dets["valid"][t]), frame_valid=jnp.asarray(frame_valid[t]),
        )
        prev = slot_major(state)
        state, out = step(params, state, frame, config=config)
        out, now = jax.device_get(out), slot_major(state)
        where = f"frame {t}"

        # finite outputs, SPD covariances
        for name in ("box", "vel", "score"):
            assert np.isfinite(getattr(out, name)).all(), f"{where}: non-finite output {name}"
        assert np.isfinite(now.mean).all() and np.isfinite(now.cov).all(), f"{where}: non-finite state"
        for slot in np.flatnonzero(now.valid):
            p = now.cov[slot].astype(np.float64)
            assert np.array_equal(p, p.T), f"{where}: covariance of slot {slot} not symmetric"
            assert np.linalg.eigvalsh(p).min() > 0, f"{where}: covariance of slot {slot} not PD"

        if not frame_valid[t]:  # padding frame: nothing changes, nothing reported
            for a, b in zip(jax.tree.leaves(prev), jax.tree.leaves(now), strict=True):
                np.testing.assert_array_equal(a, b)
            assert not out.reported.any() and (out.det_index == NO_DET).all() and out.overflow == 0
            continue

        obs = np.concatenate([dets["box"][t], dets["vel"][t]], -1)
        active = dets["valid"][t] & (dets["score"][t].astype(np.float32) >= np.float32(hp["min_score"]))
        prev_ids = {int(prev.track_id[s]): s for s in np.flatnonzero(prev.valid)}
        live = out.track_id[out.track_id != NO_ID]
        assert len(set(live.tolist())) == len(live), f"{where}: duplicate live ids {live}"
        assert ((out.track_id != NO_ID) == now.valid).all()

        # cost of every (detection, old track) pair, recomputed from the pre-frame table
        cost = np.full((N, M), np.inf)
        gate = np.zeros(M)
        for s in prev_ids.values():
            lab = int(prev.label[s])
            mean, cov = prev.mean[s].astype(np.float64), prev.cov[s].astype(np.float64)
            o_hat, s_mat = predicted_innovation(mean, cov, hp["Q"][lab], hp["R"][lab], mask)
            gate[s] = hp["centre_gate"][lab] if config.distance == "centre" else hp["threshold"]
            for n in np.flatnonzero(active & (dets["label"][t] == lab)):
                if config.distance == "centre":
                    cost[n, s] = centre_distance(obs[n], mean[:2], mask)
                else:
                    cost[n, s] = mahalanobis(obs[n], o_hat, s_mat, mask)

        matched_det, matched_trk, born = [], [], []
        for s in range(M):
            tid = int(out.track_id[s])
            if tid == NO_ID:
                continue
            if tid in prev_ids:
                assert prev_ids[tid] == s, f"{where}: track {tid} moved slots"
                if out.det_index[s] != NO_DET:
                    matched_det.append(int(out.det_index[s]))
                    matched_trk.append(s)
            else:
                assert tid not in seen and tid not in dead, f"{where}: id {tid} reused"
                assert out.det_index[s] != NO_DET, f"{where}: newborn {tid} without a detection"
                born.append(int(out.det_index[s]))
        used = matched_det + born
        assert len(set(used)) == len(used), f"{where}: a detection used twice {used}"
        for n, s in zip(matched_det, matched_trk, strict=True):
            assert active[n] and dets["label"][t][n] == prev.label[s], f"{where}: inadmissible pair"
            assert cost[n, s] < gate[s] * (1 + GATE_RTOL) + GATE_ATOL, (
                f"{where}: matched pair (det {n}, slot {s}) has recomputed cost {cost[n, s]} >= {gate[s]}"
            )
        # maximality: no clearly admissible pair left between unmatched ends
        free_d = [n for n in np.flatnonzero(active) if n not in matched_det]
        free_t = [s for s in prev_ids.values() if s not in matched_trk]
        for n in free_d:
            for s in free_t:
                assert not cost[n, s] < gate[s] * (1 - GATE_RTOL) - GATE_ATOL, (
                    f"{where}: det {n} and slot {s} left unmatched at cost {cost[n, s]} < {gate[s]}"
                )

        # life cycle: survive iff matched or fewer than max_age consecutive misses
        survivors = set()
        for tid, s in prev_ids.items():
            misses[tid] = 0 if s in matched_trk else misses.get(tid, 0) + 1
            expect = misses[tid] < hp["max_age"]
            assert (int(out.track_id[s]) == tid) == expect, f"{where}: track {tid} survival != {expect}"
            if expect:
                survivors.add(tid)
            else:
                dead.add(tid)
                stats["deaths"] += 1
        seen.update(prev_ids)
        seen.update(int(out.track_id[s]) for s in range(M) if out.track_id[s] != NO_ID)

        # overflow counted exactly, births in detection-index order
        wanted = sorted(free_d)
        expected_overflow = max(0, len(wanted) - (M - len(survivors)))
        assert int(out.overflow) == expected_overflow, f"{where}: {out.overflow} vs {expected_overflow}"
        assert sorted(born) == wanted[: len(wanted) - expected_overflow], f"{where}: births {born}, {wanted}"
        stats["matched"] += len(matched_det)
        stats["born"] += len(born)
        stats["overflow"] += expected_overflow
    return stats


CONFIGS = [
    TrackerConfig(capacity=M, num_classes=C, distance="mahalanobis", matcher="greedy"),
    TrackerConfig(capacity=M, num_classes=C, distance="mahalanobis", matcher="hungarian"),
    TrackerConfig(capacity=M, num_classes=C, distance="centre", matcher="greedy"),
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.distance}-{c.matcher}")
def test_tracker_invariants_on_random_streams(config):
    totals = dict(matched=0, born=0, overflow=0, deaths=0)

    @PROFILE
    @given(scenes())
    def prop(case):
        dets, frame_valid, knobs = case
        for k, v in check_stream(dets, frame_valid, host_params(knobs), config).items():
            totals[k] += v

    prop()
    # the streams must actually exercise matches, births, deaths and the capacity overflow
    assert all(v > 0 for v in totals.values()), totals


# ---------------------------------------------------------------------------------------------
# The matchers alone (fixed padded shape: one compile each; smaller problems via the mask)

NM, MM = 6, 5


def greedy_reference(cost: np.ndarray, adm: np.ndarray) -> list[tuple[int, int]]:
    """Sorted-list greedy: all admissible pairs by cost, ties by detection then track index."""
    pairs = sorted((cost[n, m], n, m) for n, m in zip(*np.nonzero(adm), strict=True))
    used_d, used_t, out = set(), set(), []
    for _, n, m in pairs:
        if n not in used_d and m not in used_t:
            used_d.add(n)
            used_t.add(m)
            out.append((n, m))
    return sorted(out)


@st.composite
def cost_problems(draw):
    rows, cols = draw(st.integers(0, NM)), draw(st.integers(0, MM))
    ties = draw(st.booleans())  # integer costs force ties
    elem = st.integers(0, 4).map(float) if ties else st.floats(0, 20, width=32)
    cost = np.array([[draw(elem) for _ in range(MM)] for _ in range(NM)], np.float32)
    adm = np.array([[draw(st.integers(0, 3)) > 0 for _ in range(MM)] for _ in range(NM)])
    adm[rows:, :] = False
    adm[:, cols:] = False
    return cost, adm


def assignment(d2t: np.ndarray, t2d: np.ndarray, adm: np.ndarray) -> list[tuple[int, int]]:
    pairs = [(n, int(m)) for n, m in enumerate(d2t) if m != matching.UNMATCHED]
    assert len({m for _, m in pairs}) == len(pairs), "one-to-one violated"
    for n, m in pairs:
        assert t2d[m] == n, "det_to_trk and trk_to_det disagree"
        assert adm[n, m], "non-admissible pair returned"
    assert sum(t2d != matching.UNMATCHED) == len(pairs)
    return sorted(pairs)


@functools.cache
def jitted_match(matcher: str):
    return jax.jit(functools.partial(matching.match, matcher))


@PROFILE
@given(cost_problems())
def test_greedy_equals_sorted_list_greedy(problem):
    cost, adm = problem
    d2t, t2d = jax.device_get(jitted_match("greedy")(cost, adm))
    assert assignment(d2t, t2d, adm) == greedy_reference(cost.astype(np.float64), adm)


@PROFILE
@given(cost_problems())
def test_hungarian_is_optimal_against_scipy(problem):
    cost, adm = problem
    d2t, t2d = jax.device_get(jitted_match("hungarian")(cost, adm))
    pairs = assignment(d2t, t2d, adm)
    # scipy on the same problem: non-admissible pairs priced out, then dropped
    big = 1e6
    r, c = linear_sum_assignment(np.where(adm, cost.astype(np.float64), big))
    ref = [(i, j) for i, j in zip(r, c, strict=True) if adm[i, j]]
    assert len(pairs) == len(ref), f"cardinality {len(pairs)} != scipy {len(ref)}"
    total = sum(float(cost[n, m]) for n, m in pairs)
    assert total == pytest.approx(sum(float(cost[i, j]) for i, j in ref), abs=1e-3)


@pytest.mark.parametrize("matcher", matching.MATCHERS)
@pytest.mark.parametrize("shape", [(0, 0), (0, 3), (3, 0), (1, 1)])
def test_matchers_on_empty_and_unit_sizes(matcher, shape):
    cost = np.zeros(shape, np.float32)
    adm = np.ones(shape, bool)
    d2t, t2d = jax.device_get(matching.match(matcher, jnp.asarray(cost), jnp.asarray(adm)))
    assert d2t.shape == (shape[0],) and t2d.shape == (shape[1],)
    assert assignment(d2t, t2d, adm) == ([(0, 0)] if shape == (1, 1) else [])
