"""Input errors and the one-clean-message behaviour of the command-line entry points."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any


class InputError(ValueError):
    """Bad user input (file, field, token or line named in the message).

    Entry points turn it into one line on stderr and exit code 2, never a traceback.
    """


def clean_exit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a Hydra task function: InputError/FileNotFoundError -> one message, exit 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (InputError, FileNotFoundError, PermissionError, IsADirectoryError) as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)

    return wrapper
