"""The one signal-handling helper: Ctrl-C and SIGTERM as a stop request, not a kill.

`stop_on_signals()` yields a `threading.Event` that SIGINT and SIGTERM set (the work notices it,
stops safely, and the command exits 130); `on_signal(count)` is told each time (count 1, 2, ...),
e.g. to print what happens now. `signals_as_interrupt()` turns SIGTERM into KeyboardInterrupt, for
work that is cut short by Ctrl-C anyway. Outside the main thread both do nothing (Python delivers
signals to the main thread only). The previous handlers are restored on exit.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any


@contextmanager
def stop_on_signals(
    on_signal: Callable[[int], None] | None = None,
    signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM),
) -> Iterator[threading.Event]:
    """Yield an Event set by the first of `signals`; later ones only call `on_signal` again."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    count = 0

    def handler(signum: int, frame: Any) -> None:
        nonlocal count
        count += 1
        stop.set()
        if on_signal is not None:
            try:
                on_signal(count)
            except Exception:  # noqa: BLE001 - a message hook must not break the safe stop
                pass

    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def signals_as_interrupt(signals: tuple[int, ...] = (signal.SIGTERM,)) -> Iterator[None]:
    """Inside the block, `signals` raise KeyboardInterrupt (so `finally` blocks close logs) instead of killing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
