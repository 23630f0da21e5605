"""``rephoto bench basin``'s own parts: starts placed at a level of true E_kpa (checked against the ground truth
again), a level that cannot be placed refused, bad options one line, and the table per site, mode and level."""

import math
from dataclasses import dataclass

import numpy as np
import pytest

from rephoto import geometry
from rephoto.bench import basin
from rephoto.cli import main
from rephoto.errors import ConfigError
from rephoto.geometry import Intrinsics
from rephoto.sim.groundtruth import keypoint_alignment_error
from rephoto.sim.lighting import get_lighting
from rephoto.sim.render import Renderer
from rephoto.sim.sites import get_site
from rephoto.stage2.keypoints import detect_keypoints


@dataclass
class Viewpoint:
    position_ned: tuple
    yaw: float
    gimbal_pitch: float


VP = Viewpoint((0.0, 0.0, -1.5), 0.3, -0.1)


def _px_per_offset(pose):
    """A stand-in score: 100 px per metre of centre offset and per 0.1 rad of rotation from the viewpoint."""
    ref = geometry.camera_pose_from_vehicle(np.array(VP.position_ned), VP.yaw, VP.gimbal_pitch)
    d, a = geometry.pose_error(pose, ref)
    return 100.0 * d + 1000.0 * a


@pytest.mark.parametrize("level", [10.0, 50.0, 200.0])
def test_a_start_is_placed_at_its_level_with_position_and_rotation_both_off(level):
    s = basin.place_start(_px_per_offset, VP, level, np.random.default_rng(3), lambda p: True, tolerance=0.1)
    assert s is not None and abs(s.e_kpa_true - level) <= 0.1 * level
    pose = geometry.camera_pose_from_vehicle(s.position, s.yaw, s.pitch)
    assert _px_per_offset(pose) == pytest.approx(s.e_kpa_true)
    assert np.linalg.norm(s.position - np.array(VP.position_ned)) > 0 and abs(s.yaw - VP.yaw) > 0


def test_a_level_with_no_clear_start_is_none_and_the_site_refuses_it():
    rng = np.random.default_rng(0)
    assert basin.place_start(_px_per_offset, VP, 50.0, rng, lambda p: False, tolerance=0.1) is None
    assert basin.place_start(lambda pose: 1.0, VP, 50.0, rng, lambda p: True, tolerance=0.1) is None  # never that far


def test_on_the_indoor_site_the_placed_start_has_that_true_e_kpa():
    site = get_site("indoor")
    vp = site.viewpoints["gauge_1"]
    K = Intrinsics.from_hfov(320, 240, math.radians(70))
    with Renderer(site, get_lighting("noon")) as r:
        target_pose = vp.camera_pose()
        kps = detect_keypoints(r.render(target_pose, K).rgb)

        def score(pose):
            return keypoint_alignment_error(r, target_pose, K, pose, K, kps)[0]

        s = basin.place_start(score, vp, 25.0, np.random.default_rng(1), lambda p: True, tolerance=0.15)
        assert s is not None
        e, n = keypoint_alignment_error(r, target_pose, K, geometry.camera_pose_from_vehicle(s.position, s.yaw,
                                                                                                s.pitch), K, kps)
    assert 25.0 * 0.85 <= e <= 25.0 * 1.15 and n > 20


@pytest.mark.parametrize("argv, why", [
    (["--levels", "10,900"], "--levels must be in (0, 400]"),
    (["--modes", "capture,cnn_encoder"], "--modes"),
    (["--conditions", "stormy"], "stormy"),
    (["--sites", "moon"], "unknown sites"),
])
def test_bad_options_are_one_line_and_exit_2(argv, why, capsys, tmp_path):
    assert main(["bench", "basin", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0], err
    assert not any(tmp_path.iterdir())  # nothing built, nothing flown


def _row(site, mode, level, e0, e1, ok, steps=5):
    return {"site": site, "mode": mode, "level_px": level, "start_e_kpa_true": e0, "e_kpa_true": e1, "success": ok,
            "steps": steps, "time_s": 10.0 * steps, "pos_err_m": 0.01, "rot_err_deg": 0.1, "autopilot": "rephoto",
            "conditions": "calm"}


def test_the_table_has_a_row_per_site_mode_and_level_and_over_all_sites():
    cfg = basin.BasinConfig(sites=("indoor", "yard"), levels_px=(10.0, 50.0), modes=("capture",), trials=2)
    trials = [_row("indoor", "capture", 10.0, 10.5, 0.8, True), _row("indoor", "capture", 10.0, 9.8, 6.0, False),
              _row("yard", "capture", 50.0, 51.0, 1.5, True, steps=9), {"site": "yard", "skipped": True}]
    rows = {(r["site"], r["level_px"]): r for r in basin.table(trials, cfg)}
    assert set(rows) == {(s, lv) for s in ("indoor", "yard", "all") for lv in (10.0, 50.0)}
    assert rows[("indoor", 10.0)]["success_pct"] == 50.0 and rows[("indoor", 10.0)]["trials"] == 2
    assert rows[("indoor", 10.0)]["median_e_kpa_true"] == pytest.approx(3.4)
    assert rows[("all", 50.0)]["median_steps"] == 9 and rows[("yard", 10.0)]["trials"] == 0


def test_the_config_refuses_what_cannot_run():
    with pytest.raises(ConfigError, match="trials"):
        basin.BasinConfig(trials=0)
    with pytest.raises(ConfigError, match="tolerance"):
        basin.BasinConfig(tolerance=1.5)


def test_basin_starts_are_put_where_they_were_placed_not_where_a_transit_would_end():
    assert basin.BasinConfig().bench.start == "near"
