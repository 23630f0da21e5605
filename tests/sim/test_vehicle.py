"""Vehicle dynamics in-process, on the fixed physics step (no network)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig, WindConfig, Zone, Zones

FENCE = Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0), margin_m=0.5)


def flying(alt=2.0, config=None, wind=None, seed=0, fence=FENCE) -> Vehicle:
    v = Vehicle(config or VehicleConfig(), fence=fence, wind=wind, seed=seed)
    assert v.set_mode("GUIDED").ok
    assert v.arm().ok
    assert v.takeoff(alt).ok
    v.run(6.0)
    return v


def record(v: Vehicle, duration_s: float, every: int = 4):
    """States every ``every`` physics steps for ``duration_s``."""
    out = []
    for i in range(round(duration_s / v.config.dt_s)):
        v.step()
        if i % every == 0:
            out.append(v.state())
    return out


def texts(v: Vehicle) -> list[str]:
    return [t for _, t in v.pop_messages()]


def test_takeoff_climbs_within_the_speed_limit_and_holds_altitude():
    v = Vehicle(VehicleConfig(), fence=FENCE)
    assert not v.takeoff(2.0).ok, "takeoff needs GUIDED and armed"
    v.set_mode("GUIDED")
    v.arm()
    assert v.takeoff(2.0).ok
    states = record(v, 6.0)
    climb = max(-s.velocity_ned[2] for s in states)
    assert 1.0 < climb <= v.config.speed_up_mps + 0.1
    s = v.state()
    assert s.est_position_ned[2] == pytest.approx(-2.0, abs=0.05)
    assert not s.landed and s.armed


def test_position_step_reaches_target_with_limited_acceleration_and_tilt():
    v = flying()
    p0 = v.state().est_position_ned
    assert v.set_position_target(p0 + [0.0, 1.0, 0.0], yaw=0.0).ok
    states = record(v, 6.0, every=1)
    p = v.state().est_position_ned
    assert np.linalg.norm(p - (p0 + [0.0, 1.0, 0.0])) < 0.05
    vel = np.array([s.velocity_ned for s in states])
    acc = np.diff(vel[:, :2], axis=0) / v.config.dt_s
    # smoothed acceleration (turbulence adds a little) stays under the tilt limit g·tan(30°)
    k = 20
    smooth = np.array([acc[i : i + k].mean(0) for i in range(0, len(acc) - k, k)])
    assert np.max(np.linalg.norm(smooth, axis=1)) < 9.81 * math.tan(math.radians(30)) + 0.3
    assert max(abs(s.roll) for s in states) > math.radians(1), "moving sideways tilts the body"
    assert max(abs(s.roll) for s in states) <= math.radians(30) + 1e-6


def test_velocity_tracking_speed_clamp_and_setpoint_timeout():
    v = flying()
    texts(v)
    v.set_velocity_target(np.array([20.0, 0.0, 0.0]))  # beyond WPNAV_SPEED: clamped to 5 m/s
    assert any("Velocity clamped" in t for t in texts(v))
    v2 = flying(fence=Fence((-100, -100, -20), (100, 100, 0)))
    v2.set_velocity_target(np.array([2.0, 0.0, 0.0]))
    v2.run(2.5)
    s = v2.state()
    assert s.velocity_ned[0] == pytest.approx(2.0, abs=0.15), "tracks the velocity setpoint"
    v2.run(3.0)  # no new setpoint for 5.5 s: the 3 s timeout stops the vehicle
    assert abs(v2.state().velocity_ned[0]) < 0.1
    moved = v2.state().est_position_ned[0]
    v2.run(2.0)
    assert abs(v2.state().est_position_ned[0] - moved) < 0.1, "holds where it stopped"


def test_yaw_rate_is_limited():
    v = flying()
    v.set_velocity_target(np.zeros(3), yaw_rate=10.0)
    assert any("Yaw rate clamped" in t for t in texts(v))
    states = record(v, 2.0, every=1)
    rates = [s.yaw_rate for s in states]
    assert max(rates) <= math.radians(v.config.yaw_rate_max_dps) + 1e-9
    assert max(rates) > math.radians(80)


def test_gcs_heartbeat_loss_triggers_rtl_after_5_s_and_lands_home():
    v = flying(alt=3.0)
    v.set_position_target(v.state().est_position_ned + [3.0, 2.0, 0.0])
    for _ in range(5):  # heartbeats at 1 Hz while flying
        v.gcs_heartbeat()
        v.run(1.0)
    assert v.mode == "GUIDED"
    v.run(3.5)  # 4.5 s after the last heartbeat
    assert v.mode == "GUIDED"
    v.run(1.0)
    assert v.mode == "RTL"
    assert any("GCS Failsafe" in t for t in texts(v))
    v.run(40.0)
    s = v.state()
    assert s.landed and not s.armed
    assert np.linalg.norm(s.est_position_ned[:2] - s.home_ned[:2]) < 0.3


def test_gcs_failsafe_can_be_disabled():
    v = flying(config=VehicleConfig(gcs_failsafe=False))
    v.gcs_heartbeat()
    v.run(8.0)
    assert v.mode == "GUIDED"


def test_geofence_stops_velocity_and_clamps_position_targets():
    v = flying()
    texts(v)
    for _ in range(8):  # fly north at 3 m/s toward the fence at 10 m (margin 0.5)
        v.set_velocity_target(np.array([3.0, 0.0, 0.0]))
        v.run(1.0)
    s = v.state()
    assert s.est_position_ned[0] <= 9.5 + 0.05
    assert s.est_position_ned[0] > 8.5
    assert not any("Fence" in t for t in texts(v)), "stopped short without a word, as the firmware's avoidance"
    assert s.mode == "GUIDED" and s.failsafe == ""
    v.set_position_target(np.array([0.0, 50.0, -20.0]))
    assert any("clamped" in t for t in texts(v))
    v.run(12.0)
    p = v.state().est_position_ned
    assert p[1] == pytest.approx(9.5, abs=0.1) and p[2] == pytest.approx(-5.5, abs=0.1)


def test_ground_contact_and_land():
    v = Vehicle(VehicleConfig(), fence=FENCE)
    v.set_mode("GUIDED")
    v.arm()
    texts(v)
    ack = v.set_velocity_target(np.array([1.0, 0.0, 1.0]))
    assert not ack.ok and "not flying" in ack.reason, "setpoints on the ground are refused"
    assert not texts(v), "silently, as the firmware: no STATUSTEXT"
    v.run(1.0)
    assert v.state().position_ned[2] == 0.0 and v.landed
    v.takeoff(1.5)
    v.run(4.0)
    v.set_velocity_target(np.array([0.0, 0.0, 1.5]))  # drive down into the ground
    states = record(v, 3.0, every=1)
    assert max(s.position_ned[2] for s in states) <= 0.0
    assert v.landed
    v.takeoff(1.5) if not v.armed else None
    v2 = flying()
    assert v2.land().ok
    v2.run(8.0)
    assert v2.landed and not v2.armed, "LAND disarms on touchdown"


def test_auto_disarm_after_disarm_delay_on_the_ground():
    v = Vehicle(VehicleConfig(disarm_delay_s=2.0), fence=FENCE)
    v.set_mode("GUIDED")
    v.arm()
    v.run(1.5)
    assert v.armed
    v.run(1.0)
    assert not v.armed


def test_battery_drains_faster_in_flight():
    v = Vehicle(VehicleConfig(), fence=FENCE)
    v.run(10.0)
    idle = 100.0 - v.state().battery_remaining_pct
    f = flying()
    start = f.state().battery_remaining_pct
    f.run(10.0)
    used = start - f.state().battery_remaining_pct
    assert used > 20 * idle > 0
    assert 0.2 < used < 2.0  # 18 A hover from 10 Ah: ~0.5 % per 10 s
    assert f.state().battery_voltage < 16.8


def test_wind_is_rejected_by_tilting_into_it():
    wind = WindConfig(speed_mps=4.0, from_deg=270.0, gust_mps=0.5)  # from the west: pushes east
    v = flying(wind=wind)
    v.run(10.0)
    states = record(v, 5.0)
    drift = max(abs(s.est_position_ned[1]) for s in states)
    assert drift < 0.3
    assert np.mean([s.roll for s in states]) < -math.radians(3), "leans west, into the wind"


def test_position_estimate_drifts_from_truth_a_little():
    v = flying(config=VehicleConfig(nav_drift_m=0.05))
    errs = []
    for _ in range(20):
        v.run(1.0)
        s = v.state()
        errs.append(np.linalg.norm(s.est_position_ned[:2] - s.position_ned[:2]))
    assert 0.005 < max(errs) < 0.3


def test_gimbal_pitch_is_slew_limited_and_clamped():
    v = flying()
    v.set_gimbal_pitch(math.radians(-60))
    v.run(0.25)
    assert v.state().gimbal_pitch == pytest.approx(math.radians(-22.5), abs=math.radians(1))
    v.run(1.0)
    assert v.state().gimbal_pitch == pytest.approx(math.radians(-60), abs=1e-6)
    v.set_gimbal_pitch(math.radians(80))
    assert any("Gimbal pitch clamped" in t for t in texts(v))
    v.run(2.0)
    assert v.state().gimbal_pitch == pytest.approx(math.radians(30), abs=1e-6)


def test_camera_pose_follows_true_position_and_yaw():
    v = flying()
    v.set_position_target(v.state().est_position_ned, yaw=math.pi / 2)
    v.run(4.0)
    s = v.state()
    pose = s.camera_pose()
    assert np.allclose(pose.center, s.position_ned)
    forward = pose.R.T @ np.array([0.0, 0.0, 1.0])  # optical axis in NED
    assert forward[1] == pytest.approx(1.0, abs=0.02), "yaw 90° looks east"


def test_same_seed_same_flight():
    a, b = flying(seed=3), flying(seed=3)
    c = flying(seed=4)
    assert np.array_equal(a.state().position_ned, b.state().position_ned)
    assert not np.array_equal(a.state().position_ned, c.state().position_ned)


def test_a_reseed_draws_the_next_trials_noise_afresh_and_repeatably():
    """Each trial its own sample: after ``reseed(k)`` the estimate's error is a fresh stationary draw, the
    same for the same ``k`` whatever flew before, other for another ``k``; the vehicle keeps holding."""
    cfg = VehicleConfig(nav_drift_m=0.3, nav_drift_order=2, yaw_drift_deg=2.0)

    def error_after(v: Vehicle, seed: int) -> np.ndarray:
        v.reseed(seed)
        v.run(1.0)
        s = v.state()
        return np.r_[s.est_position_ned - s.position_ned, s.est_yaw - s.yaw]

    a, b = flying(config=cfg, seed=1), flying(config=cfg, seed=2)
    b.run(3.0)  # another history before the reseed
    ea, eb = error_after(a, 77), error_after(b, 77)
    assert np.allclose(ea, eb, atol=0.02)
    ec = error_after(a, 78)
    assert np.linalg.norm(ec[:2] - ea[:2]) > 0.02 or abs(ec[3] - ea[3]) > 1e-3
    draws = np.array([error_after(a, k)[:2] for k in range(100, 124)])
    assert 0.1 < float(draws.std()) < 0.6  # stationary draws, of the wander's 0.3 m std
    assert a.state().mode == "GUIDED" and not a.state().landed


def test_bad_inputs_are_rejected_without_raising():
    v = flying()
    assert not v.set_position_target(np.array([np.nan, 0.0, -2.0])).ok
    assert not v.set_velocity_target(np.array([np.inf, 0.0, 0.0])).ok
    assert not v.takeoff(float("nan")).ok
    assert not v.set_mode("ACRO").ok
    assert not v.disarm().ok, "no disarm in flight without force"
    v.run(0.5)
    assert v.mode == "GUIDED" and v.armed


def test_wind_spec_parsing():
    w = WindConfig.parse("3@270~1")
    assert (w.speed_mps, w.from_deg, w.gust_mps) == (3.0, 270.0, 1.0)
    assert np.allclose(w.mean_ned(), [0.0, 3.0, 0.0], atol=1e-9), "from the west blows toward the east"
    assert WindConfig.parse("none") == WindConfig()
    with pytest.raises(ConfigError, match="--wind"):
        WindConfig.parse("strong")
    with pytest.raises(ConfigError):
        WindConfig.parse("-2")


def test_heading_estimate_wanders_a_little_and_the_controller_flies_the_estimate():
    v = flying(config=VehicleConfig(yaw_drift_deg=1.0, yaw_drift_tau_s=20.0))
    v.set_position_target(v.state().est_position_ned, yaw=1.0)
    v.run(3.0)
    errs = []
    for _ in range(20):
        v.run(1.0)
        s = v.state()
        assert s.est_yaw == pytest.approx(1.0, abs=0.01), "holds the commanded heading as it believes it"
        errs.append(abs(s.yaw - s.est_yaw))
    assert math.radians(0.05) < max(errs) < math.radians(6)


@pytest.mark.parametrize("fs, mode", [(5, "LAND"), (7, "BRAKE"), (1, "RTL"), (4, "LAND")])
def test_gcs_failsafe_takes_the_fs_gcs_enable_action(fs, mode):
    v = flying(config=VehicleConfig(gcs_failsafe=fs, gcs_failsafe_timeout_s=1.0))
    v.set_position_target(np.array([3.0, 2.0, -2.0]))
    for _ in range(10):  # heartbeats at 2 Hz while it flies there
        v.gcs_heartbeat()
        v.run(0.5)
    assert v.mode == "GUIDED"
    v.run(3.0)  # the heartbeat is lost after 1 s
    assert v.mode == mode and v.state().failsafe == "gcs"
    assert "GCS Failsafe" in texts(v), "the firmware's words"
    v.run(10.0)
    s = v.state()
    if mode == "LAND":  # straight down where it was, not home
        assert s.landed and not s.armed
        np.testing.assert_allclose(s.est_position_ned[:2], [3.0, 2.0], atol=0.3)
    elif mode == "BRAKE":  # holds where it stopped
        assert not s.landed and s.armed
        np.testing.assert_allclose(s.est_position_ned, [3.0, 2.0, -2.0], atol=0.3)
    else:
        assert np.linalg.norm(s.est_position_ned[:2] - s.home_ned[:2]) < 1.0 or s.est_position_ned[2] < -2.5


def test_gcs_failsafe_values_are_checked_and_booleans_read_as_on_off():
    assert VehicleConfig(gcs_failsafe=True).gcs_failsafe == 1
    assert VehicleConfig(gcs_failsafe=False).gcs_failsafe == 0
    assert VehicleConfig(gcs_failsafe=7.0).gcs_failsafe == 7
    for bad in (8, 2.5, -1, math.nan):
        with pytest.raises(ConfigError, match="FS_GCS_ENABLE"):
            VehicleConfig(gcs_failsafe=bad)


def test_change_speed_caps_position_moves_per_axis_until_guided_is_entered_again():
    v = flying(alt=2.0)
    assert v.set_speed(0.5, "xy").ok  # after the take-off, before any position target: as the firmware, the
    v.set_position_target(np.array([4.0, 0.0, -4.0]))  # first target restarts position control at the defaults
    assert v._speed_xy == v.config.speed_xy_mps
    assert v.set_speed(0.5, "xy").ok and v.set_speed(0.3, "up").ok and v.set_speed(0.4, "down").ok
    assert not v.set_speed(0.0, "xy").ok and not v.set_speed(1.0, "sideways").ok
    states = record(v, 8.0)
    assert max(math.hypot(*s.velocity_ned[:2]) for s in states) < 0.5 * 1.1
    assert max(-s.velocity_ned[2] for s in states) < 0.3 * 1.15
    assert states[-1].est_position_ned[0] > 3.0  # still on its way at that pace
    v.set_position_target(np.array([4.0, 0.0, -2.0]))
    states = record(v, 6.0)
    assert max(s.velocity_ned[2] for s in states) < 0.4 * 1.15
    v.set_mode("LOITER")
    v.set_mode("GUIDED")  # defaults again
    v.set_position_target(np.array([-4.0, 0.0, -2.0]))
    states = record(v, 4.0)
    assert max(math.hypot(*s.velocity_ned[:2]) for s in states) > 2.0


def test_zone_geometry_inside_and_distance_to_the_boundary():
    square = Zone(True, vertices=((-4.0, -4.0), (4.0, -4.0), (4.0, 4.0), (-4.0, 4.0)))
    circle = Zone(False, center=(0.0, 10.0), radius_m=2.0)
    assert square.inside((0.0, 0.0)) and not square.inside((5.0, 0.0))
    assert square.distance_along((1.0, 0.0), (1.0, 0.0)) == pytest.approx(3.0)
    assert square.distance_along((0.0, 0.0), (math.sqrt(0.5), math.sqrt(0.5))) == pytest.approx(4 * math.sqrt(2))
    assert circle.distance_along((0.0, 0.0), (0.0, 1.0)) == pytest.approx(8.0)
    assert circle.distance_along((0.0, 0.0), (1.0, 0.0)) == math.inf
    zones = Zones((square, circle))
    assert zones.allows(np.array([0.0, 0.0, -1.0])) and not zones.allows(np.array([0.0, 9.0, -1.0]))
    with pytest.raises(ConfigError):
        Zone(True, vertices=((0.0, 0.0), (1.0, 1.0)))
    with pytest.raises(ConfigError):
        Zone(False, radius_m=0.0)


@pytest.mark.parametrize("zone, velocity, axis, limit", [
    (Zone(True, vertices=((-6.0, -6.0), (6.0, -6.0), (6.0, 6.0), (-6.0, 6.0))), (3.0, 0.0), 0, 6.0),
    (Zone(False, center=(0.0, 8.0), radius_m=2.0), (0.0, 3.0), 1, 6.0),
])
def test_uploaded_zones_stop_the_vehicle_at_their_boundary(zone, velocity, axis, limit):
    v = flying()
    v.set_zones(Zones((zone,)))
    texts(v)
    far = []
    for _ in range(8):  # push toward the zone's boundary at 3 m/s for 8 s
        v.set_velocity_target(np.array([*velocity, 0.0]))
        v.run(1.0)
        far.append(v.state().position_ned[axis])
    assert max(far) < limit, "never crosses the zone boundary"
    assert max(far) > limit - 1.5, "it got close to it first"
    assert not texts(v), "stopped short without a word, as the firmware's avoidance"
    assert not v.fence_breached()


def test_arming_outside_a_zone_is_refused_unless_arming_check_is_off():
    zones = Zones((Zone(True, center=(20.0, 0.0), radius_m=3.0),))
    v = Vehicle(VehicleConfig(), fence=FENCE)
    v.set_zones(zones)
    v.set_mode("GUIDED")
    assert v.prearm_failure() == "outside the fence"
    assert not v.arm().ok and v.fence_breached()
    v.config = VehicleConfig(arming_check=0)
    assert v.prearm_failure() == "" and v.arm().ok


@pytest.mark.parametrize("action, mode", [(0, "GUIDED"), (1, "RTL"), (2, "LAND"), (4, "BRAKE")])
def test_a_breach_in_flight_takes_the_fence_action(action, mode):
    v = flying(config=VehicleConfig(fence_action=action))
    v.set_zones(Zones((Zone(True, center=(0.0, 0.0), radius_m=5.0),)))
    texts(v)
    v.teleport(np.array([7.0, 0.0, -2.0]))  # pushed out of the circle (as a gust could)
    v.run(0.1)
    said = texts(v)
    assert v.fence_breached() and any("Fence breached" in t for t in said)
    assert v.mode == mode
    with pytest.raises(ConfigError, match="FENCE_ACTION"):
        VehicleConfig(fence_action=6)


# ---- like the firmware (docs/FIRMWARE.md) -------------------------------------------------------


@pytest.mark.parametrize("options, before, after, said", [
    (16, "LAND", "RTL", "GCS Failsafe"),  # Copter's default FS_OPTIONS: a landing turns into an RTL
    (24, "LAND", "LAND", "GCS Failsafe - Continuing Landing"),  # CONTINUE_IF_LANDING: it goes on
    (16, "LOITER", "LOITER", "GCS Failsafe - Continuing Pilot Control"),
    (0, "BRAKE", "RTL", "GCS Failsafe"),
    (0, "GUIDED", "RTL", "GCS Failsafe"),
])
def test_fs_options_decide_whether_the_gcs_failsafe_acts_as_the_firmware_measured(options, before, after, said):
    v = flying(alt=8.0, config=VehicleConfig(gcs_failsafe=1, gcs_failsafe_timeout_s=1.0, fs_options=options))
    v.set_mode(before)
    for _ in range(4):
        v.gcs_heartbeat()
        v.run(0.25)
    texts(v)
    v.run(2.0)  # the heartbeat is lost after 1 s
    assert v.mode == after and v.state().failsafe == "gcs"
    assert said in texts(v)


def test_guided_targets_outside_the_uploaded_fence_or_above_fence_alt_max_are_ignored_as_the_firmware():
    v = flying(alt=2.0, config=VehicleConfig(fence_alt_max_m=4.0, fence_type=5))
    v.set_zones(Zones((Zone(True, vertices=((-5.0, -5.0), (5.0, -5.0), (5.0, 5.0), (-5.0, 5.0))),)))
    here = v.state().est_position_ned.copy()
    texts(v)
    for target in (here + [8.0, 0.0, 0.0], np.array([here[0], here[1], -5.0])):
        ack = v.set_position_target(target)
        assert not ack.ok and "outside the fence" in ack.reason
        v.run(3.0)
        assert np.linalg.norm(v.state().est_position_ned - here) < 0.2, "it kept holding where it was"
    assert not texts(v), "ignored without a word"
    for _ in range(8):  # a velocity up stops under FENCE_ALT_MAX, less the margin
        v.set_velocity_target(np.array([0.0, 0.0, -1.0]))
        v.run(1.0)
    assert 3.0 < -v.state().position_ned[2] < 4.0 and not v.fence_breached()
    assert v.ceiling_alt_m() == pytest.approx(3.5, abs=0.05)  # FENCE_ALT_MAX less the margin, above the
    # estimated home (as ArduPilot's: the estimate's wander, a centimetre or two vertically)
    v.config = replace(v.config, fence_enable=0)  # FENCE_ENABLE 0: the uploaded fence is off, the site's box stays
    assert v.set_position_target(here + [8.0, 0.0, 0.0]).ok and v.ceiling_alt_m() == FENCE.ceiling_alt_m
    for bad in ({"fence_enable": 2}, {"fence_type": 16}, {"fs_options": -1}, {"fence_alt_max_m": 0.0}):
        with pytest.raises(ConfigError):
            VehicleConfig(**bad)


def test_do_change_speed_is_undone_by_the_first_position_target_after_a_velocity_target_as_the_firmware():
    v = flying(alt=2.0)
    default = v.config.speed_xy_mps
    v.set_position_target(v.state().est_position_ned)
    assert v.set_speed(1.0).ok
    v.set_position_target(v.state().est_position_ned + [1.0, 0.0, 0.0])
    assert v._speed_xy == 1.0, "kept between position targets"
    v.set_velocity_target(np.zeros(3))
    assert v.set_speed(1.0).ok
    v.set_position_target(v.state().est_position_ned + [1.0, 0.0, 0.0])
    assert v._speed_xy == default, "position control restarted at the default speeds"


def test_targets_outside_guided_are_ignored_silently():
    v = flying(alt=2.0)
    v.set_mode("BRAKE")
    texts(v)
    here = v.state().est_position_ned.copy()
    assert not v.set_position_target(here + [3.0, 0.0, 0.0]).ok
    assert not v.set_velocity_target(np.array([2.0, 0.0, 0.0])).ok
    v.run(3.0)
    assert np.linalg.norm(v.state().est_position_ned - here) < 0.2 and not texts(v)
