"""The mission's safety on the real flight firmware (ArduPilot Copter SITL, ``-I 3``): the link-loss failsafe and
the geofence set and read back by ``flightsafety.configure_vehicle``, a fence the firmware refuses, a goto beyond
the fence, ``rephoto drone takeoff|land`` keeping their heartbeat and noting the failsafe on exit, and the
ModeChanged reason a patrol archives.

Without the binary the module skips, with one line. One firmware process (``--speedup 10``) serves the module,
in order: configure on the ground; refused fence; CLI take-off (its failsafe fires after it exits); CLI land (the
landing goes on); the patrol's take-off and the fence; the failsafe's RTL as a ModeChanged reason.
"""

import contextlib
import time
from pathlib import Path

import numpy as np
import pytest
from module_firmware import module_firmware

from rephoto.cli import main as cli
from rephoto.drone.client import Drone
from rephoto.drone.failsafe import FS_OPT_CONTINUE_IF_LANDING, FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL, took_over
from rephoto.drone.fence import FenceItem, download_fence, polygon_items, upload_fence
from rephoto.errors import FenceRejected, FirmwareError, LinkTimeout, ModeChanged
from rephoto.flightsafety import configure_vehicle, take_off
from rephoto.mission import parse_mission
from rephoto.sim import firmware

SPEEDUP = 10.0
INSTANCE = 3  # this module's firmware: TCP 5790
LOSS_S = 5.0  # FS_GCS_TIMEOUT set from the mission side (simulated seconds; 0.5 s of wall time here)
BOX = 15.0  # the geofence: ±15 m, up to 8 m; FENCE_MARGIN stays the firmware's 2 m
MISSION = parse_mission(f"""\
schema_version: 1
name: firmware safety
site: {{kind: sim, name: indoor}}
targets:
  - {{id: t1, viewpoint: gauge_1}}
safety: {{geofence: {{min_ned: [-{BOX}, -{BOX}, -8], max_ned: [{BOX}, {BOX}, 1]}}, max_altitude_m: 30,
          link_loss_action: RTL}}
""", Path("firmware-safety.yaml"))

try:
    firmware.resolve_binary()
except FirmwareError as _e:
    pytest.skip(f"ArduPilot SITL not available: {_e}", allow_module_level=True)


def _wall(sim_s: float, margin_s: float = 5.0) -> float:
    return sim_s / SPEEDUP + margin_s


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    yield from module_firmware(tmp_path_factory, INSTANCE, SPEEDUP)


@contextlib.contextmanager
def connected(fw):
    with Drone.connect(fw.url, timeout_s=10) as d:
        yield d


