"""Patrol maps: staleness (inputs, age, localization health), a failed build keeps the good map,
target photos rendered once, target registration, the calibrated target position and transit routes."""

from __future__ import annotations

import itertools
import json
import time

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto import sitemap
from rephoto.errors import ConfigError, LocalizationFailed
from rephoto.mission import parse_mission
from rephoto.stage1 import mapstore
from rephoto.stage1.calibration import calibrate_from_poses, save_calibration

MISSION = """\
schema_version: 1
name: map test
site: {kind: sim, name: indoor}
map_policy: {max_age_h: 2, min_localized_ratio: 0.6}
targets:
  - {id: gauge_1, viewpoint: gauge_1}
  - {id: gauge_2, viewpoint: gauge_2}
sim: {target_lighting: noon, lighting: dusk}
"""


def mission(text=MISSION):
    return parse_mission(text, __import__("pathlib").Path("m.yaml"))


def fake_version(root, m, *, key=None, built=None, name_suffix=""):
    """A published map version with the files a patrol map has (no SfM model: status only)."""
    mroot = sitemap.map_root(m, root)
    v = mroot / "versions" / mapstore.next_version_name(mroot)
    v.mkdir(parents=True)
    mapstore.write_json(v / mapstore.MANIFEST, {"kind": "build", "config": {}})
    shots = [g.camera_pose_from_vehicle(np.array(p, float), 0.3) for p in ([0, 0, 0], [0, 1, 0], [0, 0, -1],
                                                                           [1, 0, 0])]
    save_calibration(calibrate_from_poses(*shots), v)
    key = key or sitemap.store._json_hash(sitemap.map_inputs(m, sitemap.SiteMapConfig()))
    mapstore.write_json(v / sitemap.SITEMAP_FILE, {"key": key, "built_unix": built or time.time(), "anchor": None})
    mapstore.write_text_atomic(mroot / mapstore.CURRENT, v.name + "\n")
    return v


def test_status_fresh_then_stale_by_inputs_age_and_health(tmp_path):
    m = mission()
    st = sitemap.map_status(m, tmp_path)
    assert not st.fresh and "no map" in st.reason
    v = fake_version(tmp_path, m)
    st = sitemap.map_status(m, tmp_path)
    assert st.fresh and st.version == v
    # another lighting for the target photos: another map
    m2 = mission(MISSION.replace("target_lighting: noon", "target_lighting: morning"))
    assert "inputs changed" in sitemap.map_status(m2, tmp_path).reason
    # a new target at a surveyed viewpoint does not change the survey, one elsewhere does
    def plus(line):
        return mission(MISSION.replace("sim: {", f"  - {line}\nsim: {{"))

    assert sitemap.map_status(plus("{id: gauge_1b, viewpoint: gauge_1, theta_px: 3}"), tmp_path).fresh
    assert "inputs changed" in sitemap.map_status(plus("{id: valve_1, viewpoint: valve_1}"), tmp_path).reason
    # age
    fake_version(tmp_path, m, built=time.time() - 3 * 3600)
    st = sitemap.map_status(m, tmp_path)
    assert not st.fresh and "h old" in st.reason
    v3 = fake_version(tmp_path, m)
    assert sitemap.map_status(m, tmp_path).fresh
    # the last patrol localized too few targets on this version
    sitemap.record_health(m, v3, 0.5, tmp_path)
    st = sitemap.map_status(m, tmp_path)
    assert not st.fresh and "localized 50%" in st.reason
    sitemap.record_health(m, v3, 1.0, tmp_path)
    assert sitemap.map_status(m, tmp_path).fresh


