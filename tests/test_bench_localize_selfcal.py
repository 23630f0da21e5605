"""``bench localize --real`` with the self-calibrated map: ratios, camera errors, summary (real run skips
without ../shared)."""

import json
import math

import numpy as np
import pytest

from rephoto.bench.localize import DEFAULT_ROOT, SELFCAL, _add_ratios, _selfcal_summary, run_real


def _row(method, lighting, cm, deg, **kw):
    return {"scene": "s", "method": method, "lighting": lighting, "queries": 4, "localized": 4, "median_cm": cm,
            "median_deg": deg, **kw}


def test_ratios_and_summary_against_the_known_camera_map():
    rows = [_row("rephoto", "as_taken", 1.0, 0.05), _row(SELFCAL, "as_taken", 1.2, 0.06, focal_err_pct=0.1),
            _row("rephoto", "dark", 2.0, 0.10), _row(SELFCAL, "dark", 2.0, 0.15, focal_err_pct=0.1)]
    _add_ratios(rows)
    assert "ratio_to_rephoto" not in rows[0]
    assert rows[1]["ratio_to_rephoto"] == pytest.approx(1.2) and rows[1]["ratio_deg_to_rephoto"] == pytest.approx(1.2)
    assert rows[3]["ratio_deg_to_rephoto"] == pytest.approx(1.5)
    s = _selfcal_summary(rows)
    assert s["selfcal_worst_ratio_deg"] == pytest.approx(1.5) and s["selfcal_worst_ratio_cm"] == pytest.approx(1.2)
    assert s["selfcal_meets_target"] is False
    rows[3]["median_deg"] = 0.12
    _add_ratios(rows)
    assert _selfcal_summary(rows)["selfcal_meets_target"] is True
    rows[3]["localized"] = 3  # a query lost: short of the target whatever the ratios
    assert _selfcal_summary(rows)["selfcal_meets_target"] is False


@pytest.mark.slow
@pytest.mark.skipif(not (DEFAULT_ROOT / "Herz-Jesus-P8").is_dir(), reason="../shared data absent")
def test_selfcal_rows_on_herz_jesus_half_resolution(tmp_path):
    rows = run_real(tmp_path, ["Herz-Jesus-P8"], scale=0.5, with_baseline=False)
    sc = [r for r in rows if r["method"] == SELFCAL]
    assert {r["lighting"] for r in sc} == {"as_taken", "dark", "evening"}
    for r in sc:
        assert r["localized"] == r["queries"] == 4, r
        assert abs(r["focal_err_pct"]) < 2.5 and r["pp_err_px"] < 5.0, r  # half scale: 4 photos of 512 px
        assert np.isfinite(r["ratio_to_rephoto"]) and np.isfinite(r["ratio_deg_to_rephoto"])
        assert r["median_cm"] < 5.0 and r["median_deg"] < 0.3, r
        assert np.isfinite(r["map_align_cm"]) and r["map_align_cm"] < 5.0, r  # as tests/stage1/test_strecha.py did
    data = json.loads((tmp_path / "localize_real.json").read_text())
    assert not math.isnan(data["selfcal_worst_ratio_cm"]) and "selfcal_meets_target" in data
    assert "ratio_deg_to_rephoto" in (tmp_path / "localize_real.md").read_text()
