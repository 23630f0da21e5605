"""Shared by every test module: which tests run alone.

Tests that fly a simulated vehicle or the firmware on the wall clock, time a link, a failsafe or a video
stream, are marked ``realtime``: a loaded CPU delays their heartbeats, frames and timers, and what they measure
with them. `make test` runs the others two at a time (pytest-xdist), then the realtime tests that mostly wait
(a vehicle's timers, a link, a failsafe; under 0.55 of a core on average) two at a time, then those marked
``alone`` (the firmware, and the tests that keep a core busy while they time: 0.62-1.41 cores) one at a time.
An ``alone`` test is a realtime test: each file is listed once, in ``REALTIME`` or in ``ALONE``.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

REALTIME = (
    "drone/", "thirdparty/",
    "sim/test_autopilot.py", "sim/test_camera_rtp.py", "sim/test_camera_rtsp.py", "sim/test_camera_service.py",
    "sim/test_companion_gnss_wander.py", "sim/test_fuzz_inputs.py", "sim/test_radio.py",
    "test_bench_faults_tcp.py", "test_bench_video.py", "test_flightlog.py", "test_rephotograph_sim_failures.py",
    "test_sim_end_to_end.py",
)


# Each file's mean load while it ran by itself (busy CPU seconds / wall seconds, from /proc/stat, on the
# 2-core machine, 2026-12-25): 0.62-1.41 cores here (test_bench_faults.py for its 1.35-core localizer test),
# under 0.55 for every other realtime file that runs over a second. A single test elsewhere can carry the
# mark itself (test_cli.py's running vehicle).
ALONE = (
    "firmware/", "stage1/test_survey.py", "stage1/test_localize_worker.py", "stage2/test_gpu_job.py",
    "test_bench_faults.py", "test_bench_soak.py", "test_cli_sigterm.py", "test_demo.py", "test_real_site.py",
    "test_rephotograph_sim.py", "test_sitemap.py", "test_world.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    tests = config.rootpath / "tests"
    for item in items:
        rel = item.path.relative_to(tests).as_posix() if item.path.is_relative_to(tests) else ""
        if rel.startswith(ALONE):
            item.add_marker(pytest.mark.alone)
        if rel.startswith(REALTIME) or item.get_closest_marker("alone") is not None:
            item.add_marker(pytest.mark.realtime)


_CACHE: list[str] = []


def pytest_configure(config: pytest.Config) -> None:
    """KADFP's ONNX exports (``stage2.kadfp.runtime``) go to a cache of this run's own, not the user's."""
    if not os.environ.get("REPHOTO_CACHE_DIR"):
        _CACHE.append(tempfile.mkdtemp(prefix="rephoto-test-cache-"))
        os.environ["REPHOTO_CACHE_DIR"] = _CACHE[-1]


def pytest_unconfigure(config: pytest.Config) -> None:
    for d in _CACHE:
        shutil.rmtree(d, ignore_errors=True)
