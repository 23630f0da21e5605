"""The foundation's acceptance tests: a vehicle process, a MAVLink client over UDP loopback, the camera stream."""

import time

import cv2
import numpy as np
import pytest

from rephoto.drone.camera import MjpegStream, fetch_still
from rephoto.drone.client import Drone
from rephoto.sim.serve import ServeConfig, vehicle_process

pytestmark = pytest.mark.slow


def median_shift(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Median image motion (dx, dy) of SIFT matches from a to b."""
    sift = cv2.SIFT_create(2000)
    ka, da = sift.detectAndCompute(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), None)
    pairs = cv2.BFMatcher().knnMatch(da, db, k=2)
    good = [m for m, n in pairs if m.distance < 0.7 * n.distance]
    assert len(good) > 50, f"only {len(good)} SIFT matches between the frames"
    d = np.array([np.subtract(kb[m.trainIdx].pt, ka[m.queryIdx].pt) for m in good])
    return np.median(d, axis=0)


def test_takeoff_then_fly_right_and_the_camera_frame_shifts_left():
    cfg = ServeConfig(site="indoor", lighting="noon", mavlink="udpin:127.0.0.1:0", seed=1)
    with vehicle_process(cfg, timeout_s=180) as (_proc, info), Drone.connect(info.connect, timeout_s=20) as drone:
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(2.0, wait=True, timeout_s=60)
        start = drone.telemetry()
        assert start.armed and start.mode == "GUIDED"
        assert -start.position_ned[2] == pytest.approx(2.0, abs=0.2)
        assert abs(start.yaw) < np.deg2rad(5)  # facing north, so body right is east

        with MjpegStream(info.stream, timeout_s=30) as stream:
            frame, _ = stream.read(timeout_s=60)
            assert frame.shape == (480, 640, 3) and frame.std() > 10

        before = fetch_still(drone.capture_still(timeout_s=60))
        drone.move_body(0.0, 1.0, 0.0, timeout_s=60)
        after_tel = drone.telemetry()
        after = fetch_still(drone.capture_still(timeout_s=60))

        moved = after_tel.position_ned - start.position_ned
        assert moved[1] == pytest.approx(1.0, abs=0.1)  # east
        assert abs(moved[0]) < 0.1 and abs(moved[2]) < 0.1
        dx, dy = median_shift(before, after)
        # Flying right moves the scene left in the image, and not up or down.
        assert dx < -5.0 and abs(dy) < 0.3 * abs(dx), (dx, dy)


def test_losing_the_ground_station_heartbeat_triggers_rtl():
    cfg = ServeConfig(site="yard", lighting="noon", mavlink="udpin:127.0.0.1:0", camera=False, speedup=4.0)
    with vehicle_process(cfg, timeout_s=120) as (_proc, info), Drone.connect(info.connect, timeout_s=20) as drone:
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(2.0, wait=True, timeout_s=60)
        drone.stop_heartbeat()
        t0 = time.monotonic()
        tel = drone.wait_mode("RTL", timeout_s=15)
        assert tel.mode == "RTL"
        assert time.monotonic() - t0 > 0.5  # not at once: only after the failsafe timeout
        assert any("failsafe" in s.lower() for s in drone.statustexts())
