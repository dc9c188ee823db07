"""Per-detection deep features for the learned modules: the ``FeatureSource`` interface.

A feature source turns per-detection *inputs* — padded host arrays aligned with the tracker's
``Detections`` ([S, T, N, ...] or [T, N, ...]) — into the paper's features inside jit:

    F3D [..., C3, K, K]   LiDAR feature (paper: 512 x 3 x 3)
    F2D [..., F2 + cams]  image feature + one-hot of the camera that sees the box (paper: 1024 + 6);
                          all zeros when no camera sees it

Two sources:
- ``SyntheticFeatureSource`` (the generated world): inputs ``latent3d`` [.., L3], ``latent2d`` [.., L2],
  ``camera`` [..] int (-1: no camera). F3D = relu(latent3d @ W3) and F2D = [relu(latent2d @ W2) * seen,
  one_hot(camera)] with W3, W2 fixed Gaussian matrices drawn from ``PRNGKey(seed)``. The latents
  already hold the identity (persistent per object, drifting per class), the range/occlusion nuisance
  and the statistical real-vs-false-positive shift; the projection only lifts them to feature size.
- ``NpzFeatureSource`` (real features a user extracted from a detector): inputs ``f3d`` and ``f2d``
  as stored; ``expand`` returns them unchanged.

Files (keyed by sample token + box index = the position of the box in the detections JSON's
``results[sample_token]`` list):
    sample_tokens [F] str, sample_index [D] int, box_index [D] int, and per detection either
    latent3d [D, L3], latent2d [D, L2], camera [D]  (synthetic; + features.json with the seed/sizes), or
    f3d [D, C3, K, K], f2d [D, F2 + cams]            (real features).

``load_inputs`` aligns a file to the padded order of ``mmot_jax.data.nuscenes.scenes_from_json`` via
``SceneMeta.extra["det_source_index"]`` (the results-list index of every padded slot).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import pytree
from mmot_jax.errors import InputError
from mmot_jax.types import SceneMeta

NO_CAMERA = -1
PROJECTION_STREAM = 4_242  # folded into PRNGKey(seed): the projection never shares the world's draws
SYNTHETIC_KEYS = ("latent3d", "latent2d", "camera")
REAL_KEYS = ("f3d", "f2d")
INDEX_KEYS = ("sample_tokens", "sample_index", "box_index")


@pytree.dataclass
class SyntheticFeatureSource:
    """Fixed seeded projection of compact latents to F3D / F2D (a pytree: pass it into jit)."""

    w3d: jax.Array  # [L3, C3 * K * K]
    w2d: jax.Array  # [L2, F2]
    f3d_shape: tuple[int, int, int] = pytree.field(static=True)  # (C3, K, K)
    cameras: int = pytree.field(static=True, default=6)

    input_keys = SYNTHETIC_KEYS

    @classmethod
    def create(cls, seed: int, dim3d: int, dim2d: int, f3d_channels: int = 512, f3d_spatial: int = 3,
               f2d_dim: int = 1024, cameras: int = 6) -> SyntheticFeatureSource:
        """Draw the projection matrices from ``PRNGKey(seed)`` (same seed, same features)."""
        k3, k2 = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), PROJECTION_STREAM))
        flat = f3d_channels * f3d_spatial * f3d_spatial
        return cls(w3d=jax.random.normal(k3, (dim3d, flat), jnp.float32),
                   w2d=jax.random.normal(k2, (dim2d, f2d_dim), jnp.float32),
                   f3d_shape=(f3d_channels, f3d_spatial, f3d_spatial), cameras=cameras)

    @classmethod
    def from_model_file(cls, path: str | os.PathLike, **sizes: int) -> SyntheticFeatureSource:
        """Build from a split's features.json; ``sizes`` (f3d_channels, f3d_spatial, f2d_dim) override."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: feature model file not found")
        try:
            model = json.loads(path.read_text())
            lat, feat = model["latent"], {**model["features"], **sizes}
            return cls.create(int(model["seed"]), int(lat["dim3d"]), int(lat["dim2d"]),
                              int(feat["f3d_channels"]), int(feat["f3d_spatial"]), int(feat["f2d_dim"]),
                              int(lat["camera_count"]))
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as err:
            raise InputError(f"{path}: not a synthetic feature model ({err!r})") from None

    @property
    def f2d_dim(self) -> int:
        """Length of F2D including the camera one-hot."""
        return self.w2d.shape[1] + self.cameras

    def expand(self, inputs: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
        """F3D [..., C3, K, K] and F2D [..., F2 + cams] from the latents.

        Args:
          inputs: latent3d [..., L3], latent2d [..., L2], camera [...] int (-1: no camera).
        Returns:
          (F3D, F2D) float32; F2D is zero (one-hot included) where no camera sees the box.
        """
        z3 = jnp.asarray(inputs["latent3d"], jnp.float32)
        z2 = jnp.asarray(inputs["latent2d"], jnp.float32)
        camera = jnp.asarray(inputs["camera"], jnp.int32)
        f3d = jax.nn.relu(z3 @ self.w3d).reshape(*z3.shape[:-1], *self.f3d_shape)
        seen = (camera >= 0)[..., None]
        image = jnp.where(seen, jax.nn.relu(z2 @ self.w2d), 0.0)
        f2d = jnp.concatenate([image, jax.nn.one_hot(camera, self.cameras, dtype=jnp.float32)], -1)
        return f3d, f2d


@pytree.dataclass
class NpzFeatureSource:
    """Real features read from a file: ``expand`` is the identity (shapes checked on load)."""

    f3d_shape: tuple[int, int, int] = pytree.field(static=True, default=(512, 3, 3))
    f2d_dim: int = pytree.field(static=True, default=1030)

    input_keys = REAL_KEYS

    def expand(self, inputs: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
        """F3D [..., C3, K, K] and F2D [..., F2D] as stored."""
        return jnp.asarray(inputs["f3d"], jnp.float32), jnp.asarray(inputs["f2d"], jnp.float32)


FeatureSource = SyntheticFeatureSource | NpzFeatureSource


def read_feature_file(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Load and validate a features .npz (synthetic latents or real features).

    Raises:
      InputError naming the file and the array on a missing array or a wrong shape/dtype.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: feature file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (ValueError, OSError) as err:
        raise InputError(f"{path}: not a readable .npz file ({err})") from None
    keys = SYNTHETIC_KEYS if "latent3d" in data else REAL_KEYS
    for k in (*INDEX_KEYS, *keys):
        if k not in data:
            raise InputError(f"{path}: missing array {k!r} (expected {list(INDEX_KEYS) + list(keys)})")
    d = data["sample_index"].shape[0] if data["sample_index"].ndim == 1 else -1
    want_ndim = {"sample_index": 1, "box_index": 1, "camera": 1, "latent3d": 2, "latent2d": 2,
                 "f3d": 4, "f2d": 2}
    if data["sample_tokens"].ndim != 1 or data["sample_tokens"].dtype.kind not in "US":
        raise InputError(f"{path}: array 'sample_tokens' must be a 1-D string array, got "
                         f"{data['sample_tokens'].dtype} {data['sample_tokens'].shape}")
    for k in ("sample_index", "box_index", *keys):
        a = data[k]
        if a.ndim != want_ndim[k] or a.shape[0] != d:
            raise InputError(f"{path}: array {k!r} has shape {a.shape}, expected {want_ndim[k]}-D with "
                             f"{d} rows (one per detection, like 'sample_index')")
    for k in ("sample_index", "box_index", "camera"):
        if k in data and data[k].dtype.kind not in "iu":
            raise InputError(f"{path}: array {k!r} must be integer, got {data[k].dtype}")
    n_tok = data["sample_tokens"].shape[0]
    if d and (data["sample_index"].min() < 0 or data["sample_index"].max() >= n_tok):
        raise InputError(f"{path}: array 'sample_index' out of range [0, {n_tok})")
    return data


def check_source_shapes(source: FeatureSource, data: dict[str, np.ndarray], path: str) -> None:
    """The file's per-detection arrays match what ``source`` expects (InputError otherwise)."""
    if isinstance(source, NpzFeatureSource):
        if tuple(data["f3d"].shape[1:]) != tuple(source.f3d_shape):
            raise InputError(f"{path}: array 'f3d' has per-box shape {tuple(data['f3d'].shape[1:])}, "
                             f"expected {tuple(source.f3d_shape)}")
        if data["f2d"].shape[1] != source.f2d_dim:
            raise InputError(f"{path}: array 'f2d' has per-box length {data['f2d'].shape[1]}, "
                             f"expected {source.f2d_dim}")
    else:
        for k, w in (("latent3d", source.w3d), ("latent2d", source.w2d)):
            if data[k].shape[1] != w.shape[0]:
                raise InputError(f"{path}: array {k!r} has latent size {data[k].shape[1]}, "
                                 f"expected {w.shape[0]} (features.json)")


def align(data: dict[str, np.ndarray], metas: Sequence[SceneMeta], num_frames: int, capacity: int,
          keys: Sequence[str], path: str = "features") -> dict[str, np.ndarray]:
    """Scatter per-detection rows into the padded [S, T, N, ...] order of ``scenes_from_json``.

    Args:
      data: a validated feature file (``read_feature_file``).
      metas: [S] scene metadata from ``scenes_from_json`` (needs extra["det_source_index"] [T_s, N]).
      num_frames, capacity: T and N of the padded ``Detections``.
      keys: arrays to align.
    Returns:
      {key: [S, T, N, ...]} (zeros in padding slots; camera -1).
    Raises:
      InputError when a detection of the tracker has no row in the file (names sample and box index).
    """
    tok_id = {str(t): i for i, t in enumerate(data["sample_tokens"].tolist())}
    n_box = int(max(data["box_index"].max(initial=0), capacity)) + 1
    row_key = data["sample_index"].astype(np.int64) * n_box + data["box_index"].astype(np.int64)
    order = np.argsort(row_key, kind="stable")
    sorted_keys = row_key[order]
    out = {}
    for k in keys:
        fill = NO_CAMERA if k == "camera" else 0
        out[k] = np.full((len(metas), num_frames, capacity, *data[k].shape[1:]), fill, data[k].dtype)
    for s, meta in enumerate(metas):
        src = np.asarray(meta.extra["det_source_index"])
        t_idx, n_idx = np.nonzero(src >= 0)
        if len(t_idx) == 0:
            continue
        missing_tok = [tok for tok in meta.frame_tokens if tok not in tok_id]
        sample = np.array([tok_id.get(tok, -1) for tok in meta.frame_tokens])[t_idx]
        want = sample * n_box + src[t_idx, n_idx]
        pos = np.clip(np.searchsorted(sorted_keys, want), 0, max(len(sorted_keys) - 1, 0))
        bad = (sample < 0) | (len(sorted_keys) == 0) | (sorted_keys[pos] != want)
        if bad.any():
            i = int(np.argmax(bad))
            tok = meta.frame_tokens[t_idx[i]]
            box = src[t_idx[i], n_idx[i]]
            why = "no rows for this sample" if tok in missing_tok else f"no row with box_index {box}"
            raise InputError(f"{path}: scene {meta.name}: sample {tok}: {why}")
        rows = order[pos]
        for k in keys:
            out[k][s, t_idx, n_idx] = data[k][rows]
    return out


def load_inputs(path: str | os.PathLike, metas: Sequence[SceneMeta], num_frames: int, capacity: int,
                model_path: str | os.PathLike | None = None, **sizes: int):
    """Feature source + its padded inputs for a features file, aligned with ``scenes_from_json``.

    Args:
      path: features .npz (synthetic latents or real features).
      metas, num_frames, capacity: from ``scenes_from_json`` (T = dets.box.shape[-3], N = [-2]).
      model_path: features.json of synthetic latents (default: beside ``path``).
      sizes: synthetic expansion sizes (f3d_channels, f3d_spatial, f2d_dim) overriding the file's.
    Returns:
      (source, {key: [S, T, N, ...] np.ndarray}); ``source.expand(inputs)`` gives F3D, F2D inside jit.
    """
    data = read_feature_file(path)
    if "latent3d" in data:
        model = model_path or Path(path).with_suffix(".json")
        source = SyntheticFeatureSource.from_model_file(model, **sizes)
    else:
        source = NpzFeatureSource(f3d_shape=tuple(int(v) for v in data["f3d"].shape[1:]),
                                  f2d_dim=int(data["f2d"].shape[1]))
    check_source_shapes(source, data, str(path))
    return source, align(data, metas, num_frames, capacity, source.input_keys, str(path))
