"""The patrol orchestration with fakes: archive, change, report, partial patrols, resume after a kill,
the drone lock and the pre-flight errors. The real flight is tested against the simulator elsewhere."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from rephoto import geometry as g
from rephoto.archive import Archive
from rephoto.errors import LinkTimeout
from rephoto.mission import MissionError
from rephoto.patrol import (
    PatrolBusy,
    PatrolConfig,
    PatrolDeps,
    PreflightError,
    Vehicle,
    drone_key,
    drone_lock,
    patrol_config,
    run_patrol,
)
from rephoto.patrol.vehicle import _preflight
from rephoto.rephotograph import RephotoResult
from rephoto.sitemap import SiteMap, TargetEntry
from rephoto.stage1.calibration import calibrate_from_poses

H, W = 120, 160
K = g.Intrinsics(120.0, 120.0, 79.5, 59.5, W, H)
TARGETS = ("gauge_1", "gauge_2", "valve_1")

MISSION = """\
schema_version: 1
name: test <patrol>
site: {kind: sim, name: indoor}
link: {mavlink: "udpout:127.0.0.1:9", timeout_s: 1}
targets:
  - {id: gauge_1, name: "Gauge <b>one</b>", viewpoint: gauge_1}
  - {id: gauge_2, name: Gauge two, viewpoint: gauge_2, change_sensitivity: 0.7}
  - {id: valve_1, name: Valve, viewpoint: valve_1}
