"""A mode the vehicle switches to on its own (a failsafe's RTL, the fence, a pilot) ends the wait with ModeChanged,
whose ModeEvent names the mode; rephotograph() archives it as the target's reason (not "link lost") and the patrol
skips the rest, every target archived. The client on rephoto's own vehicle, rephotograph() and the patrol with
fakes."""

from types import SimpleNamespace

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto.archive import Archive
from rephoto.drone import link
from rephoto.drone.client import ClientConfig, Drone, ModeEvent
from rephoto.drone.failsafe import took_over
from rephoto.errors import LinkError, ModeChanged
from rephoto.patrol import run_patrol
from rephoto.rephotograph import RephotoConfig, RephotoResult, TargetSpec, rephotograph
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig
from rephoto.stage1.calibration import calibrate_from_poses
from rephoto.stage1.coarse import CoarseConfig
from rephoto.stage2.capture import CaptureConfig
from tests.fake_drone import KinematicDrone
from tests.test_patrol import CFG, TARGETS, FakeDrone, deps_for, write_mission

SPEEDUP = 4.0
FAILSAFE = ModeEvent(from_mode="GUIDED", to_mode="RTL", wanted="GUIDED", texts=("GCS Failsafe",))
REASON = "the vehicle switched to RTL on its own (GCS Failsafe)"


def test_a_gcs_failsafe_on_our_vehicle_is_a_mode_changed_naming_rtl_and_its_reason():
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    v = Vehicle(VehicleConfig(gcs_failsafe=1, gcs_failsafe_timeout_s=2.5), fence=Fence((-9, -9, -6), (9, 9, 0)))
    with running(Autopilot(v, server, SimClock(SPEEDUP), None, AutopilotConfig())), Drone.connect(
            link.peer_url(server.url), timeout_s=5, config=ClientConfig(command_timeout_s=0.5)) as d:
        d.set_mode("GUIDED")
        d.arm()
        here = d.takeoff(2.0, timeout_s=20).position_ned
        assert d.mode_event() is None and took_over(d) is None
        d.stop_heartbeat()
        with pytest.raises(ModeChanged) as e:
            d.goto_ned(here + np.array([6.0, 0.0, 0.0]), timeout_s=20.0)
        assert e.value.event == ModeEvent(from_mode="GUIDED", to_mode="RTL", wanted="GUIDED", texts=("GCS Failsafe",))
        assert took_over(d, e.value) == REASON == took_over(d)
        d.wait_mode("RTL")  # accepted: no longer a change made on its own
        assert d.mode_event() is None and took_over(d) is None


class _TakenOver(KinematicDrone):
    """The kinematic fake, switching to RTL at ``rtl_at``; ``mode_event`` as the client's (its HEARTBEATs)."""

    def mode_event(self, wait_reason_s=0.0):
        return FAILSAFE if self.mode == "RTL" else None


def _flight(drone, camera_source):
    target_p = np.array([2.0, 1.0, -1.5])
    target_pose = g.camera_pose_from_vehicle(target_p, 0.3, -0.1)
    shots = [g.camera_pose_from_vehicle(drone.p + g.frd_to_ned(np.array(m, float), drone.yaw), drone.yaw,
                                        drone.gimbal) for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])]
    loc = SimpleNamespace(localize=lambda rgb, K: SimpleNamespace(pose=drone.camera_pose(), confidence=0.9,
                                                                   num_inliers=300))
    target = TargetSpec("gauge_1", np.full((48, 64, 3), 7, np.uint8), target_pose)
    config = RephotoConfig(coarse=CoarseConfig(poll_wall_s=0.0, max_iterations=30),
                           capture=CaptureConfig(enabled=False))
    return rephotograph(drone, camera_source, loc, calibrate_from_poses(*shots), target, None, config,
                        capture=camera_source, aligner=lambda a, b: None)


def test_rephotograph_names_the_mode_the_vehicle_switched_to_not_a_lost_link():
    frame = np.zeros((48, 64, 3), np.uint8)
    drone = _TakenOver(np.array([2.5, 0.6, -1.4]), 0.35)

    def camera():  # the wait for a still ends with the client's ModeChanged
        drone.mode = "RTL"
        err = ModeChanged("capture_still: the vehicle switched from GUIDED to RTL on its own (this client asked "
                          "for GUIDED) (GCS Failsafe)")
        err.event = FAILSAFE
        raise err

    res = _flight(drone, camera)
    assert not res.success and res.reason == REASON
    drone = _TakenOver(np.array([2.5, 0.6, -1.4]), 0.35)
    drone.rtl_at = 0.3  # Stage 1 sees the mode change in telemetry: the reason still names it
    res = _flight(drone, lambda: frame)
    assert not res.success and res.reason == REASON
    drone = _TakenOver(np.array([2.5, 0.6, -1.4]), 0.35)

    def lost():
        raise LinkError("no HEARTBEAT for 9 s (link lost)")

    assert _flight(drone, lost).reason.startswith("link lost"), "a lost link stays a lost link"


class _FailsafeDrone(FakeDrone):
    """The patrol's fake drone, taken over by a failsafe's RTL during the first target."""

    taken = False

    def telemetry(self):
        tel = super().telemetry()
        tel.mode = "RTL" if self.taken else "GUIDED"
        return tel

    def mode_event(self, wait_reason_s=0.0):
        return FAILSAFE if self.taken else None


def test_a_target_ended_by_the_vehicles_own_rtl_is_archived_with_it_and_the_patrol_stops(tmp_path):
    drone, opened, flown = _FailsafeDrone(), [], []
    deps = deps_for(tmp_path, drone, opened, flown)
    inner = deps.rephotograph

    def fly(drone_, *a, **k):
        res = inner(drone_, *a, **k)
        drone.taken = True  # the failsafe's RTL came during this flight
        return RephotoResult(**{**res.__dict__, "success": False, "reason": REASON, "final_image": None})

    deps = deps.__class__(**{**deps.__dict__, "rephotograph": fly})
    res = run_patrol(write_mission(tmp_path), root=tmp_path / "data", config=CFG, deps=deps)
    first, *rest = TARGETS
    assert flown == [first] and res.status == "partial"
    archive = Archive(res.archive_root)
    assert sorted(archive.archived_targets(res.patrol_id)) == sorted(TARGETS), "nothing archived is lost"
    meta = {t: archive.load_meta(res.patrol_id, t) for t in TARGETS}
    assert (meta[first]["status"], meta[first]["message"]) == ("failed", REASON)
    for t in rest:
        assert (meta[t]["status"], meta[t]["message"]) == ("skipped", f"skipped: {REASON} at {first}")
    assert not any("link" in m["message"] for m in meta.values())
