"""G1-G4: shapes, parameter counts vs hand formulas, factorised == naive pairwise conv."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax.nn import modules as M

SMALL = M.ModelConfig(
    mode="2d3d", f3d_channels=8, f3d_size=3, f2d_dim=10, g1_hidden=12, conv_channels=6, mlp_hidden=5
)


def _feats(key, lead, cfg):
    k1, k2 = jax.random.split(key)
    return (jax.random.normal(k1, (*lead, *cfg.f3d_shape)), jax.random.normal(k2, (*lead, cfg.f2d_dim)))


def _dense_count(i, o):
    return i * o + o


def expected_counts(cfg):
    c, s = cfg.f3d_channels, cfg.f3d_size
    k, h = cfg.conv_channels, cfg.mlp_hidden
    g1 = _dense_count(cfg.f2d_dim, cfg.g1_hidden) + _dense_count(cfg.g1_hidden, c * s * s)
    pair = lambda out: s * s * 2 * c * k + k + _dense_count(k, h) + _dense_count(h, out)
    g4 = s * s * c * k + k + _dense_count(k + int(cfg.g4_score), h) + _dense_count(h, 1)
    return {"g1": g1, "g2": pair(1), "g3": pair(2), "g4": g4}


@pytest.mark.parametrize("cfg", [SMALL, M.ModelConfig()], ids=["small", "paper"])
def test_parameter_counts_match_formulas(cfg):
    shapes = jax.eval_shape(lambda: M.init_params(jax.random.key(0), cfg))
    got = {name: M.count_params(p) for name, p in shapes.items()}
    assert got == expected_counts(cfg)
    if cfg == M.ModelConfig():
        # Paper sizes, written out: G1 = 1030*1536+1536 + 1536*4608+4608.
        assert got["g1"] == 1030 * 1536 + 1536 + 1536 * 4608 + 4608


def test_modes_and_switches_select_modules():
    assert set(M.init_params(jax.random.key(0), SMALL)) == {"g1", "g2", "g3", "g4"}
    cfg3d = M.ModelConfig(**{**SMALL.__dict__, "mode": "3d"})
    assert set(M.init_params(jax.random.key(0), cfg3d)) == {"g2", "g3", "g4"}
    ti = M.ModelConfig(**{**SMALL.__dict__, "use_dc": False})
    assert set(M.init_params(jax.random.key(0), ti)) == {"g1", "g4"}
    with pytest.raises(ValueError, match="mode"):
        M.ModelConfig(mode="2d")


def test_fusion_is_mlp_plus_f3d():
    params = M.init_params(jax.random.key(1), SMALL)
    f3d, f2d = _feats(jax.random.key(2), (4,), SMALL)
    fused = M.fuse(params, SMALL, f3d, f2d)
    p = params["g1"]
    h = np.maximum(np.asarray(f2d) @ np.asarray(p["hidden"]["kernel"]) + np.asarray(p["hidden"]["bias"]), 0)
    out = h @ np.asarray(p["out"]["kernel"]) + np.asarray(p["out"]["bias"])
    np.testing.assert_allclose(
        fused, out.reshape(4, *SMALL.f3d_shape) + np.asarray(f3d), rtol=1e-5, atol=1e-5
    )
    cfg3d = M.ModelConfig(**{**SMALL.__dict__, "mode": "3d"})
    np.testing.assert_array_equal(M.fuse(params, cfg3d, f3d, f2d), f3d)


def _naive_pair_trunk(p, f_det, f_trk):
    """Materialise every pair [N, M, 2C, S, S] and run a real nn.Conv (VALID) + the MLP."""
    n, m = f_det.shape[0], f_trk.shape[0]
    pairs = jnp.concatenate(
        [
            jnp.broadcast_to(f_det[:, None], (n, m, *f_det.shape[1:])),
            jnp.broadcast_to(f_trk[None, :], (n, m, *f_trk.shape[1:])),
        ],
        axis=2,
    )
    nhwc = jnp.transpose(pairs.reshape(n * m, *pairs.shape[2:]), (0, 2, 3, 1))
    k = p["conv_kernel"].shape[-1]
    conv = nn.Conv(k, p["conv_kernel"].shape[:2], padding="VALID")
    h = conv.apply({"params": {"kernel": p["conv_kernel"], "bias": p["conv_bias"]}}, nhwc)
    assert h.shape[1:3] == (1, 1)
    h = nn.relu(h.reshape(n, m, k))
    h = nn.relu(h @ p["hidden"]["kernel"] + p["hidden"]["bias"])
    return h @ p["out"]["kernel"] + p["out"]["bias"]


def _random_g3_out(params, key):
    """G3's output layer starts at zero (alpha = beta = 0); give it random weights so that the
    comparisons below exercise the whole trunk."""
    out = params["g3"]["trunk"]["out"]
    k1, k2 = jax.random.split(key)
    new_out = {
        "kernel": jax.random.normal(k1, out["kernel"].shape),
        "bias": jax.random.normal(k2, out["bias"].shape),
    }
    return {**params, "g3": {**params["g3"], "trunk": {**params["g3"]["trunk"], "out": new_out}}}


def test_g3_starts_at_the_mahalanobis_baseline():
    # Before stage 2, alpha = beta = 0: the combined distance is D_mah itself (the baseline tracker).
    params = M.init_params(jax.random.key(11), SMALL)
    f3d, f2d = _feats(jax.random.key(12), (5,), SMALL)
    enc = M.encode_detections(params, SMALL, f3d, f2d, jnp.linspace(0.1, 0.9, 5))
    trk = M.track_encoding(jax.tree_util.tree_map(lambda x: x[:3], enc))
    alpha, beta = M.coefficients(params, SMALL, enc, trk)
    np.testing.assert_array_equal(np.asarray(alpha), np.zeros((5, 3)))
    np.testing.assert_array_equal(np.asarray(beta), np.zeros((5, 3)))
    d_mah = np.arange(15, dtype=np.float32).reshape(5, 3)
    np.testing.assert_array_equal(np.asarray(M.combine(params, SMALL, jnp.asarray(d_mah), enc, trk)), d_mah)


@pytest.mark.parametrize("n,m", [(0, 3), (1, 1), (5, 7), (4, 0)])
def test_factorised_pairwise_equals_naive(n, m):
    params = _random_g3_out(M.init_params(jax.random.key(3), SMALL), jax.random.key(30))
    f_det, _ = _feats(jax.random.key(4), (n,), SMALL)
    f_trk, _ = _feats(jax.random.key(5), (m,), SMALL)
    g2 = M.FeatureDistance(SMALL.f3d_shape, SMALL.conv_channels, SMALL.mlp_hidden)
    g3 = M.DistanceCoefficients(SMALL.f3d_shape, SMALL.conv_channels, SMALL.mlp_hidden)
    fact2 = g2.apply({"params": params["g2"]}, f_det, f_trk)
    alpha, beta = g3.apply({"params": params["g3"]}, f_det, f_trk)
    naive2 = _naive_pair_trunk(params["g2"]["trunk"], f_det, f_trk)[..., 0]
    naive3 = _naive_pair_trunk(params["g3"]["trunk"], f_det, f_trk)
    assert fact2.shape == (n, m) and alpha.shape == (n, m)
    np.testing.assert_allclose(fact2, naive2, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(alpha, naive3[..., 0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(beta, naive3[..., 1], rtol=1e-4, atol=1e-5)


def test_encodings_reproduce_direct_modules_and_combination():
    params = _random_g3_out(M.init_params(jax.random.key(6), SMALL), jax.random.key(60))
    f3d, f2d = _feats(jax.random.key(7), (6,), SMALL)
    score = jax.random.uniform(jax.random.key(70), (6,))
    enc = M.encode_detections(params, SMALL, f3d, f2d, score)
    trk = M.track_encoding(jax.tree_util.tree_map(lambda x: x[:4], enc))  # tracks born from dets 0..3
    fused = M.fuse(params, SMALL, f3d, f2d)
    g2 = M.FeatureDistance(SMALL.f3d_shape, SMALL.conv_channels, SMALL.mlp_hidden)
    g3 = M.DistanceCoefficients(SMALL.f3d_shape, SMALL.conv_channels, SMALL.mlp_hidden)
    g4 = M.TrackInitialization(SMALL.f3d_shape, SMALL.conv_channels, SMALL.mlp_hidden, score_input=True)
    d_feat = jax.nn.sigmoid(g2.apply({"params": params["g2"]}, fused, fused[:4]))
    alpha, beta = g3.apply({"params": params["g3"]}, fused, fused[:4])
    d_mah = jax.random.uniform(jax.random.key(8), (6, 4)) * 20
    got = M.combine(params, SMALL, d_mah, enc, trk)
    np.testing.assert_allclose(got, d_mah + alpha * (d_feat - (0.5 + beta)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        enc.init_logit, g4.apply({"params": params["g4"]}, fused, score), rtol=1e-5, atol=1e-6
    )
    # G4 against a hand-written conv (einsum over C, S, S), the score appended, then the MLP.
    p = params["g4"]
    h = np.maximum(np.einsum("nchw,hwck->nk", fused, p["conv_kernel"]) + p["conv_bias"], 0)
    h = np.concatenate([h, np.asarray(score)[:, None]], axis=1)
    h = np.maximum(h @ p["hidden"]["kernel"] + p["hidden"]["bias"], 0)
    np.testing.assert_allclose(
        enc.init_logit, (h @ p["out"]["kernel"] + p["out"]["bias"])[:, 0], rtol=1e-4, atol=1e-5
    )


def test_combined_distance_formula():
    d = M.combined_distance(jnp.array(10.0), jnp.array(0.2), jnp.array(2.0), jnp.array(0.1))
    assert float(d) == pytest.approx(10.0 + 2.0 * (0.2 - 0.6))


def test_disabled_parts_are_zero_width_and_jit_vmap():
    cfg = M.ModelConfig(**{**SMALL.__dict__, "use_dc": False, "mode": "3d"})
    params = M.init_params(jax.random.key(0), cfg)
    f3d, f2d = _feats(jax.random.key(1), (2, 3), cfg)
    score = jnp.full((2, 3), 0.5)
    enc = jax.jit(M.encode_detections, static_argnums=1)(params, cfg, f3d, f2d, score)
    assert enc.g2_det.shape == (2, 3, 0) and enc.init_logit.shape == (2, 3)
    full = M.init_params(jax.random.key(0), SMALL)
    f3d, f2d = _feats(jax.random.key(1), (2, 3), SMALL)
    enc = jax.vmap(lambda a, b, c: M.encode_detections(full, SMALL, a, b, c))(f3d, f2d, score)
    direct = M.encode_detections(full, SMALL, f3d, f2d, score)
    np.testing.assert_allclose(enc.g3_trk, direct.g3_trk, rtol=1e-5, atol=1e-6)


def test_g4_score_input_switch():
    # g4_score=False is the paper's G4: no score weight, the score ignored; True: the hidden layer has
    # one more input row and the logit moves with the score exactly by that row's contribution.
    paper = M.ModelConfig(**{**SMALL.__dict__, "g4_score": False})
    f3d, f2d = _feats(jax.random.key(3), (4,), SMALL)
    p_off = M.init_params(jax.random.key(4), paper)
    assert p_off["g4"]["hidden"]["kernel"].shape == (SMALL.conv_channels, SMALL.mlp_hidden)
    a = M.encode_detections(p_off, paper, f3d, f2d, jnp.zeros(4)).init_logit
    b = M.encode_detections(p_off, paper, f3d, f2d, jnp.ones(4)).init_logit
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    p_on = M.init_params(jax.random.key(4), SMALL)
    assert p_on["g4"]["hidden"]["kernel"].shape == (SMALL.conv_channels + 1, SMALL.mlp_hidden)
    with pytest.raises(ValueError, match="score"):
        M.encode_detections(p_on, SMALL, f3d, f2d)
    # zero the conv: the hidden layer then sees [0, ..., 0, score] only
    g4 = {**p_on["g4"], "conv_kernel": jnp.zeros_like(p_on["g4"]["conv_kernel"]),
          "conv_bias": jnp.zeros_like(p_on["g4"]["conv_bias"])}
    params = {**p_on, "g4": g4}
    score = jnp.array([0.0, 0.3, 0.6, 1.0])
    got = M.encode_detections(params, SMALL, f3d, f2d, score).init_logit
    w_s = np.asarray(g4["hidden"]["kernel"])[-1]
    h = np.maximum(np.asarray(score)[:, None] * w_s + np.asarray(g4["hidden"]["bias"]), 0)
    want = h @ np.asarray(g4["out"]["kernel"])[:, 0] + np.asarray(g4["out"]["bias"])[0]
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)


def _numpy_encoding(params, cfg, f3d, f2d, score):
    """The encoding computed in float64 NumPy from the module definitions (G1 MLP + reshape + F3D, the
    3x3-conv halves as einsums, G4's MLP on the score-extended conv output)."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    f3d, f2d = np.asarray(f3d, np.float64), np.asarray(f2d, np.float64)
    fused = f3d
    if cfg.mode == "2d3d":
        h = np.maximum(f2d @ p["g1"]["hidden"]["kernel"] + p["g1"]["hidden"]["bias"], 0)
        fused = (h @ p["g1"]["out"]["kernel"] + p["g1"]["out"]["bias"]).reshape(f3d.shape) + f3d
    c, out = cfg.f3d_channels, {}
    conv = lambda k: np.einsum("nchw,hwck->nk", fused, k)  # noqa: E731
    if cfg.use_dc:
        for g in ("g2", "g3"):
            t = p[g]["trunk"]
            out[f"{g}_det"] = conv(t["conv_kernel"][:, :, :c]) + t["conv_bias"]
            out[f"{g}_trk"] = conv(t["conv_kernel"][:, :, c:])
    if cfg.use_ti:
        g4 = p["g4"]
        h = np.maximum(conv(g4["conv_kernel"]) + g4["conv_bias"], 0)
        if cfg.g4_score:
            h = np.concatenate([h, np.asarray(score, np.float64)[:, None]], axis=1)
        h = np.maximum(h @ g4["hidden"]["kernel"] + g4["hidden"]["bias"], 0)
        out["init_logit"] = (h @ g4["out"]["kernel"] + g4["out"]["bias"])[:, 0]
    return out


@pytest.mark.parametrize("switches", [dict(), dict(mode="3d"), dict(use_ti=False), dict(use_dc=False),
                                      dict(g4_score=False)], ids=["all", "3d", "dc", "ti", "noscore"])
def test_folded_encoder_equals_the_modules(switches):
    cfg = M.ModelConfig(**{**SMALL.__dict__, **switches})
    params = _random_g3_out(M.init_params(jax.random.key(9), cfg), jax.random.key(90)) if cfg.use_dc else \
        M.init_params(jax.random.key(9), cfg)
    f3d, f2d = _feats(jax.random.key(10), (7,), cfg)
    score = jax.random.uniform(jax.random.key(11), (7,))
    want = _numpy_encoding(params, cfg, f3d, f2d, score)
    for enc in (M.encode_folded(M.tracking_params(params, cfg), cfg, f3d, f2d, score),
                M.encode_for_tracking(M.tracking_params(params, cfg), cfg, f3d, f2d, score),
                M.encode_detections(params, cfg, f3d, f2d, score)):
        for name, value in want.items():
            np.testing.assert_allclose(getattr(enc, name), value, rtol=1e-5, atol=1e-5, err_msg=name)
        if not cfg.use_dc:
            assert enc.g2_det.shape == (7, 0)


def test_listed_pairs_equal_the_dense_combination():
    params = _random_g3_out(M.init_params(jax.random.key(12), SMALL), jax.random.key(120))
    f3d, f2d = _feats(jax.random.key(13), (6,), SMALL)
    enc = M.encode_detections(params, SMALL, f3d, f2d, jnp.ones(6))
    trk = M.track_encoding(jax.tree_util.tree_map(lambda x: x[1:5], enc))
    d_mah = jax.random.uniform(jax.random.key(14), (6, 4)) * 20
    dense = M.combine(params, SMALL, d_mah, enc, trk)
    det, tr = np.nonzero(np.arange(24).reshape(6, 4) % 3 == 0)
    listed = M.combine_listed(params, SMALL, d_mah, enc, trk, jnp.asarray(det), jnp.asarray(tr))
    np.testing.assert_allclose(listed, np.asarray(dense)[det, tr], rtol=1e-6, atol=1e-6)