sim: {target_lighting: noon, lighting: dusk, changes: ["remove:workbench"]}
safety: {battery_floor_pct: 30}
"""


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(30, 226, (H // 8, W // 8, 3), dtype=np.uint8)
    img = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


def write_mission(tmp: Path, text: str = MISSION) -> Path:
    p = tmp / "mission.yaml"
    p.write_text(text)
    return p


def fake_site_map(tmp: Path) -> SiteMap:
    version = tmp / "map" / "versions" / "v0001"
    version.mkdir(parents=True, exist_ok=True)
    targets = {}
    for i, tid in enumerate(TARGETS):
        photo = tmp / f"{tid}.png"
        if not photo.exists():
            cv2.imwrite(str(photo), cv2.cvtColor(_texture(i), cv2.COLOR_RGB2BGR))
        targets[tid] = TargetEntry(tid, photo, g.Pose(g.rot_z(0.1 * i), [float(i), 0.0, 2.0]), "")
    shots = [g.camera_pose_from_vehicle(np.array(m, float), 0.0) for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1],
                                                                           [1, 0, 0])]
    return SiteMap(version, K, calibrate_from_poses(*shots), None, targets, {})


class FakeDrone:
    def __init__(self, battery=(90.0,)):
        self.battery = list(battery)
        self.calls: list[str] = []
        self.armed = False

    def telemetry(self):
        pct = self.battery.pop(0) if len(self.battery) > 1 else self.battery[0]
        return SimpleNamespace(position_ned=np.zeros(3), battery_remaining_pct=pct, heartbeat_age_s=0.1,
                               armed=self.armed, mode="GUIDED", time_s=0.0, yaw=0.0, gimbal_pitch=0.0)

    def set_mode(self, mode):
        self.calls.append(f"mode {mode}")

    def arm(self):
        self.armed = True
        self.calls.append("arm")

    def takeoff(self, alt, wait=True, timeout_s=30.0):
        self.calls.append("takeoff")

    def land(self, wait=False, timeout_s=60.0):
        self.armed = False
        self.calls.append("land")


def fake_vehicle(drone: FakeDrone, opened: list):
    @contextlib.contextmanager
    def open_vehicle(mission, url, config):
        opened.append(url)
        yield Vehicle(drone, lambda: _texture(0), lambda: _texture(0))

    return open_vehicle


def changed(img: np.ndarray) -> np.ndarray:
    """The target under other light (gain 0.7) with a dark block painted in (a scene change)."""
    out = (img.astype(np.float32) * 0.7).clip(0, 255).astype(np.uint8)
    out[40:80, 60:110] = (20, 25, 30)
    return out


def fake_fly(flown: list, fail=(), sleep_on=None, flown_file: Path | None = None):
    def fly(drone, camera_source, localizer, calibration, target, K, config, log, capture=None, aligner=None):
        flown.append(target.id)
        if flown_file is not None:
            with open(flown_file, "a") as f:
                f.write(target.id + "\n")
        if target.id == sleep_on:
            time.sleep(120)
        ok = target.id not in fail
        final = changed(target.image) if (ok and target.id == "gauge_2") else target.image.copy()
        kf = np.c_[np.full((30, 2), 50.0), np.full((30, 2), 50.5)].astype(np.float32)
        return RephotoResult(
            target_id=target.id, success=ok, reason="E_kpa 1.2 px < θ 5 px" if ok else "stuck: no progress",
            target_image=target.image, final_image=final if ok else None, final_key_flow=kf if ok else kf[:0],
            e_kpa_stage1=14.0, e_kpa_final=1.2 if ok else math.nan, e_kpa_history=[14.0, 6.0, 1.9],
            decisions=["translate", "translate"], poses=[("stage1", target.pose)], iterations=2, flight_s=12.0,
            compute_s_per_iter=[0.1, 0.1], timings={"total_s": 1.0}, coarse=SimpleNamespace(final_pose=target.pose),
        )

    return fly


def fake_aligner(target_rgb, current_rgb):
    h, w = target_rgb.shape[:2]
    return SimpleNamespace(flow=np.zeros((h, w, 2), np.float32),
                           keyflow=np.c_[np.full((30, 2), 50.0), np.full((30, 2), 50.5)], e_kpa=0.7)


def deps_for(tmp: Path, drone: FakeDrone, opened: list, flown: list, **fly_kw) -> PatrolDeps:
    sm = fake_site_map(tmp)
    return PatrolDeps(site_map=lambda m, root, cfg: sm, vehicle=fake_vehicle(drone, opened),
                      rephotograph=fake_fly(flown, **fly_kw), localizer=lambda sm, p: object(),
                      aligner=fake_aligner)


CFG = PatrolConfig(flight_logs=False)


def test_patrol_archives_every_target_detects_the_change_and_reports(tmp_path):
    drone, opened, flown = FakeDrone(), [], []
    res = run_patrol(write_mission(tmp_path), root=tmp_path / "data", config=CFG,
                     deps=deps_for(tmp_path, drone, opened, flown, fail=("valve_1",)))
    assert flown == list(TARGETS) and res.flown == list(TARGETS)
    assert drone.calls[:3] == ["mode GUIDED", "arm", "takeoff"] and drone.calls[-1] == "land"
    assert res.status == "complete"
    by_id = {r["target_id"]: r for r in res.rows}
    assert [by_id[t]["status"] for t in TARGETS] == ["ok", "ok", "failed"]
    ar = Archive(res.archive_root)
    d = ar.target_dir(res.patrol_id, "gauge_2")
    for f in ("target.png", "current.png", "aligned.png", "valid.png", "flow.npy", "keyflow.csv", "e_kpa.json",
              "poses.json", "change_mask.png", "change_score.npy", "meta.json"):
        assert (d / f).is_file(), f
    meta = ar.load_meta(res.patrol_id, "gauge_2")
    assert meta["n_regions"] >= 1 and meta["change_score"] > 0.02  # the painted block, not the dimmer light
    x, y, w, h = meta["regions"][0]["bbox"]
    assert 40 <= x + w / 2 <= 130 and 25 <= y + h / 2 <= 95
    assert ar.load_meta(res.patrol_id, "gauge_1")["n_regions"] == 0  # unchanged target, same light
    hist = json.loads((d / "e_kpa.json").read_text())
    assert [h["stage"] for h in hist] == ["stage1", "stage2", "stage2", "final"]
    assert "target" in json.loads((d / "poses.json").read_text())
    failed = ar.load_meta(res.patrol_id, "valve_1")
    assert failed["status"] == "failed" and "stuck" in failed["message"]
    html = res.report.read_text()
    assert "Gauge &lt;b&gt;one&lt;/b&gt;" in html and "<b>one</b>" not in html
    assert (res.report.parent / "summary.csv").is_file() and res.index.is_file()
    assert len(ar.index()) == 3


def test_low_battery_skips_the_rest_and_the_report_marks_them(tmp_path):
    drone, opened, flown = FakeDrone(battery=(90.0, 90.0, 20.0)), [], []
    res = run_patrol(write_mission(tmp_path), root=tmp_path / "data", config=CFG,
                     deps=deps_for(tmp_path, drone, opened, flown))
    statuses = {r["target_id"]: r["status"] for r in res.rows}
    assert flown and statuses[flown[0]] == "ok"
    skipped = [t for t in TARGETS if statuses[t] == "skipped"]
    assert skipped and all(t not in flown for t in skipped)
    assert res.status == "partial"
    html = res.report.read_text()
    assert "battery" in html and "skipped" in html.lower()
    # resume flies the skipped ones only
    drone2, flown2 = FakeDrone(), []
    res2 = run_patrol(write_mission(tmp_path), root=tmp_path / "data", config=CFG, resume=res.patrol_id,
                      deps=deps_for(tmp_path, drone2, [], flown2))
    assert flown2 == skipped and res2.status == "complete" and res2.patrol_id == res.patrol_id


def test_interrupted_patrol_still_reports_and_marks_missing(tmp_path):
    drone, opened, flown = FakeDrone(), [], []

    def stop_after_first(pid, rec):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_patrol(write_mission(tmp_path), root=tmp_path / "data", config=CFG, on_target=stop_after_first,
                   deps=deps_for(tmp_path, drone, opened, flown))
    assert drone.calls[-1] == "land"  # lands even when interrupted
    from rephoto.patrol import archive_root, write_report

    ar = Archive(archive_root(tmp_path / "data"))
    (pid,) = ar.patrols()
    page, _ = write_report(ar.root, pid, tmp_path / "reports")
    html = page.read_text()
    assert html.count("missing") >= 2 and "gauge_2" in html and "valve_1" in html


def test_a_second_patrol_on_the_same_drone_is_refused(tmp_path):
    drone, opened, flown = FakeDrone(), [], []
    mission = write_mission(tmp_path)
    from rephoto.mission import load_mission

    key = drone_key(load_mission(mission))
    assert key == "sim-indoor"
    with drone_lock(tmp_path / "data", key), pytest.raises(PatrolBusy, match="one patrol per drone"):
        run_patrol(mission, root=tmp_path / "data", config=PatrolConfig(lock_timeout_s=0.2, flight_logs=False),
                   deps=deps_for(tmp_path, drone, opened, flown))
    assert opened == [] and flown == []
    run_patrol(mission, root=tmp_path / "data", config=CFG, deps=deps_for(tmp_path, drone, opened, flown))
    assert flown == list(TARGETS)  # the lock is free again


def test_invalid_mission_flies_nothing(tmp_path):
    drone, opened, flown = FakeDrone(), [], []
    bad = write_mission(tmp_path, MISSION.replace("safety:", "safty:"))
    with pytest.raises(MissionError, match=r"mission.yaml:\d+: safty: unknown key"):
        run_patrol(bad, root=tmp_path / "data", config=CFG, deps=deps_for(tmp_path, drone, opened, flown))
    assert opened == [] and flown == [] and not (tmp_path / "data" / "archive").exists()


def test_unanswering_drone_is_a_clear_preflight_error(tmp_path):
    flown = []
    sm = fake_site_map(tmp_path)
    deps = PatrolDeps(site_map=lambda m, root, cfg: sm, rephotograph=fake_fly(flown),
                      localizer=lambda sm, p: object(), aligner=fake_aligner)
    t0 = time.monotonic()
    with pytest.raises(PreflightError, match=r"drone at udpout:127.0.0.1:9 did not answer.*nothing flew"):
        run_patrol(write_mission(tmp_path), root=tmp_path / "data", vehicle_url="udpout:127.0.0.1:9", config=CFG,
                   deps=deps)
    assert time.monotonic() - t0 < 30  # the link's 1 s timeout, plus start-up on a loaded machine
    assert flown == [] and Archive(tmp_path / "data" / "archive").patrols() == []


def test_silent_camera_is_a_clear_preflight_error():
    class NoCamera:
        def camera_info(self, timeout_s):
            raise LinkTimeout("no CAMERA_INFORMATION within 1 s")

    with pytest.raises(PreflightError, match="camera did not answer"):
        _preflight(NoCamera(), PatrolConfig(camera_timeout_s=1))


# ---- resume after a kill ---------------------------------------------------------------------------


def child_main(tmp: str) -> None:
    """Run in a subprocess: a patrol whose second target hangs (the test kills it there)."""
    tmp_path = Path(tmp)
    flown: list = []
    run_patrol(tmp_path / "mission.yaml", root=tmp_path / "data", config=CFG,
               deps=deps_for(tmp_path, FakeDrone(), [], flown, sleep_on="gauge_2",
                             flown_file=tmp_path / "flown.txt"))


def test_resume_after_a_kill_flies_only_the_missing_targets(tmp_path):
    write_mission(tmp_path)
    fake_site_map(tmp_path)
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        import test_patrol
        test_patrol.child_main({str(tmp_path)!r})
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, start_new_session=True)
    ar = Archive(tmp_path / "data" / "archive")
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            pids = ar.patrols()
            if pids and "gauge_1" in ar.archived_targets(pids[0]) and (tmp_path / "flown.txt").is_file() \
                    and "gauge_2" in (tmp_path / "flown.txt").read_text():
                break
            assert proc.poll() is None, "the patrol process ended early"
            time.sleep(0.1)
        else:
            pytest.fail("the patrol never reached its second target")
        os.killpg(proc.pid, signal.SIGKILL)  # mid-way: gauge_1 archived, gauge_2 in flight
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    (pid,) = ar.patrols()
    before = ar.load_meta(pid, "gauge_1")
    first_png = (ar.target_dir(pid, "gauge_1") / "current.png").read_bytes()
    assert ar.archived_targets(pid) == {"gauge_1"}
    assert ar.patrol_info(pid)["status"] == "running"

    drone, flown = FakeDrone(), []
    res = run_patrol(tmp_path / "mission.yaml", root=tmp_path / "data", config=CFG, resume=pid,
                     deps=deps_for(tmp_path, drone, [], flown))
    assert flown == ["gauge_2", "valve_1"]
    assert res.status == "complete" and ar.archived_targets(pid) == set(TARGETS)
    assert ar.load_meta(pid, "gauge_1") == before
    assert (ar.target_dir(pid, "gauge_1") / "current.png").read_bytes() == first_png
    assert len(ar.index()) == 3 and "resumed_utc" in ar.patrol_info(pid)


def test_cli_patrol_reads_the_mission_once_and_flies_what_it_read(tmp_path, monkeypatch):
    import rephoto.mission
    import rephoto.patrol
    from rephoto.cli import main

    loads, flown = [], {}
    real_load = rephoto.mission.load_mission
    monkeypatch.setattr(rephoto.mission, "load_mission", lambda p: loads.append(p) or real_load(p))

    def fly(path, **kw):
        flown.update(kw)
        raise SystemExit(0)

    monkeypatch.setattr(rephoto.patrol, "run_patrol", fly)
    good = write_mission(tmp_path)
    with pytest.raises(SystemExit):
        main(["patrol", "--mission", str(good), "--vehicle", "udpin:127.0.0.1:1", "--data", str(tmp_path / "d")])
    assert len(loads) == 1 and flown["mission"].name == real_load(good).name


def test_cli_patrol_and_fly_refuse_a_bad_mission_with_one_line_per_error(tmp_path, capsys):
    from rephoto.cli import main

    bad = write_mission(tmp_path, MISSION.replace("targets:", "targetz:"))
    assert main(["patrol", "--mission", str(bad), "--data", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert lines[0].startswith("rephoto: error: ") and "Traceback" not in err
    assert any("targets: Field required" in ln for ln in lines) and any("targetz: unknown key" in ln for ln in lines)
    assert all(f"{bad}:" in ln for ln in lines)  # each error names the file and its line
    good = write_mission(tmp_path)
    assert main(["fly", "--mission", str(good), "--target", "nope", "--data", str(tmp_path / "d")]) == 2
    assert "has no target 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_mission_speed_limit_caps_both_stages(tmp_path):
    from rephoto.mission import load_mission
    from rephoto.patrol import patrol_config

    m = load_mission(write_mission(tmp_path, MISSION.replace("safety: {", "safety: {max_speed_m_s: 0.3, ")))
    cfg = patrol_config(m)
    assert cfg.rephoto.coarse.controller.xyz.output_limit == 0.3
    assert cfg.rephoto.interleaved.max_speed_m_s == 0.3
    if getattr(cfg.rephoto, "safety", None) is not None:
        assert cfg.rephoto.safety.max_speed_m_s == 0.3
    fast = patrol_config(load_mission(write_mission(tmp_path, MISSION.replace(
        "safety: {", "safety: {max_speed_m_s: 5, "))))
    from rephoto.stage1.coarse import CoarseConfig

    assert fast.rephoto.coarse.controller.xyz.output_limit == CoarseConfig().controller.xyz.output_limit


def test_a_target_whose_flight_did_not_start_is_handed_back_for_a_retry_and_archived_only_once(tmp_path):
    from rephoto.patrol import PatrolSession, TargetNotStarted

    class FlakyDrone(FakeDrone):
        drops = 1

        def telemetry(self):
            if self.drops and "takeoff" in self.calls:  # the link drops once, before the first target moves
                self.drops -= 1
                raise LinkTimeout("no telemetry within 1 s")
            return super().telemetry()

    drone, flown = FlakyDrone(), []
    with PatrolSession.open(write_mission(tmp_path), root=tmp_path / "data", config=CFG,
                            deps=deps_for(tmp_path, drone, [], flown)) as s:
        first = s.todo[0]
        with pytest.raises(TargetNotStarted, match="not started"):
            s.fly_one(first, retry_ok=True)
        assert flown == [] and s.archived == [] and s.archive.archived_targets(s.patrol_id) == set()
        assert s.fly_one(first, retry_ok=True).status == "ok"
        drone.drops = 1  # without retries (the CLI) it is archived as failed and the patrol goes on
        assert s.fly_one(s.todo[1]).status == "failed"
        assert [r.status for r in map(s.fly_one, s.todo[2:])] == ["ok"]
    res = s.result(report=False)
    assert flown == ["gauge_1", "valve_1"] and res.flown == flown and drone.calls[-1] == "land"
    assert {r["target_id"]: r["status"] for r in res.rows} == {"gauge_1": "ok", "gauge_2": "failed", "valve_1": "ok"}


def test_transit_hands_a_target_back_only_while_nothing_has_moved(tmp_path):
    from dataclasses import replace

    from rephoto.mission import load_mission
    from rephoto.patrol import TargetNotStarted, fly_target

    class Drone(FakeDrone):
        fail_telemetry = True

        def telemetry(self):
            if self.fail_telemetry:
                raise LinkTimeout("no telemetry within 1 s")
            return super().telemetry()

        def goto_ned(self, p, yaw, timeout_s):
            self.calls.append("goto")
            raise LinkTimeout("no position reached")  # it moved, then the link failed

    m = load_mission(write_mission(tmp_path))
    sm = replace(fake_site_map(tmp_path), anchor={"position_ned": [0.0, 0.0, -1.5], "yaw": 0.0})
    drone, flown = Drone(), []
    veh = Vehicle(drone, lambda: _texture(0), lambda: _texture(0))
    args = (veh, sm, object(), m.targets[0], m, patrol_config(m, CFG), fake_fly(flown), fake_aligner, None)
    with pytest.raises(TargetNotStarted, match="before the transit"):
        fly_target(*args)
    assert drone.calls == [] and flown == []
    drone.fail_telemetry = False
    rec = fly_target(*args)  # a transit that moved and failed is archived as failed, never handed back
    assert drone.calls == ["goto"] and rec.status == "failed" and "transit failed" in rec.message and flown == []


def test_the_transit_after_a_rephotographed_target_takes_out_the_drones_wander_against_the_map(tmp_path):
    """At a target it rephotographed, the drone's estimate said it was 0.6 m east of the map's viewpoint (the
    estimate wandered): the route to the next target is planned from where the map puts it, flown shifted."""
    from dataclasses import replace

    from rephoto.mission import load_mission
    from rephoto.patrol import fly_target

    class Drone(FakeDrone):
        here, wander, gotos = np.zeros(3), np.zeros(3), []

        def telemetry(self):
            return SimpleNamespace(**{**vars(super().telemetry()), "position_ned": self.here})

        def goto_ned(self, p, yaw, timeout_s):
            self.gotos.append(np.asarray(p))
            self.here = np.asarray(p)

        def set_gimbal_pitch(self, pitch, wait=True, timeout_s=10.0):
            pass

    m = load_mission(write_mission(tmp_path))
    sm = replace(fake_site_map(tmp_path), anchor={"position_ned": [0.0, 0.0, -1.5], "yaw": 0.0})
    drone, routes, fake = Drone(), [], fake_fly([])

    def fly(drone, *args, **kwargs):  # Stage 2 puts the camera at the viewpoint; the estimate is off by the wander
        res = fake(drone, *args, **kwargs)
        drone.here = sm.target_ned(res.target_id)[0] + drone.wander
        return res

    veh = Vehicle(drone, lambda: _texture(0), lambda: _texture(0),
                  route=lambda a, b: routes.append((np.asarray(a), np.asarray(b))) or [b])
    first, second = m.targets[0], m.targets[1]
    rest = (patrol_config(m, CFG), fly, fake_aligner, None)
    assert fly_target(veh, sm, object(), first, m, *rest).status == "ok"
    assert np.allclose(veh.map_offset, 0.0)  # no wander yet
    drone.wander = np.array([0.0, 0.6, 0.0])
    fly_target(veh, sm, object(), first, m, *rest)
    assert np.allclose(veh.map_offset, drone.wander)
    fly_target(veh, sm, object(), second, m, *rest)
    a, b = routes[-1]
    assert np.allclose(a, sm.target_ned(first.id)[0]) and np.allclose(b, sm.target_ned(second.id)[0])  # on the map
    assert np.allclose(drone.gotos[-1], sm.target_ned(second.id)[0] + drone.wander)  # flown in the drone's frame
