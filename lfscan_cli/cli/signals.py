"""The one way commands take over SIGINT/SIGTERM: install a handler for a block, restore it after.

    with on_signals(handler):                  # Ctrl-C and SIGTERM call handler(signum)
    with sigterm_as_interrupt():               # SIGTERM behaves as Ctrl-C (KeyboardInterrupt)

Signals can only be handled on the main thread; elsewhere (a test runner's worker thread) both
context managers install nothing and the block runs as it is.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any


@contextmanager
def on_signals(
    handler: Callable[[int], None], signums: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)
) -> Iterator[bool]:
    """Call handler(signum) on these signals inside the block; yields False when nothing was installed."""
    if threading.current_thread() is not threading.main_thread():
        yield False
        return

    def on_signal(signum: int, frame: Any) -> None:  # noqa: ARG001 - the signal module's signature
        handler(signum)

    previous = {s: signal.signal(s, on_signal) for s in signums}
    try:
        yield True
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


def _interrupt(signum: int) -> None:
    raise KeyboardInterrupt


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (kill, a process manager) raises KeyboardInterrupt, so it stops as cleanly as Ctrl-C."""
    with on_signals(_interrupt, (signal.SIGTERM,)):
        yield
