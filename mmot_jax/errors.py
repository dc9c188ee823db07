"""Input errors and the one-clean-message behaviour of the command-line entry points.

Exit codes: 2 for bad input (an :class:`InputError`, a missing file, or a Hydra config-composition
error such as an unknown key, a wrong type or an unknown group option, with Hydra's own message),
130 for Ctrl-C, and whatever the interpreter gives a genuine bug (1, with its traceback).

Every entry point in ``experiments/`` reads::

    @hydra.main(...)
    @clean_exit
    def main(cfg): ...

    if __name__ == "__main__":
        run(main)
"""

from __future__ import annotations

import functools
import gc
import logging
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mmot_jax import io as mio

INPUT_ERROR_EXIT = 2
INTERRUPT_EXIT = 128 + signal.SIGINT  # 130, the shell's code for a process stopped by Ctrl-C
HYDRA_ERROR_EXIT = 1  # what Hydra exits with after printing a config-composition error
# While a Ctrl-C waits for a native library call to return, the handler looks again this often.
INTERRUPT_POLL_S = 0.05
INTERRUPT_RETRY_S = 1.0  # a raised KeyboardInterrupt that no entry point caught is raised again
ENTRY_POINT_DIR = Path(__file__).resolve().parents[1] / "experiments"
# Ctrl-C is held back while the main thread traces, lowers or compiles (a KeyboardInterrupt raised
# inside an XLA compilation crashed the process with a segfault in 2 of 5 tries), runs jaxlib's own
# Python, or reads / writes a checkpoint (one raised inside orbax leaves its asyncio loops
# half-closed), or composes a config (a KeyboardInterrupt inside OmegaConf can leave a node half
# built: the ablation then failed with an AttributeError from Hydra, exit 1, in 2 of 6 tries): frames
# of these packages and of these JAX modules. The rest of JAX (dispatching a compiled call, waiting
# for its result) is interrupted as usual, so Ctrl-C stays prompt.
DEFERRING_PACKAGES = ("jaxlib", "orbax", "tensorstore", "omegaconf")
DEFERRING_MODULES = (
    "jax._src.pjit",  # jit's trace -> lower -> compile on a cache miss
    "jax._src.stages",  # .lower() / .compile()
    "jax._src.interpreters.pxla",
    "jax._src.interpreters.mlir",
    "jax._src.compiler",
)


class InputError(ValueError):
    """Bad user input (file, field, token or line named in the message).

    Entry points turn it into one line on stderr and exit code 2, never a traceback.
    """


INPUT_ERRORS = (InputError, FileNotFoundError, PermissionError, IsADirectoryError)

_task_started = False  # set once the Hydra task function runs: a later exit 1 is not a config error


def interrupt_message(written: list[Path]) -> str:
    """The one line printed on Ctrl-C: which results are complete, or that nothing was written.

    Args:
      written: files completed (atomically) since the command started, in order.
    """
    if not written:
        return "interrupted; nothing written"
    folder = Path(os.path.commonpath([str(p.parent) for p in written]))
    last = written[-1].relative_to(folder)
    return f"interrupted; partial results in {folder} are complete up to {last} ({len(written)} written)"


def clean_exit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a Hydra task function: input errors -> one message, exit 2; Ctrl-C -> one line, exit 130."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        global _task_started
        _task_started = True
        start = mio.written_count()
        try:
            return fn(*args, **kwargs)
        except INPUT_ERRORS as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(INPUT_ERROR_EXIT)
        except KeyboardInterrupt:
            _acknowledge_interrupt()
            print(interrupt_message(mio.written_since(start)), file=sys.stderr)
            sys.exit(INTERRUPT_EXIT)

    return wrapper


# ---------------------------------------------------------------------------------------------
# Ctrl-C deferred out of native code


