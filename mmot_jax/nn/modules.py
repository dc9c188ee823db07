"""The learned modules of Chiu et al. (ICRA 2021): G1 feature fusion, G2 feature distance,
G3 distance-combination coefficients and G4 track initialisation (Flax linen).

Feature layout (channel first, as the paper's PyTorch code): F3D [..., C, S, S] with C = 512 and
S = 3 at paper sizes; F2D [..., F] with F = 1024 + 6 (image feature + camera one-hot).

A 3x3 convolution without padding over a 3x3 map has a 1x1 output: it is one contraction over
(C, S, S). Over the channel-wise concatenation [F_det ; F_trk] its kernel splits into a detection half
and a track half, so  conv([F_det ; F_trk]) = W_det * F_det + W_trk * F_trk + b.  The pairwise modules
(G2, G3) therefore compute per-detection projections [N, K] (bias included) and per-track projections
[M, K] once and add them by broadcasting to [N, M, K]; the N x M x 2C x S x S pair tensor is never
materialised. ``tests/test_nn_modules.py`` checks this against a naive ``nn.Conv`` over the pairs.

Training evaluates the head on a padded list of the recorded pairs only (``head_rows``), never on the
dense N x M grid of mostly empty track slots.

Tracks keep the projections of their last matched detection, never the raw [C, S, S] feature: the
core tracker stores the detection's :class:`DetectionEncoding` row (4K + 1 floats) and the cost uses
its track-side halves (:func:`track_encoding`), so a frame costs one [N, M, K] add + the small MLP.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from mmot_jax import pytree

MODES = ("3d", "2d3d")
# How G4's decision enters the life cycle (tracking only, the weights do not depend on it):
# "paper": P > 0.5 starts a track that is reported from its first frame, P <= 0.5 starts none (the
# decision replaces the min_hits probation, as in the paper); "gate": P > 0.5 only lets the detection
# start a track, which then waits for min_hits like a baseline track.
TI_MODES = ("paper", "gate")
# Channel order of the concatenated pair feature: detection channels first, then track channels.
DET_HALF, TRK_HALF = 0, 1


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Structural (static) settings of the learned modules. Defaults are the paper's sizes.

    ``use_dc`` (distance combination, G2 + G3) and ``use_ti`` (track initialisation, G4) are the
    switches of the paper's Table IV ablation rows; ``mode`` "3d" drops G1 (F_fused = F3D);
    ``ti_mode`` (one of :data:`TI_MODES`) is how G4's decision enters the life cycle.
    """

    mode: str = "2d3d"  # 3d | 2d3d
    use_dc: bool = True
    use_ti: bool = True
    ti_mode: str = "paper"  # paper | gate (see TI_MODES)
    f3d_channels: int = 512  # C of F3D [C, S, S]
    f3d_size: int = 3  # S of F3D [C, S, S]
    f2d_dim: int = 1030  # F of F2D [F] = image feature + camera one-hot
    g1_hidden: int = 1536  # hidden width of the G1 MLP
    conv_channels: int = 256  # K: output channels of the 3x3 conv in G2/G3/G4
    mlp_hidden: int = 128  # hidden width of the MLP after the conv
    # G4 also reads the detection's score (appended to its conv output). An extension of the paper:
    # a real detector's features carry the confidence its score is computed from; the synthetic
    # latents and the KITTI descriptors' geometry do not, so without it G4 is blinder than the
    # baseline's score ordering (measured: TI-only AMOTA 0.540 vs 0.688 on small/val). False: the
    # paper's G4, fused feature only.
    g4_score: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"ModelConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.ti_mode not in TI_MODES:
            raise ValueError(f"ModelConfig.ti_mode must be one of {TI_MODES}, got {self.ti_mode!r}")

    @property
    def f3d_shape(self) -> tuple[int, int, int]:
        return (self.f3d_channels, self.f3d_size, self.f3d_size)


def _conv_kernel_init() -> nn.initializers.Initializer:
    # Same as flax nn.Conv's default (LeCun normal with fan-in = S * S * C_in), so the factorised
    # modules start from the distribution a conv layer would.
    return nn.initializers.lecun_normal()


