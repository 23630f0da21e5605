"""`make demo` is an example too: it runs here end to end so it cannot go stale."""

import json
from pathlib import Path

import pytest

from rephoto import demo
from rephoto.flightlog import summarize

pytestmark = pytest.mark.slow


def test_demo_flies_captures_and_logs(tmp_path, capsys):
    assert demo.main(tmp_path) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(summary["captures"]) == demo.DEMO_VIEWPOINTS
    for c in summary["captures"]:
        assert Path(c["still"]).is_file() and Path(c["still"]).parent == tmp_path
        assert c["position_error_m"] < 0.5  # the flight controller's estimate drifts, but not by metres
    log = summarize(tmp_path / "flight.mcap")
    assert log["topics"]["/camera/image"]["messages"] == demo.DEMO_VIEWPOINTS
    assert str(tmp_path) in capsys.readouterr().out