def test_a_failed_build_keeps_the_good_map(tmp_path, monkeypatch):
    m = mission()
    good = fake_version(tmp_path, m, built=time.time() - 5 * 3600)  # stale: a rebuild is due
    monkeypatch.setattr(sitemap.build, "target_photos", lambda mission, root=None, seed=11: {})

    def broken_survey(*a, **k):
        raise LocalizationFailed("survey flight: the vehicle did not answer (test)")

    monkeypatch.setattr("rephoto.stage1.survey.survey", broken_survey)
    with pytest.raises(LocalizationFailed, match="did not answer"):
        sitemap.update_map(m, tmp_path)
    root = sitemap.map_root(m, tmp_path)
    assert mapstore.current_name(root) == good.name and mapstore.versions(root) == [good.name]
    assert not any((sitemap.site_dir(m, tmp_path) / "work").iterdir())  # the build's scratch is gone


def test_target_photos_are_rendered_once_without_scene_changes(tmp_path):
    m = mission(MISSION.replace("lighting: dusk}", "lighting: dusk, changes: ['remove:workbench']}"))
    t0 = time.monotonic()
    photos = sitemap.target_photos(m, tmp_path)
    first = time.monotonic() - t0
    assert sorted(photos) == ["gauge_1", "gauge_2"]
    from rephoto.stage1.features import read_image_rgb

    img = read_image_rgb(photos["gauge_1"])
    assert img.shape == (480, 640, 3) and img.std() > 10
    stamp = photos["gauge_1"].stat().st_mtime_ns
    again = sitemap.target_photos(m, tmp_path)
    assert again == photos and photos["gauge_1"].stat().st_mtime_ns == stamp  # cached
    other = sitemap.target_photos(mission(MISSION.replace("target_lighting: noon", "target_lighting: night")),
                                  tmp_path)
    assert other["gauge_1"] != photos["gauge_1"] and read_image_rgb(other["gauge_1"]).mean() < img.mean()
    print(f"rendered 2 target photos in {first:.1f} s")


class _Loc:
    def __init__(self, fail=()):
        self.fail, self.calls = set(fail), 0

    def localize(self, rgb, K):
        self.calls += 1
        if int(rgb[0, 0, 0]) in self.fail:
            raise LocalizationFailed("only 3 inliers (fake)")
        t = [0.0, 0.0, float(rgb[0, 0, 0])]
        return type("R", (), {"to_json": lambda self: {"R": np.eye(3).tolist(), "t": t}})()


def test_register_targets_only_new_or_changed_photos_and_enforces_the_ratio(tmp_path):
    import cv2

    v = tmp_path / "v"
    v.mkdir()
    photos = {}
    for i in range(3):
        p = tmp_path / f"t{i}.png"
        cv2.imwrite(str(p), np.full((16, 16, 3), 100 + i, np.uint8))
        photos[f"t{i}"] = p
    loc = _Loc()
    assert sitemap.store._register_targets(v, photos, loc, 0.9) == (3, [])
    assert loc.calls == 3
    sitemap.store._register_targets(v, photos, loc, 0.9)
    assert loc.calls == 3  # nothing changed: nothing localized again
    cv2.imwrite(str(photos["t1"]), np.full((16, 16, 3), 109, np.uint8))
    sitemap.store._register_targets(v, photos, loc, 0.9)
    assert loc.calls == 4 and json.loads((v / "targets.json").read_text())["t1"]["t"][2] == 109.0
    cv2.imwrite(str(photos["t2"]), np.full((16, 16, 3), 107, np.uint8))
    with pytest.raises(LocalizationFailed, match="only 2 of 3 target photos"):
        sitemap.store._register_targets(v, photos, _Loc(fail={107}), 0.9)
    assert "t2" not in json.loads((v / "targets.json").read_text())


