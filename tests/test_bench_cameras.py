"""`rephoto bench cameras --quick` on the real Strecha photos (skipped without ../shared)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rephoto.bench import cameras

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def test_quick_run_scores_every_variant(tmp_path: Path) -> None:
    if not (REAL / "strecha" / "fountain-P11").is_dir():
        pytest.skip(f"Strecha photos not present at {REAL}")
    cfg = cameras.BENCH_PRESETS["quick"]
    rows = cameras.run(tmp_path, quick=True, real_dir=REAL)
    got = {(r["suite"], r["variant"], r["regrid"], r["method"]): r for r in rows}
    for suite in cameras.SUITES:
        for m in cfg.methods:
            for v in cameras.VARIANTS:
                for mode in cameras._modes(v):
                    r = got[(suite, v, mode, m)]
                    assert r["pairs"] == 1 and r["aligned"] == 1.0 and r["kf_count"] >= 50, r
            same = got[(suite, "same", "same", m)]
            assert same["ratio"] == 1.0 and 0 < same["error_px"] < 0.5
            # the EXIF-rotated file reads back upright: the same pair, up to JPEG noise
            assert got[(suite, "exif_rot90", "same", m)]["ratio"] == pytest.approx(1.0, abs=0.2)
            for v in ("scale0.75", "scale1.5", "crop4:3"):
                # with intrinsics E_kpa is the views' real misalignment, whatever the zoom ...
                assert got[(suite, v, "intrinsics", m)]["e_kpa_px"] == pytest.approx(same["e_kpa_px"], rel=0.1)
                # ... and a fitted grid absorbs most of it
                assert got[(suite, v, "matches", m)]["e_kpa_px"] < 0.5 * same["e_kpa_px"]
            assert got[(suite, "scale1.5", "intrinsics", m)]["ratio"] < 1.2
    out = json.loads((tmp_path / "cameras.json").read_text())
    assert out["command"] == "rephoto bench cameras --quick" and out["targets"]
    assert out["pairs"] == {"strecha": 1, "warped": 1}
    assert (tmp_path / "cameras.md").read_text().count(" | scale0.5 | ") == 2 * 2 * len(cfg.methods)


def test_missing_photos_give_a_skipped_row(tmp_path: Path) -> None:
    cfg = cameras.CamerasBenchConfig(methods=("dis",), pairs_per_scene=1)
    rows = cameras.run(tmp_path / "out", config=cfg, real_dir=tmp_path / "none")
    assert len(rows) == 1 and rows[0]["note"].startswith("skipped: no Strecha photos")
    assert (tmp_path / "out" / "cameras.md").is_file()
