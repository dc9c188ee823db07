"""What the commands print: their own progress and results, not the libraries' start-up chatter."""

from __future__ import annotations

import logging
from typing import Any

from mmot_jax import compile_cache

# Loggers whose INFO lines carry nothing for a user of the commands: jax's backend probe ("Unable to
# initialize backend 'tpu'" on every CPU machine, logged at INFO, which Hydra's job logging prints),
# and orbax's per-save / per-restore INFO lines (through absl).
QUIET_LOGGERS = ("jax._src.xla_bridge", "absl", "orbax")
# orbax warns on every read-only restore that it opened the folder read-only, which is what a restore
# for tracking asks for (mmot_jax.nn.checkpoint): not news to a user.
EXPECTED_WARNINGS = ("CheckpointManagerOptions.read_only=True", "Given directory is read only")


class _DropExpected(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(text in message for text in EXPECTED_WARNINGS)


def quiet_library_logs(level: int = logging.WARNING) -> None:
    """Raise the level of the libraries' chatty loggers and drop orbax's expected read-only warnings
    (call once at the start of a command; idempotent)."""
    for name in QUIET_LOGGERS:
        logger = logging.getLogger(name)
        logger.setLevel(level)
        if not any(isinstance(f, _DropExpected) for f in logger.filters):
            logger.addFilter(_DropExpected())


def start_command(cfg: Any) -> None:
    """What every command does first: quiet the libraries' logs and turn on JAX's persistent
    compilation cache at ``cfg.jax_cache`` (null: off)."""
    quiet_library_logs()
    compile_cache.enable(cfg.get("jax_cache"))
