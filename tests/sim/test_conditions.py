"""Flight-conditions presets: named, checked, and felt by the vehicle the way their figures say."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.sim.conditions import PRESETS, CameraEffects, PositionEstimate, conditions
from rephoto.sim.serve import ServeConfig, _with_conditions
from rephoto.sim.vehicle import Vehicle, VehicleConfig, WindConfig
from tests.sim.test_vehicle import FENCE, flying


def test_the_four_presets_exist_and_grow_harder():
    assert list(PRESETS) == ["calm", "gnss", "windy", "paper"]
    calm, gnss, windy, paper = (conditions(n) for n in PRESETS)
    assert calm.camera.ideal and calm.wind == WindConfig()
    assert gnss.outdoor.horizontal_m == pytest.approx(0.75)  # DJI ±1.5 m read as 2σ
    assert windy.wind.speed_mps == 8.0 and windy.wind.gust_mps == 3.0  # the Beaufort 5
    assert 0.1 <= paper.camera.latency_s <= 0.25 and paper.wind.speed_mps > 0 and paper.indoor.drift_per_m > 0
    assert paper.wind_at(indoor=True) == WindConfig()  # no wind indoors


def test_unknown_presets_and_bad_fields_name_themselves():
    with pytest.raises(ConfigError, match=r"sim.conditions: unknown conditions preset 'storm' \(known: calm, gnss"):
        conditions("storm", "sim.conditions")
    with pytest.raises(ConfigError, match=r"position.horizontal_m"):
        PositionEstimate(horizontal_m=-1.0, vertical_m=0.1)
    with pytest.raises(ConfigError, match=r"camera.latency_s"):
        CameraEffects(latency_s=math.nan)


def test_serve_applies_a_preset_by_site_and_an_explicit_wind_wins():
    vehicle, wind, cam = _with_conditions(ServeConfig(site="yard", conditions="paper"))
    assert vehicle.nav_drift_m == pytest.approx(0.75) and vehicle.nav_drift_tau_s == 60.0
    assert vehicle.nav_drift_order == 2
    assert wind.speed_mps == 2.5 and cam.latency_s == pytest.approx(0.16) and cam.latency_jitter_s > 0
    assert vehicle.nav_fast_m == pytest.approx(0.04) and vehicle.nav_fast_tau_s == 1.0  # the GNSS fast part
    vehicle, wind, _ = _with_conditions(ServeConfig(site="indoor", conditions="paper"))
    assert vehicle.nav_drift_per_m == pytest.approx(0.01) and wind == WindConfig()
    _, wind, _ = _with_conditions(ServeConfig(site="yard", conditions="paper", wind=WindConfig(speed_mps=1.0)))
    assert wind.speed_mps == 1.0
    vehicle, wind, cam = _with_conditions(ServeConfig(site="yard"))
    assert cam is None and vehicle.nav_drift_m == 0.3  # no preset: the site default, an ideal camera


def test_the_position_estimate_wanders_with_its_std_and_time_constant():
    cfg = VehicleConfig(nav_drift_m=0.5, nav_drift_vertical_m=0.1, nav_drift_tau_s=1.0)
    v = flying(config=cfg, seed=3)
    gaps = []
    for _ in range(400):
        v.run(0.1)
        s = v.state()
        gaps.append(s.est_position_ned - s.position_ned)
    gaps = np.array(gaps)
    assert 0.35 < gaps[:, 0].std() < 0.65 and 0.35 < gaps[:, 1].std() < 0.65
    assert 0.06 < gaps[:, 2].std() < 0.14
    lag1 = np.corrcoef(gaps[:-10, 0], gaps[10:, 0])[0, 1]  # 1 s apart: e^-1
    assert 0.1 < lag1 < 0.6


def test_odometry_drift_grows_with_the_distance_flown():
    v = flying(config=VehicleConfig(nav_drift_m=0.0, nav_drift_per_m=0.01), seed=1)
    before = v.state()
    gap0 = np.linalg.norm(before.est_position_ned - before.position_ned)
    v.set_position_target(np.array([8.0, 0.0, -2.0]))
    v.run(12.0)
    s = v.state()
    flown = np.linalg.norm(s.position_ned - before.position_ned)
    gap = np.linalg.norm(s.est_position_ned - s.position_ned) - gap0
    assert flown > 5.0 and 0.002 * flown < gap < 0.02 * flown


def test_vibration_and_gimbal_lag_show_in_the_camera_pose_only_when_configured():
    still = Vehicle(VehicleConfig(), fence=FENCE, seed=2)
    assert still.state().camera_residual == (0.0, 0.0, 0.0)
    v = flying(config=VehicleConfig(camera_jitter_deg=0.02, camera_jitter_hz=8.0), seed=2)
    res = []
    for _ in range(200):
        v.run(0.05)
        res.append(v.state().camera_residual)
    deg = np.degrees(np.array(res))
    assert 0.01 < deg[:, 1].std() < 0.04
    s = v.state()
    level = s.camera_pose()
    ideal = type(s)(**{**s.__dict__, "camera_residual": (0.0, 0.0, 0.0)}).camera_pose()
    assert not np.allclose(level.R, ideal.R)


def test_serve_refuses_an_unknown_preset_in_one_line():
    p = subprocess.run([sys.executable, "-m", "rephoto.sim.serve", "--conditions", "stormy", "--no-camera"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "--conditions: unknown conditions preset 'stormy'" in lines[0]


def test_the_smooth_wander_keeps_its_std_but_moves_centimetres_a_second():
    rough = VehicleConfig(nav_drift_m=0.5, nav_drift_vertical_m=0.1, nav_drift_tau_s=2.0)
    smooth = VehicleConfig(nav_drift_m=0.5, nav_drift_vertical_m=0.1, nav_drift_tau_s=2.0, nav_drift_order=2)
    stats = {}
    for name, cfg in (("rough", rough), ("smooth", smooth)):
        v = flying(config=cfg, seed=4)
        gaps = []
        for _ in range(2000):
            v.run(0.05)
            s = v.state()
            gaps.append(s.est_position_ned[0] - s.position_ned[0])
        g = np.array(gaps)
        stats[name] = (g.std(), np.abs(np.diff(g)).mean() / 0.05)  # std, mean rate (m/s)
    assert 0.3 < stats["smooth"][0] < 0.7 and 0.3 < stats["rough"][0] < 0.7
    assert stats["smooth"][1] < 0.3 * stats["rough"][1]
    with pytest.raises(ConfigError, match="nav_drift_order"):
        VehicleConfig(nav_drift_order=3)


def test_the_controller_flies_the_estimate_it_reports_with_odometry_drift():
    v = flying(config=VehicleConfig(nav_drift_m=0.0, nav_drift_per_m=0.05), seed=5)
    v.set_position_target(np.array([5.0, 0.0, -2.0]))
    v.run(10.0)
    goal = v.state().est_position_ned + np.array([0.0, 0.5, 0.0])
    v.set_position_target(goal)
    v.run(6.0)
    assert np.linalg.norm(v.state().est_position_ned - goal) < 0.02  # it holds what it reports


def test_a_setpoint_step_does_not_jerk_the_camera_through_the_gimbal_lag():
    v = flying(config=VehicleConfig(gimbal_lag_s=0.01), seed=6, wind=WindConfig(speed_mps=8.0, gust_mps=3.0))
    worst = 0.0
    for k in range(6):
        v.set_position_target(v.state().est_position_ned + np.array([0.3, -0.2, 0.0]) * (-1) ** k)
        for _ in range(40):  # every physics step right after the setpoint
            v.step()
            worst = max(worst, *np.abs(np.degrees(v.state().camera_residual[:2])))
    assert worst < 1.5  # degrees; the instantaneous tilt of a step left 67° for one physics step


def test_gusts_are_taken_at_the_flight_height():
    """MIL-F-8785C at 3 m: L_u ≈ 23 m (τ ≈ 9 s at Beaufort 2's 2.5 m/s), L_w = 3 m, σ_w ≈ 0.51 σ_u."""
    from rephoto.sim.conditions import dryden_at

    paper = conditions("paper").wind
    assert paper.gust_tau_s == pytest.approx(22.7 / 2.5, rel=0.02)
    assert paper.vertical == pytest.approx((0.51 * 0.8, 3.0 / 2.5), rel=0.02)
    high = dryden_at(2.5, 270.0, 0.8, height_m=30.0)
    assert high.gust_tau_s > 3 * paper.gust_tau_s and high.vertical[0] > paper.vertical[0]


def test_the_vehicle_feels_the_vertical_gust_of_its_preset():
    wind = conditions("windy").wind
    v = Vehicle(VehicleConfig(nav_drift_m=0.0), fence=FENCE, wind=wind, seed=7)
    zs = []
    for _ in range(3000):
        v._update_noise(0.01)
        zs.append(v._gust[2])
    z = np.array(zs[500:])
    assert 0.6 * wind.vertical[0] < z.std() < 1.5 * wind.vertical[0]


def test_the_auto_exposure_lengthens_the_shutter_with_the_dark():
    from rephoto.sim.camera_config import CameraConfig
    from rephoto.sim.camera_service import _scene_ev
    from rephoto.sim.lighting import get_lighting

    cam = conditions("paper").camera
    noon, dusk, night = (cam.exposure_for(get_lighting(n).ev100, still=False) for n in ("noon", "dusk", "night"))
    assert noon == pytest.approx(2.2**2 / 2**15) and dusk == pytest.approx(2.2**2 / 2**10)
    assert night == pytest.approx(1 / 30)
    assert cam.exposure_for(get_lighting("night").ev100, still=True) == pytest.approx(1 / 15)
    assert CameraEffects(exposure_s=0.01).exposure_for(5.0, still=True) == 0.01  # no f-number: a fixed shutter
    # past the longest shutter the gain rises: ISO 450 on video at EV 5, f/2.2; none by day or without an f-number
    assert cam.iso_gain(get_lighting("night").ev100, still=False) == pytest.approx(2.2**2 / 2**5 * 30)
    assert cam.iso_gain(get_lighting("night").ev100, still=True) == pytest.approx(2.2**2 / 2**5 * 15)
    assert cam.iso_gain(get_lighting("dusk").ev100, still=False) == 1.0
    assert CameraEffects(exposure_s=0.01).iso_gain(5.0, still=False) == 1.0
    assert _scene_ev(CameraConfig(site="indoor", lighting="night")) == pytest.approx(5.8)
    assert _scene_ev(CameraConfig(site="yard", lighting="dusk")) == 10.0
    with pytest.raises(ConfigError, match="f-number"):
        CameraEffects(f_number=64.0)


def test_each_frame_gets_its_own_latency_and_frames_stay_in_order():
    from rephoto.sim.camera_delivery import Delivery

    now = [0.0]
    d = Delivery(lambda: now[0], latency_s=0.16, jitter_s=0.08, seed=3)
    dues = []
    for i in range(400):
        d.put(i * 0.01, lambda: None)
        dues.append(d._pending[-1][0] - i * 0.01)
    dues = np.array(dues)
    assert dues.min() >= 0.16 and np.all(np.diff(dues + np.arange(400) * 0.01) >= 0)
    assert np.ptp(dues) > 0.05, "the latency varies frame to frame"


def test_a_still_downloads_at_its_link_rate_under_the_real_presets():
    from rephoto.sim.conditions import CameraEffects

    assert CameraEffects().still_download_s(150_000) == 0.0
    assert CameraEffects(still_link_mbps=4.0).still_download_s(150_000) == pytest.approx(0.3)
    for name in ("gnss", "windy", "paper"):
        assert conditions(name).camera.still_link_mbps > 0
    assert conditions("calm").camera.still_link_mbps == 0
    with pytest.raises(ConfigError, match="still_link_mbps"):
        CameraEffects(still_link_mbps=-1.0)
