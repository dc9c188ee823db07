"""The data-sufficiency guard at tracking time: a learned switch whose module had too few positive
training examples is switched off, with one warning line.

A switch whose module had fewer positive training examples than ``train.min_positive_pairs`` (DC:
G2 + G3) or ``train.min_positive_births`` (TI: G4) (:func:`mmot_jax.nn.train.data_guard`) is switched
off when tracking, read from the checkpoint's meta; the tracker then uses the baseline rule for it
(both off: the baseline tracker).
"""

from __future__ import annotations

import logging

from mmot_jax.errors import InputError
from mmot_jax.nn import learned_tracker as lt
from mmot_jax.nn import train as train_lib

logger = logging.getLogger(__name__)


def guard_message(guard: dict, use_dc: bool, use_ti: bool, where: str) -> str | None:
    """The one warning line of a data-sufficiency guard that switches something off, else None."""
    reasons = train_lib.guard_reasons(guard, use_dc, use_ti)
    if not reasons:
        return None
    return f"data guard ({where}): {'; '.join(reasons)}; tracking uses the baseline rule instead"


def checkpoint_guard(model: lt.LearnedModel) -> dict:
    """The data-sufficiency guard of a loaded checkpoint (:func:`mmot_jax.nn.train.data_guard`).

    Recomputed from the counts and thresholds in the checkpoint meta (``data_stats``, ``train``), so
    checkpoints written before the guard existed get it too (the thresholds' defaults then apply).
    """
    _, train_cfg = train_lib.configs_from_meta(model.meta, "model.checkpoint")
    stats = model.meta.get("data_stats") or {}
    if "pairs_pos" not in stats or "init_pos" not in stats:
        raise InputError("model.checkpoint: checkpoint meta lacks the training counts (data_stats)")
    return train_lib.data_guard(stats, train_cfg)


def apply_data_guard(model: lt.LearnedModel, where: str = "model.checkpoint") -> tuple[lt.LearnedModel, dict]:
    """Switch off the learned switches the checkpoint had too few positive examples for.

    Logs one warning line when a requested switch is switched off.

    Args:
      model: a loaded model with the requested switches (``with_switches``).
      where: names the model in the warning (checkpoint path, ablation row).
    Returns:
      (the model with the usable switches, the guard record: the guard's counts and thresholds plus
      ``requested`` and ``used`` {"use_dc", "use_ti"} and ``warning`` (the line, or None)).
    """
    guard = checkpoint_guard(model)
    requested = {"use_dc": bool(model.cfg.use_dc), "use_ti": bool(model.cfg.use_ti)}
    used = {k: v and guard[k] for k, v in requested.items()}
    message = guard_message(guard, requested["use_dc"], requested["use_ti"], where)
    if message:
        logger.warning(message)
        model = model.with_switches(used["use_dc"], used["use_ti"])
    return model, {**guard, "requested": requested, "used": used, "warning": message}


def uses_learned_modules(model: lt.LearnedModel) -> bool:
    """Whether any learned switch is on (both off: the baseline tracker runs instead)."""
    return bool(model.cfg.use_dc or model.cfg.use_ti)
