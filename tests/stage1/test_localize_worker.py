"""The localizer in a worker process: same answers, errors relayed, the caller's threads keep running."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from rephoto.errors import InputFileError, LocalizationFailed, RephotoError
from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer
from rephoto.stage1.localize_worker import LocalizationTimeout, LocalizerProcess, LocalizerWorkerError

from .synthetic import render, site_a, site_b, survey_poses


class _Ticker:
    """A thread that wakes every 5 ms and records the longest gap between its wake-ups."""

    def __init__(self) -> None:
        self.max_gap = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        last = time.perf_counter()
        while not self._stop.wait(0.005):
            now = time.perf_counter()
            self.max_gap = max(self.max_gap, now - last)
            last = now

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)


def _queries(n: int) -> list[np.ndarray]:
    return [render(site_a(), p) for p in survey_poses(6, offset=0.4)[1 : 1 + n]]


def test_worker_gives_the_same_poses_and_keeps_the_callers_threads_running(built_map):
    cfg = LOCALIZE_PRESETS["accurate"]  # the slow extraction: the one that stalls threads in-process
    imgs = _queries(4)  # enough work (> 0.3 s) for a stall to show, on a fast machine too
    loc = Localizer(built_map[0], cfg)
    t0 = time.perf_counter()
    with _Ticker() as in_process:
        local = [loc.localize(im) for im in imgs]
    in_process_s = time.perf_counter() - t0
    with LocalizerProcess(built_map[0], cfg) as worker:
        assert worker.names == loc.names and np.allclose(worker.points, loc.points)
        t0 = time.perf_counter()
        with _Ticker() as in_worker:
            remote = [worker.localize(im) for im in imgs]
        worker_s = time.perf_counter() - t0
        proc = worker._proc
    assert proc.exitcode == 0  # stopped cleanly on close
    for a, b in zip(local, remote, strict=True):
        assert np.allclose(a.pose.R, b.pose.R, atol=1e-9) and np.allclose(a.pose.t, b.pose.t, atol=1e-9)
        assert a.num_inliers == b.num_inliers
    print(f"max thread gap: in-process {in_process.max_gap * 1000:.0f} ms over {in_process_s:.2f} s, "
          f"worker {in_worker.max_gap * 1000:.0f} ms over {worker_s:.2f} s")
    assert worker_s > 0.3  # long enough for a stall to show
    assert in_worker.max_gap < 0.25


def test_worker_relays_errors_and_goes_on(built_map):
    with LocalizerProcess(built_map[0]) as worker:
        with pytest.raises(LocalizationFailed):
            worker.localize(render(site_b(), survey_poses(12)[4]))  # another site
        with pytest.raises(InputFileError, match="different camera"):
            worker.localize(np.zeros((100, 120, 3), np.uint8))
        with pytest.raises(InputFileError, match="uint8"):
            worker.localize(np.zeros((240, 320), np.float32))
        assert worker.localize(_queries(1)[0]).num_inliers >= 30  # still serving
        assert worker.alive


def test_a_call_timeout_fails_that_image_restarts_the_worker_and_the_next_call_works(built_map):
    worker = LocalizerProcess(built_map[0], call_timeout_s=0.05)  # far shorter than one SIFT extraction
    try:
        first_pid = worker.pid
        t0 = time.monotonic()
        with pytest.raises(LocalizationTimeout, match="took more than") as info:
            worker.localize(_queries(1)[0])
        assert isinstance(info.value, LocalizationFailed), "callers count it as one failed localization"
        assert not isinstance(info.value, LocalizerWorkerError), "not a dead localizer"
        assert time.monotonic() - t0 < worker.start_timeout_s
        assert worker.alive and worker.restarts == 1
        assert worker.pid != first_pid
        assert not _pid_alive(first_pid), "the hung worker was killed"
        worker.call_timeout_s = 60.0
        assert worker.localize(_queries(1)[0]).num_inliers >= 30  # the fresh worker serves the next target
    finally:
        worker.close()
    assert not worker.alive
    with pytest.raises(LocalizerWorkerError, match="closed"):
        worker.localize(_queries(1)[0])


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_worker_crash_becomes_a_clear_error(built_map):
    worker = LocalizerProcess(built_map[0])
    try:
        os.kill(worker.pid, signal.SIGKILL)
        with pytest.raises(LocalizerWorkerError, match="died"):
            worker.localize(_queries(1)[0])
    finally:
        worker.close()


def test_worker_start_failure_is_the_localizers_error(tmp_path):
    with pytest.raises(RephotoError, match="nomap"):
        LocalizerProcess(tmp_path / "nomap", start_timeout_s=60)
