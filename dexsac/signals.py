"""Signal handlers set for a block and put back after it."""

from __future__ import annotations

import contextlib
import signal
import threading


@contextlib.contextmanager
def handlers(new: dict):
    """Set `new` ({signal: handler}) for the block, then restore what was there before.

    Python sets handlers only from the main thread; elsewhere the block runs with the signals unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s, handler in new.items()}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)  # None: a handler set outside Python
