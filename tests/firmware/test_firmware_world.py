"""Our world around the real firmware (``rephoto sim serve --autopilot ardupilot``): the indoor site with no
GNSS, flown by ArduCopter SITL on visual odometry from the companion, the camera (component 100) and the
gimbal device (154) reached through the firmware's routing, and the truth channel from its SIM_STATE.

Without the binary the module skips, with one line."""

import json
import math
import subprocess
import sys
import urllib.request

import numpy as np
import pytest

from rephoto.drone.camera import fetch_still
from rephoto.drone.client import Drone
from rephoto.errors import FirmwareError
from rephoto.sim import firmware
from rephoto.sim.serve import ServeConfig, vehicle_process
from rephoto.sim.sites import get_site

try:
    firmware.resolve_binary()
except FirmwareError as _e:
    pytest.skip(f"ArduPilot SITL not available: {_e}", allow_module_level=True)


def _truth(url: str) -> dict:
    with urllib.request.urlopen(url + "/state", timeout=5) as r:
        return json.loads(r.read())


def test_the_firmware_flies_the_indoor_site_on_visual_odometry_with_our_camera_and_gimbal():
    config = ServeConfig(site="indoor", lighting="noon", flight_stack="ardupilot", instance=None, speedup=2.0,
                         mavlink="udpin:127.0.0.1:0")
    with vehicle_process(config, timeout_s=90.0) as (_proc, info), Drone.connect(info.connect, timeout_s=15) as d:
        assert info.connect.startswith("tcp:") and info.truth
        d.wait_ready(60.0)  # indoors: the EKF on external navigation, home set by the companion
        home = d.request_message("HOME_POSITION", 5.0)
        lat, lon, alt = get_site("indoor").geo_origin  # the site's own place, not the firmware's default home
        assert (home.latitude / 1e7, home.longitude / 1e7) == pytest.approx((lat, lon), abs=1e-5)
        assert home.altitude / 1000.0 == pytest.approx(alt, abs=0.5)
        d.set_mode("GUIDED")
        d.arm()
        d.takeoff(1.5, timeout_s=30.0)
        d.goto_ned(np.array([1.0, 0.5, -1.5]), 0.5, timeout_s=30.0)
        truth = _truth(info.truth)
        est = np.asarray(d.telemetry().position_ned)
        true_p = np.asarray(truth["position_ned"])
        assert np.linalg.norm(true_p - np.array([1.0, 0.5, -1.5])) < 0.5  # the firmware flew there, truly
        assert np.linalg.norm(true_p - est) < 0.4  # the estimate wanders (visual odometry), not far
        d.set_gimbal_pitch(math.radians(-10.0), wait=True, timeout_s=10.0)  # through the firmware's mount driver
        assert truth["gimbal_pitch"] == pytest.approx(0.0, abs=0.02)  # before: level
        assert _truth(info.truth)["gimbal_pitch"] == pytest.approx(math.radians(-10.0), abs=math.radians(1.5))
        assert d.camera_info(5.0).width == 640  # component 100, routed by the firmware
        url = d.capture_still(timeout_s=20.0)
        rgb = fetch_still(url, timeout_s=10.0)
        assert rgb.shape == (480, 640, 3) and rgb.std() > 10
        # a ground station that missed the answer asks for it again (param 2: image 0), through the routing
        again = d.request_message("CAMERA_IMAGE_CAPTURED", 5.0, target_component=100)
        assert again.image_index == 0 and again.file_url.rstrip("\0") == url


def test_a_sitl_path_that_is_not_the_firmware_is_one_line_and_exit_2(tmp_path):
    fake = tmp_path / "arducopter"
    fake.write_text("#!/bin/sh\necho hello\n")
    fake.chmod(0o755)
    for path in (tmp_path / "missing", fake):
        r = subprocess.run([sys.executable, "-m", "rephoto.cli", "sim", "serve", "--autopilot", "ardupilot",
                            "--sitl", str(path)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert str(path) in r.stderr
