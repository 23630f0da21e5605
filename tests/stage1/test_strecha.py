"""Real photos: one Strecha scene at half resolution (skips when ../shared is absent)."""

import numpy as np
import pytest

from rephoto.bench.localize import DEFAULT_ROOT, run_real

pytestmark = pytest.mark.skipif(not (DEFAULT_ROOT / "Herz-Jesus-P8").is_dir(), reason="../shared data absent")


@pytest.mark.slow
def test_herz_jesus_half_resolution(tmp_path):
    # the known-camera map only: the self-calibrated one is built and held to the same bounds by
    # tests/test_bench_localize_selfcal.py (building it here too doubled this test's time)
    rows = run_real(tmp_path, ["Herz-Jesus-P8"], scale=0.5, with_baseline=False, write=False, selfcal=False)
    by_light = {r["lighting"]: r for r in rows}
    assert set(by_light) == {"as_taken", "dark", "evening"}
    assert {r["method"] for r in rows} == {"rephoto"}
    for r in rows:
        assert r["localized"] == r["queries"] == 4, r
        assert r["median_cm"] < 5.0, r
        assert r["median_deg"] < 0.3, r
        assert np.isfinite(r["map_align_cm"]) and r["map_align_cm"] < 5.0
