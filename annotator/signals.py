"""Our SIGTERM handling, kept against native libraries that install their own: importing pycolmap installs
glog's failure handler (a native stack dump, exit 143, the temporaries left behind), and ``ray.init`` one that
exits at once. The command line's handler (``atomic.terminate``: clean up, then exit 143 with one line) is put
back after each."""

from __future__ import annotations

import contextlib
import signal
import threading

from annotator.io import atomic


@contextlib.contextmanager
def kept_sigterm():
    """Put back the SIGTERM handler the block started with, once it ends (in the main thread, where handlers
    live; elsewhere this does nothing)."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


# glog's level for COLMAP's log lines unless asked for (--verbose): its ERROR lines too ("Failed to create any sparse
# model" on a few photographs) are hidden, because every failure it logs reaches the user in the tool's own words
COLMAP_QUIET_LOG_LEVEL = 3


def import_pycolmap():
    """``pycolmap``, imported without giving it SIGTERM (a SIGTERM during a native call is handled when the call
    returns)."""
    with kept_sigterm():
        import pycolmap
    return pycolmap


class Deferred:
    """Ctrl-C and SIGTERM noted instead of raised, for a loop that waits in native code that an exception raised
    inside breaks (``ray.wait`` turns it into a SystemError); the loop calls :meth:`check` between its waits,
    which raises what came (KeyboardInterrupt, or ``Terminated`` with the termination recorded)."""

    def __init__(self):
        self.caught: int | None = None
        self.previous: dict = {}

    def __enter__(self) -> "Deferred":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._note)
        return self

    def _note(self, signum, frame) -> None:
        self.caught = self.caught or signum

    def check(self) -> None:
        if self.caught == signal.SIGTERM:
            atomic.terminate()
        if self.caught == signal.SIGINT:
            raise KeyboardInterrupt()

    def __exit__(self, *exc) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
