"""Ctrl-C during a run, taken where it is safe.

Python raises ``KeyboardInterrupt`` wherever the main thread happens to be, and some
places do not survive it: an import cut short can leave a module lock held, which
hangs the thread that starts the cluster meanwhile (and the run with it), and an
interrupt raised in a finalizer is printed and dropped, so that the run goes on.
While a run plans and computes, :class:`DeferredInterrupts` therefore only records
SIGINT and raises it at the run's own checkpoints (:meth:`~DeferredInterrupts.check`)
and inside its blocking waits (:meth:`~DeferredInterrupts.waiting`: the cluster
start, the batches), where it takes effect at once as before.
"""

from __future__ import annotations

import contextlib
import signal
import threading


class DeferredInterrupts:
    """A context manager: SIGINT is recorded, and raised at :meth:`check` or inside :meth:`waiting`.

    It does nothing outside the main thread, or where SIGINT has a handler other
    than Python's default (an application's own), which it leaves alone.
    """

    def __init__(self):
        self.pending = False
        self._immediate = 0
        self._previous = None
        self.active = False

    def __enter__(self) -> "DeferredInterrupts":
        if threading.current_thread() is threading.main_thread() \
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._previous = signal.signal(signal.SIGINT, self._handler)
            self.active = True
        return self

    def _handler(self, signum, frame):
        self.pending = True
        if self._immediate:
            raise KeyboardInterrupt

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` if Ctrl-C came since."""
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def waiting(self):
        """A blocking wait that Ctrl-C interrupts at once."""
        self.check()
        self._immediate += 1
        try:
            yield
        finally:
            self._immediate -= 1

    def __exit__(self, *exc) -> None:
        if self.active:
            signal.signal(signal.SIGINT, self._previous)
            self.active = False
