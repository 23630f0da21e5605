"""A real-site patrol end to end against a drone rephoto did not start: a separate vehicle process reached
only over MAVLink and its camera URL, photos only around the target (as a user takes them), a map built
without intrinsics, a take-off from a dock no photo saw, the calibration planned from the map and flown by
`rephoto map calibrate`, a target photo from another camera, and `rephoto patrol` on a `kind: real`
mission in a process where importing `rephoto.sim` raises. The target must be archived under θ with a
report; a geofence that leaves no room for the calibration is refused before anything connects."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from rephoto.bench.realsite import BLOCK_SIM, USER, run_real_site

pytestmark = pytest.mark.slow


def test_real_site_patrol_from_target_photos_only_meets_theta_with_the_simulator_unimportable(tmp_path):
    # the calibration and the patrol on a 4× simulator clock: the flight code keeps to vehicle time, so this
    # only shortens the waits (measured: the patrol 120 s -> 40 s; final E_kpa 1.1-3.2 px over 5 patrols at 4×,
    # 1.5 px at 1×, against θ 5); a real-time patrol is `rephoto bench realsite`'s default. The capture flight
    # (waypoints and stills, no localizer) on an 8× clock, as test_survey's, with all of the user's positions:
    # from 8 photos (3 of 5 positions per height) the self-calibrated map once registered only 2 and was refused
    # (a fresh-clone run, 2026-12-24), where 12 have always registered
    config = replace(USER, targets=("gauge_1",), other_camera="gauge_1", timeout_s=600.0, flight_speedup=4.0,
                     speedup=8.0)
    res = run_real_site(config, tmp_path)
    rows = res["rows"]
    assert set(rows) == {"gauge_1"}, res["stdout"]
    summary = Path(res["report"]).with_name("summary.csv") if res["report"] else None
    why = summary.read_text() if summary is not None and summary.is_file() else res["stdout"]
    assert rows["gauge_1"]["status"] == "ok", why  # the report's message says why a target failed
    assert rows["gauge_1"]["e_kpa_final"] < 5.0  # indoor θ
    version = next((tmp_path / "map" / "versions").glob("v*"))
    manifest = json.loads((version / "manifest.json").read_text())
    assert manifest["config"]["intrinsics"] is None  # the map was self-calibrated
    assert res["report"].endswith("report.html")
    assert "calibration: planned from the map" in Path(res["report"]).read_text()
    targets = json.loads((version / "targets.json").read_text())
    assert targets["gauge_1"]["width"] == 800  # the target photo came from another camera
    anchor = res["calibration"]
    assert "plan" in anchor and anchor["max_residual_m"] < 0.4
    dock = config.dock_ned
    assert ((anchor["position_ned"][0] - dock[0]) ** 2 + (anchor["position_ned"][1] - dock[1]) ** 2) ** 0.5 > 3.0

    # the same map, a geofence band too thin to move up or down in: refused, and nothing connects
    mission = yaml.safe_load((tmp_path / "calibrate.yaml").read_text())
    mission["safety"]["geofence"] = {"min_ned": [-7.0, -3.0, -2.4], "max_ned": [7.0, 3.0, -1.2]}
    mission["link"] = {"mavlink": "udpout:127.0.0.1:9", "timeout_s": 2.0}
    path = tmp_path / "tight.yaml"
    path.write_text(yaml.safe_dump(mission))
    env_cmd = [sys.executable, "-c", BLOCK_SIM, "map", "calibrate", "--mission", str(path)]
    r = subprocess.run(env_cmd, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "REPHOTO_DATA": str(tmp_path / "data")})
    assert r.returncode == 2, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("rephoto: error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "no spot for the drone-frame calibration" in errors[0] and "height" in errors[0]
    assert "localizer worker" not in r.stderr and "flying" not in r.stderr  # refused before anything started
