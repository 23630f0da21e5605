"""A ``Localizer`` in its own process, so that SIFT extraction does not stall the caller's threads.

pycolmap holds the GIL while it extracts features (≈0.3–1 s per query), which delays every other
thread of the calling process, the drone client's heartbeat among them. ``LocalizerProcess`` runs the
same ``Localizer`` in a spawned worker: the map loads once there, each ``localize(rgb, K)`` is one
request over a pipe, and the caller's threads keep running meanwhile.

Same API and errors as ``Localizer``: ``LocalizationFailed`` and ``InputFileError`` raised in the
worker are raised again in the caller. Every wait has a timeout. A call that runs past
``call_timeout_s`` kills the worker, starts a fresh one (bounded by ``start_timeout_s``) and raises
``LocalizationTimeout``, a ``LocalizationFailed``: callers count it as one failed localization of that
image and the next call is served by the new worker. A worker that dies during a call (killed, out of
memory, a crash in native code) is replaced the same way, up to ``max_restarts`` times, and that call
raises ``LocalizerWorkerDied`` (a ``LocalizerWorkerError`` and a ``LocalizationFailed``). A restart
that fails, or one more death, raises ``LocalizerWorkerError`` and the localizer stays closed (create
a new one to go on).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import pickle
import time
import weakref
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.errors import (
    InputFileError,
    LocalizationTimeout,
    LocalizerWorkerDied,
    LocalizerWorkerError,
    RephotoError,
)
from rephoto.geometry import Intrinsics

logger = logging.getLogger(__name__)

_POLL_S = 0.05


def _serve(conn: Connection, version_dir: str, config: Any) -> None:
    """Worker main: load the map, then answer ("localize", rgb, K) requests until ("stop",) or EOF."""
    from rephoto.stage1.features import set_colmap_verbosity
    from rephoto.stage1.localize import Localizer

    set_colmap_verbosity(False)
    try:
        loc = Localizer(Path(version_dir), config)
    except Exception as e:  # every start failure goes back to the caller as its error
        conn.send(("error", _portable(e)))
        return
    conn.send(("ready", {"names": loc.names, "points": loc.points, "poses": loc.poses, "version": loc.version,
                         "version_dir": str(loc.version_dir), "map_intrinsics": loc.map_intrinsics,
                         "config": loc.config}))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] == "stop":
            return
        _, rgb, K = msg
        try:
            conn.send(("ok", loc.localize(rgb, K)))
        except Exception as e:  # sent back and raised again in the caller
            conn.send(("error", _portable(e)))


def _portable(e: BaseException) -> BaseException:
    """``e`` if it pickles, else a RephotoError with its text."""
    try:
        pickle.dumps(e)
        return e
    except Exception:
        return RephotoError(f"{type(e).__name__}: {e}")


def _stop(proc: mp.process.BaseProcess, conn: Connection, timeout_s: float) -> None:
    """Ask the worker to stop, then terminate and kill it if it does not (also run at garbage collection)."""
    with contextlib.suppress(OSError, ValueError):  # the worker may be gone already
        conn.send(("stop",))
    proc.join(timeout_s)
    _kill(proc, conn, timeout_s)


def _kill(proc: mp.process.BaseProcess, conn: Connection, timeout_s: float) -> None:
    """Terminate a worker that is busy (it would not read a stop request), then kill it if it lingers."""
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout_s)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout_s)
    conn.close()


class LocalizerProcess:
    """``Localizer(version_dir, config)`` served by a worker process. Use as a context manager or ``close()``."""

    def __init__(self, map_dir: Path, config: Any = None, *, start_timeout_s: float = 120.0,
                 call_timeout_s: float = 30.0, stop_timeout_s: float = 5.0, max_restarts: int = 3) -> None:
        self.call_timeout_s = call_timeout_s
        self.max_restarts = max_restarts
        self.start_timeout_s = start_timeout_s
        self.restarts = 0
        self._map_dir = Path(map_dir)
        self._config = config
        self._stop_timeout_s = stop_timeout_s
        self._closed_reason: str | None = None
        self._start()

    def _start(self) -> None:
        """Spawn a worker and wait (bounded) for its map; on failure the localizer is closed and it raises."""
        ctx = mp.get_context("spawn")  # never fork: the caller may hold a GL context or threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, str(self._map_dir), self._config),
                                 name="rephoto-localizer", daemon=True)
        self._proc.start()
        child.close()
        self._finalizer = weakref.finalize(self, _stop, self._proc, self._conn, self._stop_timeout_s)
        kind, payload = self._receive(self.start_timeout_s, "starting")
        if kind == "timeout":
            self.close(f"worker did not start within {self.start_timeout_s:g} s")
            raise LocalizerWorkerError(f"localizer worker: starting took more than {self.start_timeout_s:g} s; "
                                       "stopped it")
        if kind == "error":
            self.close(f"failed to start: {payload}")
            raise payload
        self.names: list[str] = payload["names"]
        self.points: np.ndarray = payload["points"]
        self.poses: np.ndarray = payload["poses"]
        self.version: str = payload["version"]
        self.version_dir = Path(payload["version_dir"])
        self.map_intrinsics: Intrinsics = payload["map_intrinsics"]
        self.config = payload["config"]
        logger.info("localizer worker %d: map %s", self._proc.pid, self.version_dir)

    def _restart(self, why: str) -> None:
        """Kill the current worker and start a fresh one; LocalizerWorkerError (and closed) if that fails."""
        self._finalizer.detach()
        _kill(self._proc, self._conn, self._stop_timeout_s)
        self.restarts += 1
        logger.warning("localizer worker %s %s: restarting it (restart %d)", self._proc.pid, why, self.restarts)
        try:
            self._start()
        except LocalizerWorkerError:
            raise
        except Exception as e:  # the map failed to load this time: the worker's own error
            raise LocalizerWorkerError(f"localizer worker could not be restarted after {why}: {e}") from e

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def _receive(self, timeout_s: float, doing: str) -> tuple[str, Any]:
        """The worker's next answer, or ("timeout", None); a dead worker closes it: LocalizerWorkerError."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self._conn.poll(min(_POLL_S, max(deadline - time.monotonic(), 0.0))):
                    return self._conn.recv()
            except (EOFError, OSError) as e:
                code = self._proc.exitcode
                self.close(f"worker died while {doing} (exit code {code})")
                raise LocalizerWorkerError(f"localizer worker died while {doing} (exit code {code})") from e
            if not self._proc.is_alive():
                code = self._proc.exitcode
                self.close(f"worker died while {doing} (exit code {code})")
                raise LocalizerWorkerError(f"localizer worker died while {doing} (exit code {code})")
            if time.monotonic() >= deadline:
                return "timeout", None

    def localize(self, image_rgb: np.ndarray, K: Intrinsics | None = None):
        """``Localizer.localize`` in the worker: a LocalizationResult, or its LocalizationFailed/InputFileError."""
        if self._closed_reason is not None:
            raise LocalizerWorkerError(f"localizer worker is closed ({self._closed_reason})")
        if not (isinstance(image_rgb, np.ndarray) and image_rgb.ndim == 3 and image_rgb.shape[2] == 3
                and image_rgb.dtype == np.uint8):
            raise InputFileError(f"query must be an H×W×3 uint8 RGB array, got {getattr(image_rgb, 'shape', None)}")
        try:
            try:
                self._conn.send(("localize", np.ascontiguousarray(image_rgb), K))
            except (OSError, ValueError) as e:
                self.close("worker pipe broken")
                raise LocalizerWorkerError(f"localizer worker died (exit code {self._proc.exitcode})") from e
            kind, payload = self._receive(self.call_timeout_s, "localizing")
        except LocalizerWorkerError as e:
            self._replace_dead(str(e))
            raise LocalizerWorkerDied(f"{e}; this image failed, a new worker was started") from e
        if kind == "timeout":
            why = f"took more than {self.call_timeout_s:g} s on one image"
            self._restart(why)
            raise LocalizationTimeout(f"localization {why}; the localizer worker was restarted")
        if kind == "error":
            raise payload
        return payload

    def _replace_dead(self, why: str) -> None:
        """A fresh worker after one died (the localizer was closed by it); LocalizerWorkerError when the
        restarts are used up or the new one does not start."""
        if self.restarts >= self.max_restarts:
            raise LocalizerWorkerError(f"{why}; {self.restarts} restarts used up, the localizer stays closed")
        self._closed_reason = None
        self._restart(f"died ({why})")

    def localize_path(self, path: Path, K: Intrinsics | None = None):
        """``localize`` on an image file; errors name the file."""
        from rephoto.stage1.localize import localize_file

        return localize_file(self, path, K)

    def close(self, reason: str = "closed") -> None:
        """Stop the worker (idempotent)."""
        if self._closed_reason is None:
            self._closed_reason = reason
        self._finalizer()

    @property
    def alive(self) -> bool:
        return self._closed_reason is None and self._proc.is_alive()

    def __enter__(self) -> LocalizerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
