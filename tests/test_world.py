"""The World boundary: sim and real worlds, real-site checks before anything flies, real-map freshness,
the flight limits for every motion, and the real path with the simulator unimportable."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto import sitemap
from rephoto.errors import ConfigError, InputFileError
from rephoto.mission import MissionError, load_mission, parse_mission
from rephoto.stage1 import mapstore
from rephoto.stage1.calibration import calibrate_from_poses, save_calibration
from rephoto.world import world_for

REPO = Path(__file__).resolve().parents[1]

SIM = """\
schema_version: 1
name: sim world
site: {kind: sim, name: indoor}
targets:
  - {id: a, viewpoint: gauge_1}
  - {id: b, sim_pose: {x: 1.0, y: 0.5, z: -1.5, yaw_deg: 90}}
sim: {target_lighting: noon, lighting: dusk, changes: ["remove:workbench"]}
"""

REAL = """\
schema_version: 1
name: real world
site: {kind: real, name: plant, map_dir: map}
link: {mavlink: "udpout:127.0.0.1:9", timeout_s: 1}
map_policy: {max_age_h: 2}
targets:
  - {id: a, photo: a.png}
safety:
  geofence: {min_ned: [-5, -5, -4], max_ned: [5, 5, 0.5]}
"""


def _photo(path: Path, seed: int = 0) -> Path:
    import cv2

    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(40, 220, (48, 64, 3), dtype=np.uint8))
    return path


def _map(root: Path, parts=("manifest.json", "index.npz", "sparse")) -> Path:
    v = root / "versions" / "v0001"
    v.mkdir(parents=True)
    for p in parts:
        if p == "sparse":
            (v / p).mkdir()
        elif p == "manifest.json":
            mapstore.write_json(v / p, {"kind": "build", "config": {}})
        else:
            (v / p).write_bytes(b"x")
    mapstore.write_text_atomic(root / mapstore.CURRENT, "v0001\n")
    return v


def _real(tmp_path: Path, text: str = REAL) -> Path:
    _photo(tmp_path / "a.png")
    path = tmp_path / "real.yaml"
    path.write_text(text)
    return path


def test_sim_world_plans_every_target_and_keys_maps_by_what_they_show():
    m = parse_mission(SIM, Path("m.yaml"))
    w = world_for(m)
    assert w.kind == "sim" and w.name == "indoor"
    plan = w.plan()
    assert {"gauge_1", "target:b"} <= set(plan.viewpoints) and plan.triangles.shape[1:] == (3, 3)
    assert plan.viewpoints["target:b"].position_ned == (1.0, 0.5, -1.5)
    assert w.conditions() == {"lighting": "dusk", "changes": ["remove:workbench"], "conditions": "site defaults"}
    other = world_for(parse_mission(SIM.replace("target_lighting: noon", "target_lighting: night"), Path("m.yaml")))
    assert w.map_inputs() != other.map_inputs()
    assert set(w.map_inputs()["viewpoints"]) == {"gauge_1", "target:b"}


def test_real_mission_needs_a_geofence_and_a_whole_map(tmp_path):
    no_fence = REAL.replace("  geofence: {min_ned: [-5, -5, -4], max_ned: [5, 5, 0.5]}\n", "  max_speed_m_s: 1\n")
    path = _real(tmp_path, no_fence)
    with pytest.raises(MissionError, match=r"real\.yaml:\d+: safety: a real site needs safety\.geofence"):
        load_mission(path, check_files=False)
    path = _real(tmp_path)
    with pytest.raises(MissionError, match=r"site\.map_dir: map folder not found"):
        load_mission(path)
    (tmp_path / "map").mkdir()
    with pytest.raises(MissionError, match=r"site\.map_dir: not a map"):
        load_mission(path)
    _map(tmp_path / "map", parts=("manifest.json",))
    with pytest.raises(MissionError, match=r"half-built \(no index\.npz, sparse\)"):
        load_mission(path)


def test_real_mission_refuses_an_unreadable_target_photo(tmp_path):
    path = _real(tmp_path)
    _map(tmp_path / "map")
    assert load_mission(path).site.kind == "real"
    (tmp_path / "a.png").write_bytes(b"not an image")
    with pytest.raises(MissionError, match=r"targets\.0\.photo: .*a\.png"):
        load_mission(path)


def _calibrated(v: Path, built_unix: float) -> None:
    shots = [g.camera_pose_from_vehicle(np.array(p, float), 0.3) for p in ([0, 0, 0], [0, 1, 0], [0, 0, -1],
                                                                           [1, 0, 0])]
    save_calibration(calibrate_from_poses(*shots), v)
    mapstore.write_json(v / sitemap.SITEMAP_FILE, {"anchor": None, "built_unix": built_unix})


def test_real_map_calibration_goes_stale_by_map_policy(tmp_path):
    m = load_mission(_real(tmp_path), check_files=False)
    v = _map(tmp_path / "map")
    st = sitemap.map_status(m, tmp_path / "data")
    assert not st.fresh and "no drone-frame calibration" in st.reason
    _calibrated(v, time.time())
    assert sitemap.map_status(m, tmp_path / "data").fresh
    _calibrated(v, time.time() - 3 * 3600)
    st = sitemap.map_status(m, tmp_path / "data")
    assert not st.fresh and "max_age_h 2" in st.reason
    _calibrated(v, time.time())
    sitemap.record_health(m, v, 0.5, tmp_path / "data")
    assert "localized 50%" in sitemap.map_status(m, tmp_path / "data").reason


def test_a_target_photo_from_another_camera_keeps_its_own_intrinsics():
    other = {"camera_source": "estimated", "focal_px": 610.0, "width": 800, "height": 600}
    got = sitemap.store._photo_camera(other)
    assert (got.fx, got.cx, got.cy, got.width, got.height) == (610.0, 399.5, 299.5, 800, 600)
    assert sitemap.store._photo_camera({**other, "camera_source": "map"}) is None


class _Drone:
    """Records every call; telemetry says where it stands."""

    def __init__(self, position=(0.0, 0.0, 0.0), airborne=False):
        self.calls = []
        self.position = np.array(position, float)
        self.airborne = airborne

    def telemetry(self):
        return type("T", (), {"position_ned": self.position, "mode": "RTL" if self.airborne else "GUIDED",
                              "armed": self.airborne, "landed": not self.airborne})()

    def __getattr__(self, name):
        return lambda *a, **k: self.calls.append((name, a, k))


def test_take_off_sets_the_link_loss_action_and_speed_cap_and_obeys_the_altitude_limit(tmp_path):
    from rephoto.drone.limits import GuardedDrone
    from rephoto.flightsafety import guard, take_off

    m = load_mission(_real(tmp_path), check_files=False)  # fence -5..5 m, up to 4 m; 30 m limit; 2 m/s cap
    d = _Drone()
    gd = guard(d, m)  # the default client limits cap it lower: 1 m/s
    assert isinstance(gd, GuardedDrone) and gd.limits.max_speed_m_s == min(1.0, m.safety.max_speed_m_s) == 1.0
    assert gd.limits.fence_min_ned == (-5.0, -5.0, -4.0)
    take_off(gd, m, 1.5, 10.0)
    assert [c[0] for c in d.calls] == ["set_link_loss_action", "set_mode", "set_speed", "arm", "takeoff"]
    assert d.calls[0][1] == ("RTL",) and d.calls[1][1] == ("GUIDED",)
    assert d.calls[2][1:] == ((1.0,), {"climb_m_s": 1.0, "descent_m_s": 1.0})
    assert d.calls[4][1] == (1.5,)
    for alt, why in ((40.0, "max_altitude_m"), (4.5, "geofence's top")):
        with pytest.raises(ConfigError, match=why):
            take_off(gd, m, alt, 10.0)
    with pytest.raises(ConfigError, match=r"outside safety\.geofence"):
        take_off(guard(_Drone((7.0, 0.0, 0.0)), m), m, 1.5, 10.0)
    flying = _Drone((1.0, 0.0, -2.0), airborne=True)  # a resume while the link-loss RTL still flies it
    take_off(guard(flying, m), m, 1.5, 10.0)
    assert [c[0] for c in flying.calls] == ["set_link_loss_action", "set_mode", "set_speed", "hover"]
    assert flying.calls[1][1] == ("GUIDED",)  # taken over where it is: no arm, no NAV_TAKEOFF


def test_every_motion_is_capped_by_the_altitude_limit_even_without_a_fence(tmp_path):
    from rephoto.flightsafety import guard, limits_for

    low = parse_mission(REAL.replace("map_policy: {max_age_h: 2}", "map_policy: {max_age_h: 2}\n"
                                     ).replace("max_ned: [5, 5, 0.5]}", "max_ned: [5, 5, 0.5]}\n  max_altitude_m: 2.5"),
                        Path("m.yaml"))
    assert limits_for(low).fence_min_ned[2] == -2.5  # the altitude limit under the fence's 4 m top
    sim = parse_mission(SIM.replace("sim: {", "safety: {max_altitude_m: 3}\nsim: {"), Path("m.yaml"))
    lim = limits_for(sim)
    assert lim.fence_min_ned[2] == -3.0 and lim.fence_max_ned[0] > 1000  # altitude only
    d = _Drone((0.0, 0.0, -2.0))
    guard(d, sim).goto_ned(np.array([1.0, 0.0, -8.0]), 0.0)
    goto = next(c for c in d.calls if c[0] == "goto_ned")
    assert goto[1][0][2] == pytest.approx(-3.0 + lim.margin_m)  # clipped under the limit, inside the margin


def test_waypoint_files_and_limits_are_checked_before_anything_flies(tmp_path):
    from rephoto.stage1.photo_flight import check_waypoints, load_waypoints

    m = load_mission(_real(tmp_path), check_files=False)
    bad = tmp_path / "wp.yaml"
    bad.write_text("waypoints:\n  - {x: 0, y: 0, z: -1}\n  - {x: 1, y: 0}\n")
    with pytest.raises(InputFileError, match=r"wp\.yaml: waypoints\.1: a waypoint is a mapping with x, y, z"):
        load_waypoints(bad)
    bad.write_text("waypoints: []\n")
    with pytest.raises(InputFileError, match="at least one entry"):
        load_waypoints(bad)
    good = tmp_path / "ok.yaml"
    good.write_text(json.dumps({"waypoints": [{"x": 0, "y": 0, "z": -1.5, "yaw_deg": 90}]}))
    wps = load_waypoints(good)
    assert wps[0].yaw == pytest.approx(np.pi / 2)
    check_waypoints(m, wps)
    good.write_text(json.dumps({"waypoints": [{"x": 9, "y": 0, "z": -1.5}]}))
    with pytest.raises(ConfigError, match=r"waypoints\.0: .* outside safety\.geofence"):
        check_waypoints(m, load_waypoints(good))


def test_map_update_that_flies_is_never_retried_by_the_orchestrator():
    from flows.tasks import fly, map_update

    assert map_update.retries == 0 and fly.retries == 0


def test_the_real_path_imports_and_answers_with_the_simulator_unimportable(tmp_path):
    # the whole flight on this path, unimportable simulator included, is tests/test_real_site.py
    path = _real(tmp_path)
    _map(tmp_path / "map")
    code = f"""
import sys
sys.modules['rephoto.sim'] = None
from rephoto.mission import load_mission
from rephoto.world import world_for
import rephoto.patrol, rephoto.sitemap, rephoto.stage1.survey, rephoto.stage1.photo_flight, rephoto.rephotograph
m = load_mission({str(path)!r})
w = world_for(m)
print(w.kind, w.plan(), sorted(w.target_photos(None)))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["real", "None", "['a']"]


def test_a_real_patrol_whose_camera_does_not_answer_flies_nothing(tmp_path):
    import socket

    from rephoto.patrol import PreflightError, run_patrol

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    text = REAL.replace('link: {mavlink: "udpout:127.0.0.1:9", timeout_s: 1}',
                        f'link: {{mavlink: "udpout:127.0.0.1:9", camera: "http://127.0.0.1:{port}", timeout_s: 1}}')
    path = _real(tmp_path, text)
    _map(tmp_path / "map")
    with pytest.raises(PreflightError, match=rf"link\.camera http://127\.0\.0\.1:{port} did not answer"):
        run_patrol(path, root=tmp_path / "data")
    assert not (tmp_path / "data" / "archive").exists()  # nothing started, nothing archived