def test_target_position_through_the_calibration_and_its_anchor():
    # map frame = a similarity of NED (scale 2, turned 30°, shifted); calibration flown at yaw 0.4 rad
    S = g.Similarity(2.0, g.rot_z(0.5), np.array([1.0, -2.0, 0.3]))
    anchor_p, anchor_yaw = np.array([1.0, 2.0, -1.5]), 0.4
    shots = [S.apply_pose(g.camera_pose_from_vehicle(anchor_p + g.frd_to_ned(np.array(m, float), anchor_yaw),
                                                     anchor_yaw)) for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1],
                                                                            [1, 0, 0])]
    calib = calibrate_from_poses(*shots)
    want_p, want_yaw, want_pitch = np.array([3.0, -1.0, -2.0]), -0.7, 0.1
    target = sitemap.TargetEntry("t", None, S.apply_pose(g.camera_pose_from_vehicle(want_p, want_yaw, want_pitch)),
                                 "")
    sm = sitemap.SiteMap(None, None, calib, {"position_ned": anchor_p.tolist(), "yaw": anchor_yaw}, {"t": target},
                         {})
    p, yaw, pitch = sm.target_ned("t")
    np.testing.assert_allclose(p, want_p, atol=1e-6)
    assert yaw == pytest.approx(want_yaw, abs=1e-6) and pitch == pytest.approx(want_pitch, abs=1e-6)
    assert sitemap.SiteMap(None, None, calib, None, {"t": target}, {}).target_ned("t") is None


def test_transit_routes_between_the_demo_targets_keep_clear():
    from rephoto.sim.sites import get_site
    from rephoto.stage1.survey import positions_ok, site_triangles

    site = get_site("indoor")
    cfg = sitemap.SiteMapConfig()
    route = sitemap.plan_route(site, cfg)
    tris = site_triangles(site)
    check = __import__("dataclasses").replace(cfg.survey, fence_margin_m=0.45, clearance_m=0.3)
    stops = [np.array([0.0, 0.0, -1.5])] + [np.array(site.viewpoints[n].position_ned) for n in
                                             ("gauge_1", "gauge_2", "valve_1")]
    for a, b in itertools.pairwise(stops):
        pts = route(a, b)
        np.testing.assert_allclose(pts[-1], b)
        legs = [a, *pts]
        for x, y in itertools.pairwise(legs):
            samples = x + (y - x) * np.linspace(0, 1, 30)[:, None]
            assert positions_ok(samples, site, tris, check).all()
    with pytest.raises(ConfigError, match="no clear flight path"):
        route(stops[0], np.array([0.0, 0.0, -40.0]))


def test_target_position_through_the_map_frame_where_the_photos_carry_positions():
    """The map frame (fitted over the whole survey) is used over a calibration whose short moves are off."""
    from rephoto.stage1.calibration_plan import MapFrame

    S = g.Similarity(2.0, g.rot_z(0.5), np.array([1.0, -2.0, 0.3]))  # NED -> SfM
    anchor_p, anchor_yaw = np.array([1.0, 2.0, -1.5]), 0.4
    tilted = anchor_yaw + 0.2  # the calibration's moves measured 0.2 rad off: metres at a far target
    shots = [S.apply_pose(g.camera_pose_from_vehicle(anchor_p + g.frd_to_ned(np.array(m, float), tilted), tilted))
             for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])]
    want_p, want_yaw, want_pitch = np.array([20.0, -9.0, -2.0]), -0.7, 0.1
    target = sitemap.TargetEntry("t", None, S.apply_pose(g.camera_pose_from_vehicle(want_p, want_yaw, want_pitch)),
                                 "")
    sm = sitemap.SiteMap(None, None, calibrate_from_poses(*shots), {"position_ned": anchor_p.tolist(),
                                                                    "yaw": anchor_yaw}, {"t": target}, {})
    assert sm.map_frame is None  # no version folder, no recorded positions
    assert np.linalg.norm(sm.target_ned("t")[0] - want_p) > 2.0
    sm.__dict__["map_frame"] = MapFrame(1 / S.s, S.R.T, -S.R.T @ S.t / S.s, 0.0, 10)  # SfM -> NED
    p, yaw, pitch = sm.target_ned("t")
    np.testing.assert_allclose(p, want_p, atol=1e-6)
    assert yaw == pytest.approx(want_yaw, abs=1e-6) and pitch == pytest.approx(want_pitch, abs=1e-6)