class FeatureFusion(nn.Module):
    """G1: F_fused = reshape(MLP(F2D)) + F3D, MLP = F -> hidden (ReLU) -> C * S * S.

    Shapes: f2d [..., F], f3d [..., C, S, S] -> [..., C, S, S].
    """

    f3d_shape: tuple[int, int, int]
    hidden: int

    @nn.compact
    def __call__(self, f2d: jax.Array, f3d: jax.Array) -> jax.Array:
        c, s1, s2 = self.f3d_shape
        h = nn.relu(nn.Dense(self.hidden, name="hidden")(f2d))
        out = nn.Dense(c * s1 * s2, name="out")(h)
        return out.reshape(*out.shape[:-1], c, s1, s2) + f3d


class PairwiseTrunk(nn.Module):
    """The pairwise trunk of G2 and G3: 3x3 conv (no padding) over [F_det ; F_trk] -> K, ReLU,
    Dense hidden (ReLU), Dense out_dim — factorised into detection and track projections.

    Parameters: ``conv_kernel`` [S, S, 2C, K] (HWIO, detection channels first), ``conv_bias`` [K],
    ``hidden`` Dense K -> H, ``out`` Dense H -> out_dim.
    Shapes: project_det [..., C, S, S] -> [..., K] (bias included); project_trk [..., C, S, S] ->
    [..., K]; head(det [N, K], trk [M, K]) -> [N, M, out_dim]; __call__(f_det [N, C, S, S],
    f_trk [M, C, S, S]) -> [N, M, out_dim].
    """

    f3d_shape: tuple[int, int, int]
    conv_channels: int
    mlp_hidden: int
    out_dim: int
    zero_out: bool = False  # zero-initialise the output layer (G3: alpha = beta = 0 at the start)

    def setup(self) -> None:
        c, s1, s2 = self.f3d_shape
        self.conv_kernel = self.param("conv_kernel", _conv_kernel_init(), (s1, s2, 2 * c, self.conv_channels))
        self.conv_bias = self.param("conv_bias", nn.initializers.zeros_init(), (self.conv_channels,))
        self.hidden = nn.Dense(self.mlp_hidden)
        out_init = nn.initializers.zeros_init() if self.zero_out else nn.initializers.lecun_normal()
        self.out = nn.Dense(self.out_dim, kernel_init=out_init)

    def _half(self, which: int) -> jax.Array:
        c = self.f3d_shape[0]
        return self.conv_kernel[:, :, which * c : (which + 1) * c, :]

    def project_det(self, f: jax.Array) -> jax.Array:
        return jnp.einsum("...chw,hwck->...k", f, self._half(DET_HALF)) + self.conv_bias

    def project_trk(self, f: jax.Array) -> jax.Array:
        return jnp.einsum("...chw,hwck->...k", f, self._half(TRK_HALF))

    def head_rows(self, det_rows: jax.Array, trk_rows: jax.Array) -> jax.Array:
        """Head on matching rows: det_rows [..., K] + trk_rows [..., K] -> [..., out_dim] (pair lists)."""
        return self.out(nn.relu(self.hidden(nn.relu(det_rows + trk_rows))))

    def head(self, det_proj: jax.Array, trk_proj: jax.Array) -> jax.Array:
        return self.head_rows(det_proj[..., :, None, :], trk_proj[..., None, :, :])

    def __call__(self, f_det: jax.Array, f_trk: jax.Array) -> jax.Array:
        return self.head(self.project_det(f_det), self.project_trk(f_trk))


class FeatureDistance(nn.Module):
    """G2: deep feature distance D_feat = sigmoid(trunk([F_det ; F_trk])) in (0, 1), one logit per pair.

    Shapes: __call__(f_det [N, C, S, S], f_trk [M, C, S, S]) -> logits [N, M]; the projection
    methods as :class:`PairwiseTrunk`; logits(det [..., N, K], trk [..., M, K]) -> [..., N, M].
    """

    f3d_shape: tuple[int, int, int]
    conv_channels: int
    mlp_hidden: int

    def setup(self) -> None:
        self.trunk = PairwiseTrunk(self.f3d_shape, self.conv_channels, self.mlp_hidden, out_dim=1)

    def project_det(self, f: jax.Array) -> jax.Array:
        return self.trunk.project_det(f)

    def project_trk(self, f: jax.Array) -> jax.Array:
        return self.trunk.project_trk(f)

    def logits(self, det_proj: jax.Array, trk_proj: jax.Array) -> jax.Array:
        return self.trunk.head(det_proj, trk_proj)[..., 0]

    def pair_logits(self, det_rows: jax.Array, trk_rows: jax.Array) -> jax.Array:
        """Logits [P] of a pair list: det_rows [P, K], trk_rows [P, K] (projections of each pair's sides)."""
        return self.trunk.head_rows(det_rows, trk_rows)[..., 0]

    def __call__(self, f_det: jax.Array, f_trk: jax.Array) -> jax.Array:
        return self.logits(self.project_det(f_det), self.project_trk(f_trk))


