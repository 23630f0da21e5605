"""Advisory file locks between processes (``fcntl.flock``): the kernel drops them when a process dies."""

from __future__ import annotations

import contextlib
import fcntl
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO


@contextlib.contextmanager
def exclusive_lock(path: Path, timeout_s: float, busy: Callable[[IO[str]], Exception],
                   poll_s: float = 0.1) -> Iterator[IO[str]]:
    """Hold an exclusive lock on ``path`` (created if missing); yields the open file (read/write).

    Waits up to ``timeout_s``, then raises ``busy(file)`` (the file lets it read what the holder wrote).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise busy(f) from None
                time.sleep(poll_s)
        try:
            yield f
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
