"""mmot_jax.covariance_learn: the likelihood against an 11-D NumPy filter and dynamax, its gradient
against finite differences, recovery of known noise, the training sequences and the wiring."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import covariance as cov_lib
from mmot_jax import covariance_learn as cl
from mmot_jax.errors import InputError
from mmot_jax.settings import EstimateCovariance, LearnedCovariance, WorldData
from mmot_jax.types import Detections, SceneGT, SceneMeta
from tests.reference import kalman_loglik as ref
from tests.reference.numpy_tracker import transition

REPO = Path(__file__).resolve().parents[1]
MASK9 = np.ones(9)
MASK7 = np.array([1, 1, 1, 1, 1, 1, 1, 0, 0], float)
# A plausible car-like diagonal model (m, rad, per frame).
P0_TRUE = np.array([0.04, 0.05, 0.01, 0.02, 0.03, 0.01, 0.01, 0.3, 0.2, 0.01, 0.02])
Q_TRUE = np.array([0.002, 0.003, 0.001, 0.004, 1e-4, 1e-4, 1e-4, 0.01, 0.02, 0.001, 0.003])
R_TRUE = np.array([0.04, 0.05, 0.01, 0.02, 0.03, 0.01, 0.01, 0.06, 0.08])


def dynamax_or_skip():
    try:
        import dynamax.linear_gaussian_ssm as lgssm
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("dynamax is not installed (the dev extra lists it)")
        pytest.skip("dynamax not installed")
    return lgssm


def simulate(rng, num_seq, length, mask, p_missing=0.0, p_flip=0.0, P0=P0_TRUE, Q=Q_TRUE, R=R_TRUE):
    """Sequences [n, 10] (present flag + observation) drawn from the tracker's own linear Gaussian model.

    The true velocity is drawn with variance P0's velocity block, so the filter's born state (the
    first detection, detector velocity on observed rows) has exactly the error covariance
    ``true_p0(mask)``.
    """
    A = transition()
    seqs = []
    for _ in range(num_seq):
        s = np.zeros(11)
        s[:3] = rng.normal(size=3) * [20.0, 20.0, 1.0]
        s[3] = rng.uniform(-math.pi, math.pi)
        s[4:7] = [4.0, 1.8, 1.5]
        s[7:] = rng.normal(size=4) * np.sqrt(P0[7:])
        seq = np.zeros((length, 10))
        for t in range(length):
            if t:
                s = A @ s + rng.normal(size=11) * np.sqrt(Q)
            o = s[:9] + rng.normal(size=9) * np.sqrt(R)
            o[7:] *= mask[7:]
            if rng.random() < p_flip:
                o[3] += math.pi
            o[3] = (o[3] + math.pi) % (2 * math.pi) - math.pi
            seq[t, 1:] = o
            seq[t, 0] = 1.0 if t in (0, length - 1) or rng.random() >= p_missing else 0.0
        seqs.append(seq)
    return seqs


def true_p0(mask):
    p0 = P0_TRUE.copy()
    p0[:7] = R_TRUE[:7]
    p0[7:9] = np.where(mask[7:] > 0, R_TRUE[7:], P0_TRUE[7:9])
    return p0


def reference_total(seqs, P0, Q, R, mask):
    rows = [r for r in range(9) if mask[r] > 0]
    return sum(
        ref.sequence_loglik(s[:, 1:], s[:, 0] > 0, np.diag(P0), np.diag(Q), np.diag(R), rows) for s in seqs
    )


@pytest.mark.parametrize("mask", [MASK9, MASK7], ids=["9d", "7d"])
@pytest.mark.parametrize("num_seq,lanes", [(1, 1), (7, 3), (12, 64)])
def test_loglik_equals_numpy_reference(mask, num_seq, lanes):
    rng = np.random.default_rng(num_seq)
    seqs = simulate(rng, num_seq, int(rng.integers(2, 15)), mask, p_missing=0.3, p_flip=0.2)
    # a model unlike the data's (the identity of the two holds for any model)
    P0, Q, R = (v * rng.uniform(0.3, 3.0, v.shape) for v in (P0_TRUE, Q_TRUE, R_TRUE))
    packed = cl.pack_lanes(seqs, lanes)
    with jax.enable_x64(True):
        got = float(cl.total_loglik(jnp.asarray(P0), jnp.asarray(Q), jnp.asarray(R), jnp.asarray(mask),
                                    {k: jnp.asarray(getattr(packed, k)) for k in ("obs", "observed",
                                                                                  "reset", "active")}))
        jitted = float(jax.jit(cl.total_loglik)(P0, Q, R, mask, {
            k: jnp.asarray(getattr(packed, k)) for k in ("obs", "observed", "reset", "active")}))
    want = reference_total(seqs, P0, Q, R, mask)
    assert packed.num_sequences == num_seq
    assert packed.num_observations == sum(int(s[1:, 0].sum()) for s in seqs)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(jitted, want, rtol=1e-9, atol=1e-8)


def test_innovation_distances_equal_numpy_reference():
    rng = np.random.default_rng(4)
    seqs = simulate(rng, 5, 9, MASK7, p_missing=0.3, p_flip=0.3)
    packed = cl.pack_lanes(seqs, 1)  # one lane: the sequences in packing order, longest first
    with jax.enable_x64(True):
        got = np.asarray(cl.innovation_distances(P0_TRUE, Q_TRUE, R_TRUE, MASK7, {
            k: jnp.asarray(getattr(packed, k)) for k in ("obs", "observed", "reset", "active")}))[0]
    counted = packed.observed[0] & ~packed.reset[0]
    order = sorted(range(len(seqs)), key=lambda i: -len(seqs[i]))
    want = [d for i in order for d in ref.sequence_terms(seqs[i][:, 1:], seqs[i][:, 0] > 0, np.diag(P0_TRUE),
                                                        np.diag(Q_TRUE), np.diag(R_TRUE), list(range(7)))[1]]
    np.testing.assert_allclose(got[counted], want, rtol=1e-9)
    np.testing.assert_array_equal(got[~counted], 0.0)


def test_loglik_float32_close_to_reference():
    rng = np.random.default_rng(3)
    seqs = simulate(rng, 20, 30, MASK9, p_missing=0.2, p_flip=0.1)
    packed = cl.pack_lanes(seqs, 8)
    got = float(cl.total_loglik(jnp.asarray(P0_TRUE, jnp.float32), jnp.asarray(Q_TRUE, jnp.float32),
                                jnp.asarray(R_TRUE, jnp.float32), jnp.asarray(MASK9),
                                {k: jnp.asarray(getattr(packed, k)) for k in ("obs", "observed", "reset",
                                                                              "active")}))
    want = reference_total(seqs, P0_TRUE, Q_TRUE, R_TRUE, MASK9)
    np.testing.assert_allclose(got, want, rtol=1e-4)


@pytest.mark.parametrize("mask", [MASK9, MASK7], ids=["9d", "7d"])
def test_loglik_equals_dynamax(mask):
    lgssm = dynamax_or_skip()
    rng = np.random.default_rng(11)
    seqs = simulate(rng, 5, 12, mask)  # no gaps, no flips: a plain linear Gaussian SSM
    for s in seqs:  # keep headings far from the seam so the tracker's angle handling is the identity
        s[:, 4] = 0.3 + 0.05 * rng.normal(size=len(s))
    P0, Q, R = (v * rng.uniform(0.5, 2.0, v.shape) for v in (P0_TRUE, Q_TRUE, R_TRUE))
    rows = [r for r in range(9) if mask[r] > 0]
    A = transition()
    H = np.zeros((len(rows), 11))
    H[np.arange(len(rows)), rows] = 1.0
    packed = cl.pack_lanes(seqs, 2)
    with jax.enable_x64(True):
        got = float(cl.total_loglik(P0, Q, R, mask, {k: jnp.asarray(getattr(packed, k))
                                                      for k in ("obs", "observed", "reset", "active")}))
        want = 0.0
        for s in seqs:
            born = np.zeros(11)
            born[:7] = s[0, 1:8]
            born[7:9] = s[0, 8:10] * mask[7:]
            # dynamax's first emission is of z_1 ~ N(initial mean, initial cov): the predicted state
            params, _ = lgssm.LinearGaussianSSM(11, len(rows)).initialize(
                initial_mean=jnp.asarray(A @ born),
                initial_covariance=jnp.asarray(A @ np.diag(P0) @ A.T + np.diag(Q)),
                dynamics_weights=jnp.asarray(A),
                dynamics_covariance=jnp.asarray(np.diag(Q)),
                emission_weights=jnp.asarray(H),
                emission_covariance=jnp.asarray(np.diag(R)[np.ix_(rows, rows)]),
            )
            want += float(lgssm.lgssm_filter(params, jnp.asarray(s[1:, 1:][:, rows])).marginal_loglik)
    np.testing.assert_allclose(got, want, rtol=1e-7)  # dynamax: another float64 formula


def test_gradient_equals_finite_differences():
    rng = np.random.default_rng(5)
    seqs = simulate(rng, 6, 10, MASK7, p_missing=0.3, p_flip=0.2)
    packed = cl.pack_lanes(seqs, 3)
    with jax.enable_x64(True):
        data = {k: jnp.asarray(getattr(packed, k)) for k in ("obs", "observed", "reset", "active")}
        theta = {k: jnp.asarray(v) for k, v in cl.from_variances(
            {"P0": P0_TRUE * 1.5, "Q": Q_TRUE * 0.7, "R": R_TRUE * 1.2}, 1e-6).items()}
        num = packed.num_observations
        loss = jax.jit(lambda th: cl.negative_loglik(th, jnp.asarray(MASK7), data, 1e-6, num))
        grad = jax.grad(loss)(theta)
        eps = 1e-5
        for key, size in (("P0", 11), ("Q", 11), ("R", 7)):  # R rows 7, 8 are switched off: gradient 0
            for i in range(size):
                up = {**theta, key: theta[key].at[i].add(eps)}
                down = {**theta, key: theta[key].at[i].add(-eps)}
                fd = (float(loss(up)) - float(loss(down))) / (2 * eps)
                np.testing.assert_allclose(float(grad[key][i]), fd, rtol=1e-5, atol=1e-8)
        np.testing.assert_array_equal(np.asarray(grad["R"][7:]), 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("mask", [MASK9, MASK7], ids=["9d", "7d"])
def test_fit_recovers_the_simulated_noise(mask):
    rng = np.random.default_rng(2)
    seqs = simulate(rng, 300, 40, mask, p_missing=0.1)
    packed = cl.pack_lanes(seqs, 64)
    start = {"P0": true_p0(mask) * 3.0, "Q": Q_TRUE * 0.3, "R": R_TRUE * 3.0}
    fitted, info = cl.fit_class(start, mask, packed, LearnedCovariance(steps=400, learning_rate=0.05))
    observed = mask > 0
    # the fit reaches at least the likelihood of the true parameters (it is a maximum-likelihood fit)
    true_theta = {k: jnp.asarray(v, jnp.float32) for k, v in cl.from_variances(
        {"P0": true_p0(mask), "Q": Q_TRUE, "R": R_TRUE}, 1e-6).items()}
    data = {k: jnp.asarray(getattr(packed, k)) for k in ("obs", "observed", "reset", "active")}
    data["obs"] = data["obs"].astype(jnp.float32)
    at_truth = float(cl.negative_loglik(true_theta, jnp.asarray(mask, jnp.float32), data, 1e-6,
                                        packed.num_observations))
    assert info["loss_final"] < info["loss_init"]
    assert info["loss_final"] <= at_truth + 1e-3
    np.testing.assert_allclose(fitted["R"][observed], R_TRUE[observed], rtol=0.1)
    # Position noise of x, y (0.002, 0.003) hides under R (0.04, 0.05) and the velocity noise: the
    # likelihood is nearly flat along it, so only the well-identified process noises are checked.
    identified = [2, 3, 7, 8, 9, 10]
    np.testing.assert_allclose(fitted["Q"][identified], Q_TRUE[identified], rtol=0.35)
    # P0 enters only the first innovations of each sequence (beside Q and R): less data, wider band
    np.testing.assert_allclose(fitted["P0"][2:7], true_p0(mask)[2:7], rtol=0.35)
    np.testing.assert_allclose(fitted["P0"][:2], true_p0(mask)[:2], rtol=0.6)


@pytest.mark.slow
def test_fit_recovers_the_synthetic_detector_noise(tmp_path):
    """White, range-independent detector noise on the tiny world: R = (r_scale x PT-2020 std)^2."""
    from mmot_jax import datasets
    from mmot_jax.data.synthetic_config import PT2020_R_STD, WorldConfig

    clean = {"detector": {"error_correlation": 0.0, "noise_range_gain": [1.0, 0.0],
                          "noise_occlusion_gain": 0.0}}
    data = WorldData(preset="tiny", seed=0, split="val", train_split="train", cache_dir=str(tmp_path),
                     has_velocity=True, world=clean)
    train = datasets.load_data(data, train=True)
    _, info = cl.fit(train.dets, train.gts, train.metas, train.classes, True, LearnedCovariance(cache=False))
    det = WorldConfig().detector
    car = info["per_class"]["car"]
    true = (det.r_scale * np.asarray(PT2020_R_STD["car"])) ** 2
    true[3] = det.yaw_std["car"] ** 2  # the pi flips are removed by the heading alignment
    learned = np.asarray(car["learned"]["R"][:7])
    # z, heading and size; x, y trade part of their variance against Q and P0 on this short world
    np.testing.assert_allclose(learned[2:], true[2:], rtol=0.15)
    np.testing.assert_allclose(learned[:2], true[:2], rtol=0.5)
    # the PT estimate counts the flips: its heading variance is an order of magnitude larger
    assert car["initial"]["R"][3] > 10 * true[3]


# ---------------------------------------------------------------------------------------------
# Training sequences from the GT association


def one_object_scene(det_frames, num_frames=8, extra_far=True):
    """One GT car moving 1 m/frame along x; a detection 0.1 m off at ``det_frames``, plus a far one."""
    n = 2
    box = np.zeros((1, num_frames, n, 7), np.float32)
    vel = np.zeros((1, num_frames, n, 2), np.float32)
    valid = np.zeros((1, num_frames, n), bool)
    gt_box = np.zeros((num_frames, 1, 7))
    for t in range(num_frames):
        gt_box[t, 0] = [t, 0, 0, 0.1, 4, 2, 1.5]
        if t in det_frames:
            box[0, t, 0] = gt_box[t, 0] + [0.1, 0, 0, 0, 0, 0, 0]
            vel[0, t, 0] = [1.0, 0.0]
            valid[0, t, 0] = True
        if extra_far:
            box[0, t, 1] = [t + 50.0, 30, 0, 0, 4, 2, 1.5]
            valid[0, t, 1] = True
    dets = Detections(box=box, vel=vel, score=np.ones((1, num_frames, n), np.float32),
                      label=np.zeros((1, num_frames, n), np.int32), valid=valid,
                      frame_valid=np.ones((1, num_frames), bool))
    gt = SceneGT(box=gt_box, vel=np.zeros((num_frames, 1, 2)), track_id=np.full((num_frames, 1), 7),
                 label=np.zeros((num_frames, 1), np.int32), valid=np.ones((num_frames, 1), bool))
    meta = SceneMeta(name="s", frame_tokens=[str(t) for t in range(num_frames)],
                     timestamps=list(range(num_frames)), origin=(0.0, 0.0, 0.0), classes=("car",))
    return dets, [gt], [meta]


@pytest.mark.parametrize("max_gap,lengths", [(None, [8]), (1, [4, 2]), (0, [2, 2])])
def test_class_sequences_cut_at_gaps(max_gap, lengths):
    # detections at 0, 1, 3 (one miss), then 6, 7 after two misses
    dets, gts, metas = one_object_scene([0, 1, 3, 6, 7])
    seqs = cl.class_sequences(dets, gts, metas, 0, 2.0, max_gap)
    assert [len(s) for s in seqs] == lengths
    for s in seqs:  # only the matched (near) detection, never the far one
        present = s[:, 0] > 0
        assert present[0] and present[-1]
        np.testing.assert_allclose(s[present, 1] - np.round(s[present, 1]), 0.1, atol=1e-5)
    if max_gap is None:
        np.testing.assert_array_equal(seqs[0][:, 0], [1, 1, 0, 1, 0, 0, 1, 1])


def test_associated_detections_agree_with_the_estimate_samples():
    dets, gts, metas = one_object_scene([0, 1, 2, 4])
    det_index, ids = cov_lib.associated_detections(dets, 0, gts[0], 8, 0, 2.0)
    assert ids.tolist() == [7]
    assert det_index[:, 0].tolist() == [0, 0, 0, -1, 0, -1, -1, -1]
    samples = cov_lib._scene_samples(dets, 0, gts[0], 8, 0, False, "wrap", 2.0)
    assert len(samples["err"]) == int((det_index >= 0).sum())


def test_pack_lanes_places_every_sequence_once():
    rng = np.random.default_rng(0)
    seqs = simulate(rng, 9, 5, MASK9) + simulate(rng, 3, 17, MASK9)
    packed = cl.pack_lanes(seqs, 4)
    assert packed.obs.shape[0] == 4
    mean_load = math.ceil(sum(len(s) for s in seqs) / 4)
    # longest-first into the shortest lane: at most one sequence beyond the mean load
    assert max(17, mean_load) <= packed.obs.shape[1] <= mean_load + 17
    assert int(packed.reset.sum()) == len(seqs)
    assert int(packed.active.sum()) == sum(len(s) for s in seqs)
    np.testing.assert_allclose(packed.obs[packed.reset][:, :3], 0.0)  # positions relative to the birth
    assert not (packed.observed & ~packed.active).any()


def test_fit_keeps_the_estimate_for_classes_without_sequences():
    dets, gts, metas = one_object_scene([0, 1, 2])
    settings = LearnedCovariance(steps=3, min_sequences=2, cache=False)
    cov, info = cl.fit(dets, gts, metas, ("car",), False, settings)
    est = cov_lib.estimate(dets, gts, metas, ("car",), False, EstimateCovariance(p0_velocity="gt_motion"))
    np.testing.assert_array_equal(cov.R, est.R)
    assert info["fallbacks"] == ["car"] and not info["per_class"]["car"]["fitted"]


# ---------------------------------------------------------------------------------------------
# Wiring: config, estimate command, track command, cache


def run_cmd(*args, env_extra=None):
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu", **(env_extra or {})}
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True)


def test_settings_from_config():
    from hydra import compose, initialize_config_dir

    from mmot_jax.config import covariance_settings

    with initialize_config_dir(str(REPO / "conf"), version_base="1.3"):
        cfg = compose("track", overrides=["covariance=learned", "covariance.max_gap=null", "data=tiny"])
    settings = covariance_settings(cfg.covariance)
    assert isinstance(settings, LearnedCovariance)
    assert settings.max_gap is None and settings.steps == 300
    with pytest.raises(InputError, match="covariance.lanes"):
        LearnedCovariance(lanes=0)


@pytest.mark.slow
def test_estimate_command_writes_a_loadable_file_and_track_reuses_the_cache(tmp_path):
    cache = tmp_path / "cache"
    out = tmp_path / "cov.yaml"
    common = ["data=tiny", "covariance=learned", "covariance.steps=5"]
    env = {"MMOT_CACHE": str(cache)}
    res = run_cmd("experiments/estimate_covariance.py", *common, f"out={out}",
                  f"hydra.run.dir={tmp_path / 'est'}", env_extra=env)
    assert res.returncode == 0, res.stderr[-2000:]
    import yaml

    doc = yaml.safe_load(out.read_text())
    classes = tuple(doc["classes"])  # written in the dataset's class order
    cov = cov_lib.load_file(out, classes)
    learned = doc["learned"]["per_class"]
    fitted = [c for c, v in learned.items() if v["fitted"]]
    assert fitted, learned
    for c in fitted:
        i = classes.index(c)
        np.testing.assert_allclose(np.diag(cov.R[i]), learned[c]["learned"]["R"], rtol=1e-6)
        assert len(learned[c]["loss_curve"]["loss"]) == 5
    # the track command fits the same data + settings: a cache hit, the same covariances
    run = tmp_path / "trk"
    res = run_cmd("experiments/track.py", *common, f"hydra.run.dir={run}", env_extra=env)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["covariance"]["cache"] == "hit"
    used = cov_lib.load_file(run / "covariance.yaml", classes)
    np.testing.assert_allclose(used.R, cov.R, rtol=1e-6)
    np.testing.assert_allclose(used.Q, cov.Q, rtol=1e-6)
