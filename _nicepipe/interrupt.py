"""Ctrl-C that is never lost.

Python raises ``KeyboardInterrupt`` wherever the main thread happens to be when SIGINT arrives,
and where that is a weakref callback or a ``__del__`` (h5py and the decode thread pool run many),
it prints "Exception ignored in ..." and carries on: measured on a 200-frame ingest, 5 of 8
Ctrl-C's were lost that way and the ingest finished with status 0. The CLI's handler therefore
also records the signal, and every progress-bar step (the loop of every long command) raises
it again if it was swallowed. Inside :func:`deferred` the signal is only recorded, and raised
when the block ends: a temporary file is never made without its name being kept.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator

_PENDING = False
_INSTALLED = False
_DEFERRING = 0  # how many deferred() blocks are open
_SIGNALS = 0  # how many signals arrived in this process


def _on_sigint(signum: int, frame: object) -> None:
    global _PENDING, _SIGNALS
    _PENDING = True
    _SIGNALS += 1
    if not _DEFERRING:
        raise KeyboardInterrupt


def install() -> None:
    """Route SIGINT and SIGTERM through the recording handler (the CLI's entry point calls this), and keep
    the swallowed interrupt's "Exception ignored" traceback off the terminal: the next progress
    step reports it as the one line "nicepipe: interrupted"."""
    global _INSTALLED
    _route()
    if _INSTALLED:  # main() may run several times in one process (tests): wrap the hook once
        return
    _INSTALLED = True
    default = sys.unraisablehook

    def hook(unraisable: "sys.UnraisableHookArgs") -> None:
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            default(unraisable)

    sys.unraisablehook = hook


def reclaim() -> None:
    """Route SIGINT and SIGTERM through the recording handler again after a library replaced them
    (``ray.init`` installs its own SIGTERM handler, which dumps every thread's stack); only where
    :func:`install` ran."""
    if _INSTALLED:
        _route()


def _route() -> None:
    signal.signal(signal.SIGINT, _on_sigint)
    # a kill (SIGTERM, as from a job scheduler) stops the same way, so half-written outputs are
    # removed rather than left under their temporary names
    signal.signal(signal.SIGTERM, _on_sigint)


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C was pressed, whether or not it was swallowed."""
    if _PENDING:
        raise KeyboardInterrupt


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold off Ctrl-C (and SIGTERM) for a few statements that must run together, such as creating
    a file and recording its name; a signal that arrives meanwhile is raised when the block ends."""
    global _DEFERRING
    before = _SIGNALS
    _DEFERRING += 1
    try:
        yield
    finally:
        _DEFERRING -= 1
    if _SIGNALS != before and not _DEFERRING:
        raise KeyboardInterrupt
