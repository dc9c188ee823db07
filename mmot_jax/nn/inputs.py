"""Per-detection feature inputs of a loaded split, and how to expand them to (F3D, F2D) inside jit.

Per dataset (:mod:`mmot_jax.settings`):

- world: the split's ``features.npz`` latents, expanded by ``SyntheticFeatureSource`` inside jit.
- nuscenes_json: ``data.features`` / ``data.train_features`` (.npz, the documented layout of
  :mod:`mmot_jax.data.features`: synthetic latents or real features extracted from a detector).
- kitti: geometric + RRC-agreement descriptors (:mod:`mmot_jax.nn.descriptors`) — NOT the paper's
  deep features.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from mmot_jax import settings as st
from mmot_jax.data import features, world
from mmot_jax.errors import InputError
from mmot_jax.nn import descriptors
from mmot_jax.nn import modules as mod
from mmot_jax.nn.train import RawFeatures, SourceFeatures

SIZE_KEYS = ("f3d_channels", "f3d_size", "f2d_dim")


@dataclasses.dataclass
class FeatureInputs:
    """Per-detection inputs of a split and how to expand them to (F3D, F2D) inside jit."""

    latents: dict  # {key: [S, T, N, ...] np.ndarray} aligned with the padded Detections
    feature_fn: Any  # static hashable (feature_params, rows) -> (F3D, F2D)
    feature_params: Any  # traced pytree (e.g. a SyntheticFeatureSource) or None
    f3d_shape: tuple[int, int, int]
    f2d_dim: int
    description: str

    @property
    def sizes(self) -> tuple[int, int, int]:
        """(C, S, F): F3D channels and map size, F2D width."""
        return (self.f3d_shape[0], self.f3d_shape[1], self.f2d_dim)


def feature_inputs(data: st.DataSettings, ds: Any, split: str, train: bool) -> FeatureInputs:
    """The feature inputs of a loaded ``mmot_jax.datasets.Dataset``.

    Args:
      data: the dataset's settings.
      ds: the loaded split (dets [S, T, N, ...], metas).
      split: split name (world: which cached split).
      train: whether ``ds`` is the training split (nuscenes_json: ``data.train_features``).
    """
    if isinstance(data, st.KittiData):
        return FeatureInputs(
            latents=descriptors.kitti_latents(data.root, ds), feature_fn=RawFeatures(), feature_params=None,
            f3d_shape=(descriptors.D3, 1, 1), f2d_dim=descriptors.D2, description=descriptors.DESCRIPTION,
        )
    if isinstance(data, st.WorldData):
        path = world.ensure_split(data, split)["features"]
    else:
        key = "train_features" if train else "features"
        path = getattr(data, key)
        if not path:
            raise InputError(f"data.{key}: the learned modules need a per-detection features .npz")
    num_t, n = np.asarray(ds.dets.box).shape[1:3]
    source, latents = features.load_inputs(path, ds.metas, num_t, n)
    return FeatureInputs(
        latents=latents,
        feature_fn=SourceFeatures(),
        feature_params=source,
        f3d_shape=tuple(int(v) for v in source.f3d_shape),
        f2d_dim=int(source.f2d_dim),
        description=f"{type(source).__name__} from {path}",
    )


def model_config(model: st.LearnedModel, feats: FeatureInputs) -> mod.ModelConfig:
    """ModelConfig of the ``model`` settings; feature sizes left null follow the data's features."""
    sizes = dict(zip(SIZE_KEYS, feats.sizes, strict=True))
    for key, size in sizes.items():
        value = getattr(model, key)
        if value is not None and int(value) != size:
            raise InputError(f"model.{key}={value} differs from the data's features ({size})")
    names = [f.name for f in dataclasses.fields(mod.ModelConfig) if f.name not in sizes]
    kwargs = {name: getattr(model, name) for name in names}
    try:
        return mod.ModelConfig(**kwargs, **sizes)
    except ValueError as err:
        raise InputError(f"model: {err}") from None
