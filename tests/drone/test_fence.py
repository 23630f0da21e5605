"""The mission's safety on rephoto's own simulated vehicle, over real UDP loopback, as on the firmware
(tests/firmware/test_firmware_safety.py): configure_vehicle sets and reads back the link-loss failsafe and uploads
the fence, the vehicle enforces it like the firmware (a goto beyond it is ignored), a refused fence is one typed
line before anything flies, and ``rephoto drone`` keeps its heartbeat and notes the failsafe on exit."""

import contextlib
import math
import time
from pathlib import Path

import numpy as np
import pytest

from rephoto.cli import main as cli
from rephoto.drone import link
from rephoto.drone.client import ClientConfig, Drone
from rephoto.drone.fence import GeoOrigin, box_polygon
from rephoto.errors import ConfigError, FenceRejected, LinkTimeout
from rephoto.flightsafety import configure_vehicle, take_off
from rephoto.mission import parse_mission
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

SPEEDUP = 4.0
FENCE = Fence((-20.0, -20.0, -10.0), (20.0, 20.0, 0.0))  # the site's box: wider than the mission's fence


def mission(action="RTL", box=6.0, top=5.0, max_alt=30.0):
    return parse_mission(f"""\
schema_version: 1
name: fence
site: {{kind: sim, name: indoor}}
targets:
  - {{id: t1, viewpoint: gauge_1}}
safety: {{geofence: {{min_ned: [-{box}, -{box}, -{top}], max_ned: [{box}, {box}, 1]}}, max_altitude_m: {max_alt},
          link_loss_action: {action}}}
""", Path("fence.yaml"))


@contextlib.contextmanager
def vehicle(**config):
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    v = Vehicle(VehicleConfig(**{"gcs_failsafe": 0, **config}), fence=FENCE, seed=5)
    ap = Autopilot(v, server, SimClock(SPEEDUP), None, AutopilotConfig())
    with running(ap):
        yield ap, link.peer_url(server.url)


@contextlib.contextmanager
def connected(url):
    with Drone.connect(url, timeout_s=5, config=ClientConfig(command_timeout_s=0.5)) as d:
        yield d


def test_box_polygon_is_the_boxs_corners_about_the_origin():
    o = GeoOrigin(lat_deg=47.0, lon_deg=8.0, alt_m=400.0)
    pts = box_polygon((-10.0, -5.0, -3.0), (10.0, 5.0, 0.0), o)
    north = (pts[1][0] - pts[0][0]) * math.radians(1) * 6378100.0
    east = (pts[2][1] - pts[1][1]) * math.radians(1) * 6378100.0 * math.cos(math.radians(47.0))
    assert north == pytest.approx(20.0, abs=1e-3) and east == pytest.approx(10.0, abs=1e-3)
    assert pts[0][0] < 47.0 < pts[1][0] and pts[0][1] < 8.0 < pts[2][1]
    with pytest.raises(ConfigError):
        box_polygon((1.0, 0.0, 0.0), (0.0, 1.0, 1.0), o)


