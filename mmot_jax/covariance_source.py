"""The covariances of a run, from its ``covariance`` group: a preset, a file, the PT-2020 estimate or
the maximum-likelihood fit on the dataset's training split.

Estimates and fits only ever see the dataset's training split, never the tracked split.
"""

from __future__ import annotations

import dataclasses
import warnings

from mmot_jax import covariance, covariance_learn, datasets, derived_cache
from mmot_jax import settings as st
from mmot_jax.errors import InputError


def estimate_on(
    train: datasets.Dataset, settings: st.EstimateCovariance, has_velocity: bool
) -> covariance.Covariances:
    """PT-2020 estimation on a loaded training split."""
    with warnings.catch_warnings():
        # fallbacks are reported in summary.json / the written file; one warning line is enough
        warnings.simplefilter("ignore", UserWarning)
        return covariance.estimate(train.dets, train.gts, train.metas, train.classes, has_velocity, settings,
                                   source=f"estimated on {train.name} {train.split}")


def as_mapping(settings: st.PresetCovariance) -> dict:
    """A preset's settings in the plain layout :func:`mmot_jax.covariance.preset` reads."""
    return dataclasses.asdict(settings)


def training_split(
    data: st.DataSettings, classes: tuple[str, ...] | None, what: str
) -> datasets.Dataset | None:
    """The dataset's training split (None: it has none), checked to have the tracked ``classes``."""
    train = datasets.load_data(data, train=True)
    if train is not None and classes is not None and tuple(train.classes) != tuple(classes):
        raise InputError(f"{what}: training split classes {train.classes} differ from the tracked classes "
                         f"{classes}")
    return train


def resolve(
    settings: st.CovarianceSettings, data: st.DataSettings, classes: tuple[str, ...]
) -> tuple[covariance.Covariances, dict]:
    """Covariances for the tracked dataset from the ``covariance`` group.

    A preset builds them from the group itself, a file loads ``path``, an estimate estimates on the
    dataset's training split (without one it falls back to the estimate's ``fallback`` preset and says
    so), a learned fit maximises the training split's likelihood (:mod:`mmot_jax.covariance_learn`).

    Returns:
      (Covariances in ``classes`` order, info dict for summary.json).
    """
    if isinstance(settings, st.PresetCovariance):
        cov = covariance.preset(as_mapping(settings), classes, where=f"covariance preset {settings.name}")
        return cov, {"source": f"preset {settings.name}"}
    if isinstance(settings, st.FileCovariance):
        cov = covariance.load_file(settings.path, classes)
        return cov, {"source": cov.source}
    if isinstance(settings, st.EstimateCovariance):
        inputs = datasets.train_inputs(data)
        name = None if inputs is None else derived_cache.key(("estimate", settings, data, classes), inputs)
        cached = None if name is None else derived_cache.load("covariance", name)
        if cached is not None:
            cov, info = cached
            return cov, {**info, "cached": True}
        cov, info = _estimate(settings, data, classes)
        if name is not None:
            derived_cache.save("covariance", name, (cov, info))
        return cov, info
    if not isinstance(settings, st.LearnedCovariance):
        raise InputError(f"covariance: unknown source {settings!r}")
    train = training_split(data, classes, f"covariance={settings.source}")
    if train is None:
        raise InputError("covariance=learned needs a training split (data.train_detections / data.train_gt)")
    return covariance_learn.fit_on(train, settings, data.has_velocity)


def _estimate(settings: st.EstimateCovariance, data: st.DataSettings, classes: tuple[str, ...]):
    """The PT-2020 estimate on the training split, or the fallback preset without one."""
    train = training_split(data, classes, f"covariance={settings.source}")
    if train is None:
        if settings.fallback is None:
            raise InputError("covariance=estimate: the dataset has no training split and no fallback preset")
        fallback = settings.fallback
        cov = covariance.preset(as_mapping(fallback), classes, where=f"covariance preset {fallback.name}")
        reason = "no training split given (data.train_detections / data.train_gt)"
        return cov, {"source": f"preset {fallback.name}", "fallback": reason}
    cov = estimate_on(train, settings, data.has_velocity)
    info = {
        "source": cov.source,
        "train_scenes": [m.name for m in train.metas],
        "p0_velocity": settings.p0_velocity,
        "yaw_residual": settings.yaw_residual,
        "counts": cov.counts,
        "fallbacks": list(cov.fallbacks),
        "absent_classes": list(cov.absent),
    }
    return cov, info
