"""`make demo`: the demo mission is what the issue asks for, and (opt-in, minutes) the demo end to end."""

import json
import os
from pathlib import Path

import pytest

from rephoto import demo
from rephoto.mission import load_mission


def test_demo_mission_has_three_targets_other_lighting_and_a_change():
    m = load_mission(demo.DEMO_MISSION)
    assert m.site.kind == "sim" and len(m.targets) >= 3
    assert m.sim is not None and m.sim.lighting != m.sim.target_lighting and len(m.sim.changes) >= 1


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("REPHOTO_DEMO_E2E") != "1",
                    reason="the whole demo (map build + 3-target patrol) takes minutes: set REPHOTO_DEMO_E2E=1")
def test_demo_end_to_end(tmp_path, capsys):
    rc = demo.main(tmp_path / "reports", data=tmp_path / "data")
    summary = json.loads((tmp_path / "reports" / "summary.json").read_text())
    assert rc == 0 and len(summary["rows"]) == 3
    assert sum(r["status"] == "ok" for r in summary["rows"]) >= 2, summary["rows"]
    assert Path(summary["report"]).is_file() and str(summary["report"]) in capsys.readouterr().out