def test_configure_vehicle_sets_link_loss_and_the_fence_which_our_vehicle_enforces_like_the_firmware():
    with vehicle(gcs_failsafe_timeout_s=9.0) as (ap, url), connected(url) as d:
        got = configure_vehicle(d, mission())
        v = ap.vehicle
        # the link loss: FS_GCS_ENABLE from the action, FS_OPTIONS as the firmware's, the vehicle's own timeout kept
        assert (got.link_loss.enable_value, got.link_loss.timeout_s, got.link_loss.options) == (1, 9.0, 8)
        assert (v.config.gcs_failsafe, v.config.fs_options, v.config.gcs_failsafe_timeout_s) == (1, 8, 9.0)
        # the fence: one 4-vertex inclusion polygon, the box's top (5 m) under max_altitude_m, enabled
        assert (got.fence.fence_type, got.fence.alt_max_m, got.fence.action) == (5, 5.0, 1)
        assert (v.config.fence_enable, v.config.fence_type, v.config.fence_alt_max_m, v.config.fence_action) == (
            1, 5, 5.0, 1)
        (zone,) = v.zones.zones
        assert zone.inclusion and np.allclose(sorted(zone.vertices), [(-6, -6), (-6, 6), (6, -6), (6, 6)], atol=0.01)
        assert configure_vehicle(d, mission("HOLD")).fence.action == 4 and v.config.fence_action == 4

        take_off(d, mission(), 2.0, timeout_s=20.0, ready_timeout_s=10.0)
        here = d.telemetry().position_ned.copy()
        with pytest.raises(LinkTimeout):  # beyond the polygon: ignored, as the firmware does
            d.goto_ned(here + np.array([10.0, 0.0, 0.0]), 0.0, timeout_s=1.0)
        with pytest.raises(LinkTimeout):  # above FENCE_ALT_MAX: ignored too
            d.goto_ned(np.array([here[0], here[1], -6.0]), 0.0, timeout_s=1.0)
        assert np.linalg.norm(d.telemetry().position_ned - here) < 0.3, "it did not move toward either"
        end = d.telemetry().time_s + 8.0
        while d.telemetry().time_s < end:  # a velocity up toward the ceiling stops under it
            d.send_velocity_ned(0.0, 0.0, -1.0)
            time.sleep(0.05)
        assert 3.5 < -d.telemetry().position_ned[2] < 5.0 and d.telemetry().mode == "GUIDED"
        d.set_param("FENCE_ENABLE", 0, d._d.MAV_PARAM_TYPE_INT8)  # off: the uploaded fence no longer applies
        d.goto_ned(here + np.array([8.0, 0.0, 0.0]), 0.0, timeout_s=20.0)


def test_a_fence_the_vehicle_refuses_is_one_typed_line_and_nothing_flies(monkeypatch):
    from rephoto.sim import autopilot

    with vehicle() as (ap, url), connected(url) as d:
        accept = ap.missions._on_upload
        ap.missions._on_upload = lambda kind, items: d._d.MAV_MISSION_ERROR  # a vehicle that refuses every fence
        with pytest.raises(FenceRejected, match="refused the fence: MISSION_ACK MAV_MISSION_ERROR; nothing flew") as e:
            take_off(d, mission(), 2.0, timeout_s=20.0, ready_timeout_s=10.0)
        assert "\n" not in str(e.value)
        assert not d.telemetry().armed and d.telemetry().landed and not ap.vehicle.zones.zones
        ap.missions._on_upload = accept
        monkeypatch.delitem(autopilot.PARAMS, "FENCE_TYPE")  # a vehicle without the parameter
        with pytest.raises(FenceRejected, match=r"FENCE_TYPE: .* has no such parameter.*; nothing flew"):
            configure_vehicle(d, mission(), timeout_s=1.0)
        assert not d.telemetry().armed


def test_drone_commands_keep_their_heartbeat_and_note_the_link_loss_failsafe_on_exit(capsys):
    with vehicle(gcs_failsafe=1, gcs_failsafe_timeout_s=2.5) as (ap, url):
        capsys.readouterr()
        assert cli(["drone", "status", "--url", url]) == 0
        assert "link-loss failsafe" not in capsys.readouterr().err, "disarmed: nothing will fire"
        assert cli(["drone", "takeoff", "--url", url, "--alt", "2", "--ready-timeout", "10"]) == 0
        out, err = capsys.readouterr()
        assert "airborne at" in out
        notes = [line for line in err.splitlines() if "link-loss failsafe" in line]
        assert notes == ["rephoto: note: the vehicle's link-loss failsafe (FS_GCS_ENABLE 1: RTL) will fire 2.5 s "
                         "after this command exits unless another ground station keeps the link"], err
        assert ap.vehicle.mode == "GUIDED" and ap.vehicle.state().failsafe == "", "its heartbeat kept the link"
        end = time.monotonic() + 2.5 * 3 / SPEEDUP + 2.0
        while ap.vehicle.mode != "RTL" and time.monotonic() < end:
            time.sleep(0.05)
        assert ap.vehicle.mode == "RTL", "as the note said"