def _run_cli(capsys, *argv):
    capsys.readouterr()
    code = cli(["drone", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _note(err: str) -> list[str]:
    return [line for line in err.splitlines() if "link-loss failsafe" in line]


def test_configure_vehicle_sets_and_reads_back_the_link_loss_failsafe_and_the_fence(fw):
    with connected(fw) as d:
        t0 = time.monotonic()
        got = configure_vehicle(d, MISSION, loss_timeout_s=LOSS_S)
        took = time.monotonic() - t0
        ll, fence = got.link_loss, got.fence
        assert (ll.enable_param, ll.enable_value, ll.timeout_param, ll.timeout_s) == ("FS_GCS_ENABLE", 1,
                                                                                      "FS_GCS_TIMEOUT", LOSS_S)
        assert ll.options & FS_OPT_CONTINUE_IF_LANDING and not ll.options & FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL
        assert [d.get_param(n) for n in ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FS_OPTIONS")] == [1, LOSS_S, ll.options]
        # the fence: the box about the EKF origin (the firmware's home here), 8 m ceiling, RTL on a breach
        assert fence.origin.lat_deg == pytest.approx(fw.config.home_lat_deg, abs=1e-6)
        assert len(fence.polygon) == 4 and fence.alt_max_m == 8.0 and (fence.fence_type, fence.action) == (5, 1)
        lat = [p[0] for p in fence.polygon]
        assert (max(lat) - min(lat)) * 111_000 == pytest.approx(2 * BOX, rel=0.01)
        items = download_fence(d)
        assert [(i.command, i.param1) for i in items] == [(5001, 4.0)] * 4  # inclusion polygon vertices
        assert [(i.x, i.y) for i in items] == [(round(a * 1e7), round(b * 1e7)) for a, b in fence.polygon]
        assert {n: d.get_param(n) for n in ("FENCE_ENABLE", "FENCE_TYPE", "FENCE_ACTION", "FENCE_ALT_MAX")} == {
            "FENCE_ENABLE": 1, "FENCE_TYPE": 5, "FENCE_ACTION": 1, "FENCE_ALT_MAX": 8.0}
        print(f"configured in {took:.2f} s: {ll}; fence {fence}")


def test_a_fence_the_firmware_refuses_is_one_typed_line_and_the_old_one_stays(fw):
    with connected(fw) as d:
        good = download_fence(d)
        bad = polygon_items([(47.3977, 8.5455), (47.3978, 8.5456)])  # a 2-vertex polygon
        with pytest.raises(FenceRejected, match="refused the fence: MISSION_ACK MAV_MISSION_ERROR") as e:
            upload_fence(d, bad)
        assert "\n" not in str(e.value)
        wrong_count = [FenceItem(seq=i.seq, command=i.command, param1=5.0, x=i.x, y=i.y) for i in good]
        with pytest.raises(FenceRejected):
            upload_fence(d, wrong_count)  # 4 vertices that claim 5
        assert download_fence(d) == good, "a refused upload leaves the fence as it was"
        assert "Fence validation failed" in d.statustexts()


def test_cli_takeoff_waits_keeps_its_heartbeat_and_its_note_comes_true(fw, capsys):
    url = fw.url
    t0 = time.monotonic()
    with connected(fw) as d:
        configure_vehicle(d, MISSION, loss_timeout_s=LOSS_S)  # FS_GCS_ENABLE 1 (RTL) after 5 s, landings go on
    # the take-off's wait for the EKF and the pre-arm checks, and its climb, last far longer than 5 s of simulated
    # time: only its own heartbeat keeps the failsafe (which acts once armed) away
    code, out, err = _run_cli(capsys, "takeoff", "--url", url, "--alt", "3", "--ready-timeout", "60")
    assert code == 0 and "airborne at" in out, err
    print(f"drone takeoff: {time.monotonic() - t0:.1f} s wall")
    note = _note(err)
    assert len(note) == 1 and f"will fire {LOSS_S:g} s after this command exits" in note[0], err
    assert "FS_GCS_ENABLE 1: RTL" in note[0] and "unless another ground station keeps the link" in note[0]
    time.sleep(_wall(2 * LOSS_S, 0.0))  # nobody keeps the link meanwhile
    with connected(fw) as d:  # the firmware's failsafe has switched to RTL, as the note said
        assert d.wait_for(lambda t: t.mode in ("RTL", "LAND"), 3.0, "the failsafe's RTL").mode == "RTL"
        d.set_mode("GUIDED")  # taken back
        d.goto_ned(np.array([0.0, 0.0, -6.0]), timeout_s=_wall(40.0), tolerance_m=0.3)
    code, out, err = _run_cli(capsys, "land", "--url", url)
    assert code == 0 and "landing" in out
    note = _note(err)
    assert len(note) == 1 and "the landing goes on (FS_OPTIONS)" in note[0], err
    time.sleep(_wall(1.6 * LOSS_S, 0.0))  # the failsafe fires 5 s in, 6 m at 0.5 m/s takes 12 s
    with connected(fw) as d:  # FS_OPTIONS CONTINUE_IF_LANDING: the failsafe let the landing go on, no RTL
        assert d.telemetry().mode == "LAND" and d.telemetry().armed
        d.wait_for(lambda t: not t.armed, _wall(30.0), "landed and disarmed")
    code, out, err = _run_cli(capsys, "status", "--url", url)  # (SERIAL0 takes one TCP client at a time)
    assert code == 0 and not _note(err), f"disarmed: the firmware's failsafe does nothing, nothing to say: {err}"


def test_patrol_take_off_then_a_goto_beyond_the_fence_is_refused_and_a_velocity_stopped_short(fw):
    with connected(fw) as d:
        take_off(d, MISSION, 3.0, timeout_s=_wall(30.0), ready_timeout_s=_wall(60.0), loss_timeout_s=LOSS_S)
        here = d.telemetry().position_ned.copy()
        t0 = time.monotonic()
        with pytest.raises(LinkTimeout, match="from the target after"):  # the firmware ignores the target
            d.goto_ned(here + np.array([2 * BOX, 0.0, 0.0]), 0.0, timeout_s=2.0)
        assert time.monotonic() - t0 < 3.0
        assert np.linalg.norm(d.telemetry().position_ned - here) < 0.5, "it did not move toward it"
        with pytest.raises(LinkTimeout):  # above FENCE_ALT_MAX (8 m): ignored too
            d.goto_ned(np.array([here[0], here[1], -10.0]), 0.0, timeout_s=1.5)
        assert abs(d.telemetry().position_ned[2] - here[2]) < 0.5
        end = d.telemetry().time_s + 12.0
        while d.telemetry().time_s < end:  # 3 m/s north at the fence: the firmware's avoidance stops it short
            d.send_velocity_ned(3.0, 0.0, 0.0)
            time.sleep(0.05)
        x = d.telemetry().position_ned[0]
        assert BOX - 3.0 < x < BOX, f"stopped at {x:.2f} m, the fence at {BOX:g} m (FENCE_MARGIN 2 m)"
        assert d.telemetry().mode == "GUIDED", "no breach"
        d.goto_ned(np.array([0.0, 0.0, -3.0]), timeout_s=_wall(40.0), tolerance_m=0.3)


def test_a_failsafe_rtl_ends_the_wait_with_a_reason_naming_the_mode_not_link_lost(fw):
    with connected(fw) as d:
        tel = d.telemetry()
        if not (tel.armed and tel.landed is False):  # run on its own: not flying from the test before
            take_off(d, MISSION, 3.0, timeout_s=_wall(30.0), ready_timeout_s=_wall(60.0), loss_timeout_s=LOSS_S)
        d.set_mode("GUIDED")
        tel = d.telemetry()
        d.stop_heartbeat()
        with pytest.raises(ModeChanged) as e:
            d.goto_ned(tel.position_ned + np.array([0.0, 5.0, 0.0]), timeout_s=_wall(4 * LOSS_S))
        reason = took_over(d, e.value)
        assert reason == "the vehicle switched to RTL on its own (GCS Failsafe)", reason
        assert took_over(d) == reason, "the drone still says so, for the patrol's stop_reason"
        d.land()