class _DeferredInterrupt:
    """A SIGINT handler that raises KeyboardInterrupt only outside JAX compilation and checkpoint I/O.

    Python runs a signal handler between two bytecodes of the main thread; if that thread is inside
    deferring code (tracing, lowering, waiting on a compile or a checkpoint, writing a result), the interrupt
    is held and re-checked every ``INTERRUPT_POLL_S`` by a SIGALRM timer until the stack has left them.
    It is raised again every ``INTERRUPT_RETRY_S`` until an entry point has caught it
    (:func:`_acknowledge_interrupt`): a KeyboardInterrupt raised inside a garbage-collector callback or
    a ``__del__`` is printed as "Exception ignored" and lost, and the run would go on. A second Ctrl-C
    ends the process at once (exit 130, the same one line).
    """

    def __init__(self) -> None:
        self.requested = False
        self.written_start = mio.written_count()
        self.previous: dict[int, Any] = {}

    def install(self) -> None:
        global _active
        if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
            return  # started with Ctrl-C ignored (a background job of a shell): keep it so
        self.previous = {
            signal.SIGINT: signal.signal(signal.SIGINT, self.on_sigint),
            signal.SIGALRM: signal.signal(signal.SIGALRM, self.on_alarm),
        }
        _active = self

    def uninstall(self, sigint: Any = None) -> None:
        """Restore the previous handlers (``sigint`` given: install that for SIGINT instead)."""
        global _active
        if not self.previous:
            return
        signal.setitimer(signal.ITIMER_REAL, 0)
        for sig, handler in self.previous.items():
            signal.signal(sig, sigint if sig == signal.SIGINT and sigint is not None else handler)
        _active = None

    def acknowledge(self) -> None:
        self.requested = False
        signal.setitimer(signal.ITIMER_REAL, 0)

    @staticmethod
    def _deferring_code() -> tuple[tuple[str, ...], frozenset[str]]:
        """(package folders, module files) of the deferring code imported so far (a module not
        imported yet has no frame on the stack)."""
        dirs, files = [], set()
        for name in DEFERRING_PACKAGES:  # orbax is a namespace package: no __file__, a __path__
            dirs += [os.path.join(p, "") for p in getattr(sys.modules.get(name), "__path__", [])]
        for name in DEFERRING_MODULES:
            path = getattr(sys.modules.get(name), "__file__", None)
            if path:
                files.add(path)
        return tuple(dirs), frozenset(files)

    def must_wait(self, frame: Any) -> bool:
        """Whether a result is being written (``mmot_jax.io.uninterruptible``) or any frame of the main
        thread's stack runs deferring code (``DEFERRING_PACKAGES``, ``DEFERRING_MODULES``)."""
        if mio.in_uninterruptible():
            return True
        dirs, files = self._deferring_code()
        # A KeyboardInterrupt raised inside a garbage-collector callback (JAX registers one) is printed
        # as "Exception ignored in: ... Traceback" and lost: wait until the callback has returned.
        gc_callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks}
        while frame is not None:
            name = frame.f_code.co_filename
            if name in files or (dirs and name.startswith(dirs)) or frame.f_code in gc_callbacks:
                return True
            frame = frame.f_back
        return False

    def _deliver(self, frame: Any) -> None:
        if self.must_wait(frame):
            signal.setitimer(signal.ITIMER_REAL, INTERRUPT_POLL_S)
            return
        signal.setitimer(signal.ITIMER_REAL, INTERRUPT_RETRY_S)
        raise KeyboardInterrupt

    def on_sigint(self, signum: int, frame: Any) -> None:
        if self.requested:
            print(interrupt_message(mio.written_since(self.written_start)), file=sys.stderr, flush=True)
            _hard_exit(INTERRUPT_EXIT)
        self.requested = True
        self._deliver(frame)

    def on_alarm(self, signum: int, frame: Any) -> None:
        if self.requested:
            self._deliver(frame)


_active: _DeferredInterrupt | None = None


def _acknowledge_interrupt() -> None:
    """The KeyboardInterrupt reached an entry point: stop raising it again."""
    if _active is not None:
        _active.acknowledge()


def _exit_on_sigint(signum: int, frame: Any) -> None:
    print(interrupt_message([]), file=sys.stderr, flush=True)
    _hard_exit(INTERRUPT_EXIT)


def guard_imports() -> None:
    """Ctrl-C while an entry point of ``experiments/`` is still importing: one line, exit 130.

    Importing JAX takes seconds; a KeyboardInterrupt raised there prints a long traceback, or is lost
    in one of JAX's garbage-collector callbacks and the run goes on. Nothing is written yet, so the
    process just ends. Only for a ``__main__`` that is a script in ``experiments/`` and only while the
    interpreter's own handler is installed; :func:`run` replaces it with the deferring handler.
    """
    main = sys.modules.get("__main__")
    script = getattr(main, "__file__", None)
    if script is None or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return
    if Path(script).resolve().parent != ENTRY_POINT_DIR:
        return
    signal.signal(signal.SIGINT, _exit_on_sigint)


def _hard_exit(code: int) -> None:
    """Flush what Python buffers (streams, log files) and leave without interpreter finalisation.

    Used after Ctrl-C: tearing down XLA's thread pools and orbax's event loops during finalisation,
    with a computation abandoned, is what crashes; every result file is already complete (atomic).
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    logging.shutdown()
    os._exit(code)


def run(main: Callable[[], Any]) -> None:
    """Run a ``@hydra.main`` entry point with the exit codes of this module.

    Hydra prints a config-composition error (unknown key, wrong type, unknown group option) and exits
    1 before the task function starts; that exit becomes 2 with Hydra's message kept. An exit 1 after
    the task started is a genuine failure and keeps its code. Ctrl-C is deferred out of JAX/orbax code
    (see ``_DeferredInterrupt``) and ends with one line and exit 130.
    """
    global _task_started
    _task_started = False
    handler = _DeferredInterrupt()
    handler.install()
    code: Any = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code
    except KeyboardInterrupt:  # before the task started (config composition) or after it returned
        _acknowledge_interrupt()
        print(interrupt_message(mio.written_since(handler.written_start)), file=sys.stderr)
        code = INTERRUPT_EXIT
    finally:
        # The command is over (every result is written) and the process only exits from here on.
        # Interpreter finalisation, which tears down XLA, still takes a moment; a Python-level handler
        # cannot cover it (finalisation resets every Python SIGINT handler to the default action, so
        # a Ctrl-C there ended the process by the signal: exit -2, no line). An ignored signal stays
        # ignored: the process ends with the command's own outcome. (Hence run() must be the last
        # thing a process does; it always exits.)
        handler.uninstall(sigint=signal.SIG_IGN)
    if code == HYDRA_ERROR_EXIT and not _task_started:
        code = INPUT_ERROR_EXIT
    if code == INTERRUPT_EXIT:
        _hard_exit(code)
    sys.exit(code)


guard_imports()  # at import: mmot_jax/__init__.py imports this module before JAX