class DistanceCoefficients(nn.Module):
    """G3: per-pair coefficients (alpha, beta) of D = D_mah + alpha * (D_feat - (0.5 + beta)).

    Same trunk design as G2 with its own weights and two outputs per pair, left unconstrained (the
    paper applies no output activation). The output layer starts at zero, so alpha = beta = 0 and
    D = D_mah exactly before stage 2: training departs from the Mahalanobis baseline only where L_coef
    asks.
    Shapes: coefficients(det [..., N, K], trk [..., M, K]) -> (alpha [..., N, M], beta [..., N, M]).
    """

    f3d_shape: tuple[int, int, int]
    conv_channels: int
    mlp_hidden: int

    def setup(self) -> None:
        self.trunk = PairwiseTrunk(
            self.f3d_shape, self.conv_channels, self.mlp_hidden, out_dim=2, zero_out=True
        )

    def project_det(self, f: jax.Array) -> jax.Array:
        return self.trunk.project_det(f)

    def project_trk(self, f: jax.Array) -> jax.Array:
        return self.trunk.project_trk(f)

    def coefficients(self, det_proj: jax.Array, trk_proj: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = self.trunk.head(det_proj, trk_proj)
        return out[..., 0], out[..., 1]

    def pair_coefficients(self, det_rows: jax.Array, trk_rows: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(alpha [P], beta [P]) of a pair list (rows as :meth:`FeatureDistance.pair_logits`)."""
        out = self.trunk.head_rows(det_rows, trk_rows)
        return out[..., 0], out[..., 1]

    def __call__(self, f_det: jax.Array, f_trk: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.coefficients(self.project_det(f_det), self.project_trk(f_trk))


class TrackInitialization(nn.Module):
    """G4: birth probability P = sigmoid(MLP([ReLU(conv3x3(F_fused)) ; score])) of one detection.

    ``score_input`` False is the paper's G4 (no score: MLP(ReLU(conv3x3(F_fused)))).
    Shapes: __call__(f [..., C, S, S], score [...] or None) -> logits [...]; a new track starts iff
    sigmoid(logit) > 0.5.
    """

    f3d_shape: tuple[int, int, int]
    conv_channels: int
    mlp_hidden: int
    score_input: bool = False

    @nn.compact
    def __call__(self, f: jax.Array, score: jax.Array | None = None) -> jax.Array:
        c, s1, s2 = self.f3d_shape
        kernel = self.param("conv_kernel", _conv_kernel_init(), (s1, s2, c, self.conv_channels))
        bias = self.param("conv_bias", nn.initializers.zeros_init(), (self.conv_channels,))
        h = nn.relu(jnp.einsum("...chw,hwck->...k", f, kernel) + bias)
        if self.score_input:
            if score is None:
                raise ValueError("TrackInitialization(score_input=True) needs the detection scores")
            h = jnp.concatenate([h, jnp.asarray(score, h.dtype)[..., None]], axis=-1)
        h = nn.relu(nn.Dense(self.mlp_hidden, name="hidden")(h))
        return nn.Dense(1, name="out")(h)[..., 0]


# ---------------------------------------------------------------------------------------------
# The four modules together, as pure functions of a params dict {"g1", "g2", "g3", "g4"}.


@pytree.dataclass
class DetectionEncoding:
    """What the learned path computes once per detection (any leading axes, e.g. [T, N] or [N]).

    Disabled parts (``use_dc`` / ``use_ti`` off) are zero-width ([..., 0]) so the pytree structure
    only depends on the static config.
    """

    g2_det: jax.Array  # [..., K] G2 detection-side projection (bias included)
    g2_trk: jax.Array  # [..., K] G2 track-side projection: what a track stores when it takes this det
    g3_det: jax.Array  # [..., K] G3 detection-side projection
    g3_trk: jax.Array  # [..., K] G3 track-side projection
    init_logit: jax.Array  # [...] G4 logit (0 when use_ti is off)


@pytree.dataclass
class TrackEncoding:
    """What a track stores: the track-side projections of its last matched detection."""

    g2: jax.Array  # [..., K]
    g3: jax.Array  # [..., K]


def build_modules(cfg: ModelConfig) -> dict[str, nn.Module]:
    """The four module objects at the sizes of ``cfg`` (G1 only in mode "2d3d")."""
    trunk = dict(f3d_shape=cfg.f3d_shape, conv_channels=cfg.conv_channels, mlp_hidden=cfg.mlp_hidden)
    modules: dict[str, nn.Module] = {}
    if cfg.mode == "2d3d":
        modules["g1"] = FeatureFusion(cfg.f3d_shape, cfg.g1_hidden)
    if cfg.use_dc:
        modules["g2"] = FeatureDistance(**trunk)
        modules["g3"] = DistanceCoefficients(**trunk)
    if cfg.use_ti:
        modules["g4"] = TrackInitialization(**trunk, score_input=cfg.g4_score)
    return modules


def init_params(key: jax.Array, cfg: ModelConfig) -> dict:
    """Initial parameters {"g1"?, "g2"?, "g3"?, "g4"?} of the enabled modules (deterministic in key)."""
    modules = build_modules(cfg)
    f3d = jnp.zeros((1, *cfg.f3d_shape), jnp.float32)
    f2d = jnp.zeros((1, cfg.f2d_dim), jnp.float32)
    params = {}
    for name, key_i in zip(("g1", "g2", "g3", "g4"), jax.random.split(key, 4), strict=True):
        if name not in modules:
            continue
        g4_args = (f3d, jnp.zeros((1,), jnp.float32)) if cfg.g4_score else (f3d,)
        args = {"g1": (f2d, f3d), "g2": (f3d, f3d), "g3": (f3d, f3d), "g4": g4_args}[name]
        params[name] = modules[name].init(key_i, *args)["params"]
    return params


def count_params(tree) -> int:
    """Number of scalars in a parameter pytree."""
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))


def fuse(params: dict, cfg: ModelConfig, f3d: jax.Array, f2d: jax.Array) -> jax.Array:
    """F_fused [..., C, S, S] = G1(F2D) + F3D in mode "2d3d", F3D in mode "3d"."""
    if cfg.mode == "3d":
        return f3d
    return build_modules(cfg)["g1"].apply({"params": params["g1"]}, f2d, f3d)


def encode_detections(
    params: dict, cfg: ModelConfig, f3d: jax.Array, f2d: jax.Array, score: jax.Array | None = None
) -> DetectionEncoding:
    """Per-detection encoding (projections + birth logit) from raw features.

    Args:
      params: module parameters (see :func:`init_params`).
      cfg: static model config.
      f3d: [..., C, S, S] LiDAR feature.
      f2d: [..., F] image feature (ignored in mode "3d").
      score: [...] detection scores (G4's extra input when ``cfg.g4_score``; else ignored).
    Returns:
      :class:`DetectionEncoding` with the same leading axes.
    """
    modules = build_modules(cfg)
    fused = fuse(params, cfg, f3d, f2d)
    lead = fused.shape[:-3]
    empty = jnp.zeros((*lead, 0), fused.dtype)
    enc = dict(
        g2_det=empty, g2_trk=empty, g3_det=empty, g3_trk=empty, init_logit=jnp.zeros(lead, fused.dtype)
    )
    if cfg.use_dc:
        for name in ("g2", "g3"):
            var = {"params": params[name]}
            enc[f"{name}_det"] = modules[name].apply(var, fused, method="project_det")
            enc[f"{name}_trk"] = modules[name].apply(var, fused, method="project_trk")
    if cfg.use_ti:
        enc["init_logit"] = birth_logits(params, cfg, fused, score)
    return DetectionEncoding(**enc)


def birth_logits(params: dict, cfg: ModelConfig, fused: jax.Array, score: jax.Array | None) -> jax.Array:
    """G4 logits [...] of fused features [..., C, S, S] (and scores [...] when ``cfg.g4_score``)."""
    g4 = build_modules(cfg)["g4"]
    args = (fused, score) if cfg.g4_score else (fused,)
    return g4.apply({"params": params["g4"]}, *args)


def track_encoding(det: DetectionEncoding) -> TrackEncoding:
    """The part of a detection's encoding that a track keeps when it takes (or is born from) it."""
    return TrackEncoding(g2=det.g2_trk, g3=det.g3_trk)


def feature_distance_logits(
    params: dict, cfg: ModelConfig, det: DetectionEncoding, trk: TrackEncoding
) -> jax.Array:
    """G2 logits [..., N, M] from det [..., N] and track [..., M] encodings; D_feat = sigmoid(logits)."""
    return build_modules(cfg)["g2"].apply({"params": params["g2"]}, det.g2_det, trk.g2, method="logits")


def coefficients(
    params: dict, cfg: ModelConfig, det: DetectionEncoding, trk: TrackEncoding
) -> tuple[jax.Array, jax.Array]:
    """G3 (alpha, beta), each [..., N, M]."""
    return build_modules(cfg)["g3"].apply({"params": params["g3"]}, det.g3_det, trk.g3, method="coefficients")


def combined_distance(d_mah: jax.Array, d_feat: jax.Array, alpha: jax.Array, beta: jax.Array) -> jax.Array:
    """The paper's Eq. (3): D = D_mah + alpha * (D_feat - (0.5 + beta)); all [..., N, M]."""
    return d_mah + alpha * (d_feat - (0.5 + beta))


def combine(
    params: dict, cfg: ModelConfig, d_mah: jax.Array, det: DetectionEncoding, trk: TrackEncoding
) -> jax.Array:
    """Combined distance [..., N, M] from the Mahalanobis distances and the two encodings."""
    d_feat = jax.nn.sigmoid(feature_distance_logits(params, cfg, det, trk))
    alpha, beta = coefficients(params, cfg, det, trk)
    return combined_distance(d_mah, d_feat, alpha, beta)


def combine_rows(
    params: dict, cfg: ModelConfig, d_mah: jax.Array, det: DetectionEncoding, trk: TrackEncoding
) -> jax.Array:
    """Combined distance [P] of a pair list given row by row: d_mah [P], ``det`` and ``trk`` with
    leaves [P, ...] (the encodings of each pair's detection and track); the same per-pair arithmetic
    as :func:`combine`."""
    modules = build_modules(cfg)
    logits = modules["g2"].apply({"params": params["g2"]}, det.g2_det, trk.g2, method="pair_logits")
    alpha, beta = modules["g3"].apply({"params": params["g3"]}, det.g3_det, trk.g3,
                                      method="pair_coefficients")
    return combined_distance(d_mah, jax.nn.sigmoid(logits), alpha, beta)


def combine_listed(
    params: dict, cfg: ModelConfig, d_mah: jax.Array, det: DetectionEncoding, trk: TrackEncoding,
    det_index: jax.Array, trk_index: jax.Array,
) -> jax.Array:
    """Combined distance [P] of listed pairs only: :func:`combine_rows` on rows det_index [P] of ``det``
    (leaves [N, ...]) and trk_index [P] of ``trk`` (leaves [M, ...]), with d_mah [N, M]."""
    rows = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    return combine_rows(params, cfg, d_mah[det_index, trk_index], rows(det, det_index), rows(trk, trk_index))


# ---------------------------------------------------------------------------------------------
# Tracking form of the per-detection encoder: one GEMM per frame instead of G1's output layer and five
# 3x3-conv projections. Every projection is linear in F_fused = W_out h + b_out + F3D (G1's output
# layer, reshaped), so  W_i F_fused = (W_i W_out) h + W_i b_out + W_i F3D : the products W_i W_out are
# formed once per model, and per detection the encoder is  [h ; F3D] @ W + b  with W [H1 + C S S, J K]
# (J = the enabled projections). Per detection at the paper's sizes: 9.5 M multiply-adds instead of
# 14.5 M. The same function as encode_detections in exact arithmetic; in float32 it differs by
# rounding (~1e-6 relative, tests/test_nn_modules.py).

ENCODER = "encoder"  # the key of the folded encoder in a tracking parameter dict


def _projection_parts(params: dict, cfg: ModelConfig) -> list[tuple[str, jax.Array, jax.Array | None]]:
    """(name, kernel [S, S, C, K], bias [K] or None) of each enabled per-detection projection."""
    c = cfg.f3d_channels
    parts: list[tuple[str, jax.Array, jax.Array | None]] = []
    if cfg.use_dc:
        for name in ("g2", "g3"):
            trunk = params[name]["trunk"]
            kernel = trunk["conv_kernel"]
            parts.append((f"{name}_det", kernel[:, :, DET_HALF * c:(DET_HALF + 1) * c], trunk["conv_bias"]))
            parts.append((f"{name}_trk", kernel[:, :, TRK_HALF * c:(TRK_HALF + 1) * c], None))
    if cfg.use_ti:
        parts.append(("g4", params["g4"]["conv_kernel"], params["g4"]["conv_bias"]))
    return parts


def fold_encoder(params: dict, cfg: ModelConfig) -> dict:
    """The folded encoder {"w": [H1 + C S S, J K] (or [C S S, J K] in mode "3d"), "b": [J K]} of
    ``params`` (see the section comment). Computed once per model (``LearnedModel.tracking_params``)."""
    parts = _projection_parts(params, cfg)
    k = cfg.conv_channels
    # kernel [S, S, C, K] -> rows in F's flattening order (c, h, w), the order of G1's reshape
    flat = jnp.concatenate([jnp.zeros((math.prod(cfg.f3d_shape), 0), jnp.float32)]
                           + [jnp.moveaxis(kern, 2, 0).reshape(-1, k) for _, kern, _ in parts], axis=-1)
    bias = jnp.concatenate([jnp.zeros(0, flat.dtype)]
                           + [jnp.zeros(k, flat.dtype) if b is None else b for _, _, b in parts])
    if cfg.mode == "3d":
        return {"w": flat, "b": bias}
    out = params["g1"]["out"]
    return {"w": jnp.concatenate([out["kernel"] @ flat, flat], axis=0), "b": bias + out["bias"] @ flat}


def _dense(p: dict, x: jax.Array) -> jax.Array:
    return x @ p["kernel"] + p["bias"]


def encode_folded(
    params: dict, cfg: ModelConfig, f3d: jax.Array, f2d: jax.Array, score: jax.Array | None = None
) -> DetectionEncoding:
    """:func:`encode_detections` with the folded encoder ``params[ENCODER]`` (one GEMM per call).

    Shapes: f3d [N, C, S, S], f2d [N, F], score [N] -> DetectionEncoding [N].
    """
    enc = params[ENCODER]
    lead = f3d.shape[:-3]
    x = f3d.reshape(*lead, -1)
    if cfg.mode == "2d3d":
        h = nn.relu(_dense(params["g1"]["hidden"], f2d))
        x = jnp.concatenate([h, x], axis=-1)
    proj = x @ enc["w"] + enc["b"]  # [N, J K]
    k = cfg.conv_channels
    names = [name for name, _, _ in _projection_parts(params, cfg)]
    rows = {name: proj[..., j * k:(j + 1) * k] for j, name in enumerate(names)}
    empty = jnp.zeros((*lead, 0), proj.dtype)
    init_logit = jnp.zeros(lead, proj.dtype)
    if cfg.use_ti:
        g4 = params["g4"]
        hid = nn.relu(rows["g4"])
        if cfg.g4_score:
            hid = jnp.concatenate([hid, jnp.asarray(score, hid.dtype)[..., None]], axis=-1)
        init_logit = _dense(g4["out"], nn.relu(_dense(g4["hidden"], hid)))[..., 0]
    return DetectionEncoding(
        g2_det=rows.get("g2_det", empty), g2_trk=rows.get("g2_trk", empty),
        g3_det=rows.get("g3_det", empty), g3_trk=rows.get("g3_trk", empty), init_logit=init_logit,
    )


def tracking_params(params: dict, cfg: ModelConfig) -> dict:
    """``params`` plus the folded encoder: what the learned tracker encodes detections with."""
    return {**params, ENCODER: fold_encoder(params, cfg)}


def encode_for_tracking(
    params: dict, cfg: ModelConfig, f3d: jax.Array, f2d: jax.Array, score: jax.Array | None = None
) -> DetectionEncoding:
    """The tracker's per-detection encoding: folded when ``params`` holds the folded encoder
    (:func:`tracking_params`), else the modules themselves (:func:`encode_detections`)."""
    if ENCODER in params:
        return encode_folded(params, cfg, f3d, f2d, score)
    return encode_detections(params, cfg, f3d, f2d, score)
