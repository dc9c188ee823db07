"""What the commands print: their own progress and results, not the libraries' start-up chatter."""

from __future__ import annotations

import logging

# Loggers whose INFO lines carry nothing for a user of the commands: jax's backend probe ("Unable to
# initialize backend 'tpu'" on every CPU machine, logged at INFO, which Hydra's job logging prints),
# and orbax's per-save / per-restore INFO lines (through absl).
QUIET_LOGGERS = ("jax._src.xla_bridge", "absl", "orbax")


def quiet_library_logs(level: int = logging.WARNING) -> None:
    """Raise the level of the libraries' chatty loggers (call once at the start of a command)."""
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(level)
