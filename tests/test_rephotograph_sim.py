"""rephotograph() against the real simulator: a rendered map, a vehicle process, the DIS aligner."""

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from rephoto import geometry as g

pytestmark = pytest.mark.slow

VIEWPOINT = "gauge_1"
# The flight's vehicle clock (vehicle seconds per wall second): the flight code keeps to vehicle time. The
# localizer then flies in a worker process, as a patrol's does (``sitemap.make_localizer``): in-process,
# pycolmap's SIFT holds the GIL long enough to starve the heartbeat at a high speedup.
SPEEDUP = 4.0


def _inverse(sim):
    """NED -> SfM, the inverse of a SfM -> NED similarity (test set-up only)."""
    return g.Similarity(1.0 / sim.s, sim.R.T, -(sim.R.T @ sim.t) / sim.s)


def test_rephotograph_in_the_simulator_lowers_e_kpa(tmp_path):
    from rephoto.bench.localize_sim import QUICK, _rendered, _Shooter, align_to_truth
    from rephoto.drone.client import Drone
    from rephoto.rephotograph import RephotoConfig, TargetSpec, rephotograph
    from rephoto.sim.serve import ServeConfig, vehicle_process
    from rephoto.sim.sites import get_site
    from rephoto.sim.truth import TruthClient
    from rephoto.stage1.calibration import calibrate_from_poses
    from rephoto.stage1.coarse import CoarseConfig, still_source
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer
    from rephoto.stage1.localize_worker import LocalizerProcess
    from rephoto.stage1.mapping import MapConfig, QualityGate, build_map
    from rephoto.stage2.interleaved import InterleavedConfig

    t_start = time.monotonic()
    site = get_site("indoor")
    # 8 of the viewpoint's 24 planned shots (every third one): the map aligns to NED as well (measured: RMS
    # 0.9 mm with 8, 0.8 mm with 12, 0.9 mm with 24; asserted < 5 cm) in a fraction of the time (render + SfM
    # 99 s with 24 -> 20 s with 12 -> 11-14 s with 8)
    cfg = replace(QUICK, survey=replace(QUICK.survey, viewpoints=(VIEWPOINT,), max_viewpoints=1), max_map_images=8)
    images, K, truth, _plan = _rendered(site, tmp_path, cfg)
    version = build_map(images, tmp_path / "map", MapConfig(intrinsics=K, features=cfg.map_features,
                                                            gate=replace(QualityGate(), min_registered_ratio=0.5)))
    loc = Localizer(version, LOCALIZE_PRESETS["fast"])
    sim, rms = align_to_truth(loc, truth)
    assert rms < 0.05, f"map alignment {rms:.3f} m"
    to_map = _inverse(sim)
    t_map = time.monotonic() - t_start

    vp = site.viewpoints[VIEWPOINT]
    vp_pos = np.asarray(vp.position_ned, float)
    # the target photo: noon (the map's lighting); the flight: overcast
    shooter = _Shooter("indoor", "noon", 3)
    try:
        target_rgb, target_true = shooter.shoot(vp.camera_pose())
    finally:
        shooter.close()
    target_map = loc.localize(target_rgb, K).pose
    # the drone frame at the start, from the geometry (the calibration flight is tested elsewhere)
    start = vp_pos + g.frd_to_ned(np.array([-0.3, 0.25, 0.15]), vp.yaw)
    yaw0 = vp.yaw + math.radians(3.0)
    shots = [to_map.apply_pose(g.camera_pose_from_vehicle(start + g.frd_to_ned(np.array(m, float), yaw0), yaw0,
                                                          vp.gimbal_pitch))
             for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])]
    calib = calibrate_from_poses(*shots)

    config = RephotoConfig(coarse=CoarseConfig(max_iterations=8, budget_wall_s=40.0),
                           interleaved=InterleavedConfig(theta_px=5.0), max_iterations=15, budget_wall_s=90.0,
                           settle_s=0.3)
    serve = ServeConfig(site="indoor", lighting="overcast", mavlink="udpin:127.0.0.1:0", seed=5, speedup=SPEEDUP)
    with (LocalizerProcess(version, LOCALIZE_PRESETS["fast"], call_timeout_s=120.0) as flying_loc,
          vehicle_process(serve, timeout_s=180) as (_proc, info), Drone.connect(info.connect, timeout_s=30) as drone):
        truth_client = TruthClient(info.truth)
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(1.0, wait=True, timeout_s=60)
        truth_client.teleport(start, yaw0, vp.gimbal_pitch)
        drone.hover()
        time.sleep(0.5 / SPEEDUP)
        target = TargetSpec(VIEWPOINT, target_rgb, target_map)
        res = rephotograph(drone, still_source(drone), flying_loc, calib, target, K, config)
        final_true = truth_client.camera_pose()
    d0, a0 = g.pose_error(g.camera_pose_from_vehicle(start, yaw0, vp.gimbal_pitch), target_true)
    d1, a1 = g.pose_error(final_true, target_true)
    print(f"map {t_map:.0f} s; {res.reason}; E_kpa stage1 {res.e_kpa_stage1:.2f} -> final {res.e_kpa_final:.2f} "
          f"history {[round(e, 2) for e in res.e_kpa_history]} {res.decisions}; pose {d0 * 100:.0f} cm "
          f"{math.degrees(a0):.1f}° -> {d1 * 100:.1f} cm {math.degrees(a1):.2f}°; timings {res.timings}; "
          f"flight {res.flight_s:.0f} s; total {time.monotonic() - t_start:.0f} s")
    assert res.coarse is not None and res.iterations >= 1
    assert math.isfinite(res.e_kpa_stage1) and res.e_kpa_history[0] == res.e_kpa_stage1
    last = res.e_kpa_final if math.isfinite(res.e_kpa_final) else res.e_kpa_history[-1]
    assert last < res.e_kpa_stage1, res.reason
    assert d1 < d0
    if res.success:
        assert res.final_image is not None and res.final_image.shape == target_rgb.shape
        assert res.e_kpa_final < 5.0 + 2.0
