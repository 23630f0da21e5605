"""A real-site patrol end to end against a drone rephoto did not start: a separate vehicle process reached
only over MAVLink and its camera URL, stills captured from a waypoint file, a map built without
intrinsics, a target photo from another camera, and `rephoto patrol` on a `kind: real` mission in a
process where importing `rephoto.sim` raises. Every target must be archived under θ with a report."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from rephoto.bench.realsite import QUICK, run_real_site

pytestmark = pytest.mark.slow


def test_real_site_patrol_end_to_end_meets_theta_with_the_simulator_unimportable(tmp_path):
    config = replace(QUICK, targets=("gauge_1",), other_camera="gauge_1", home_yaws_deg=(0.0, 30.0, 60.0, 90.0),
                     timeout_s=600.0)
    res = run_real_site(config, tmp_path)
    rows = res["rows"]
    assert set(rows) == {"gauge_1"}, res["stdout"]
    assert rows["gauge_1"]["status"] == "ok", res["stdout"]
    assert rows["gauge_1"]["e_kpa_final"] < 5.0  # indoor θ
    manifest = json.loads(next((tmp_path / "map" / "versions").glob("v*/manifest.json")).read_text())
    assert manifest["config"]["intrinsics"] is None  # the map was self-calibrated
    assert res["report"].endswith("report.html")
    targets = json.loads(next((tmp_path / "map" / "versions").glob("v*/targets.json")).read_text())
    assert targets["gauge_1"]["width"] == 800  # the target photo came from another camera
