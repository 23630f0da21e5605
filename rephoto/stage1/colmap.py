"""pycolmap, imported so that it leaves Python's SIGTERM handling alone.

pycolmap's glog installs a failure-signal handler on import that takes SIGTERM too: it prints a C stack
and kills the interpreter, so no ``finally`` runs (a patrol would not land its drone nor stop its vehicle
process). The handler the process had before the import is put back. Import pycolmap from here.
"""

from __future__ import annotations

import signal
import threading

_before = signal.getsignal(signal.SIGTERM)
import pycolmap  # noqa: E402

if _before is not None and threading.current_thread() is threading.main_thread():
    signal.signal(signal.SIGTERM, _before)

__all__ = ["pycolmap"]
