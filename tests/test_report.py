"""Patrol reports: escaping, missing targets, CSV, index, and a real headless Chromium screenshot."""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from rephoto.archive import Archive, TargetRecord
from rephoto.report import build_index, build_report

CHROMIUM = Path("/usr/bin/chromium")
EVIL = "<script>alert(1)</script>"


def _scene(seed: int, shift: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((240, 320, 3), (200, 190, 170), np.uint8)
    for _ in range(12):
        x, y = (int(v) for v in rng.integers(10, 280, 2))
        cv2.rectangle(img, (x + shift, y), (x + shift + 40, y + 30), tuple(int(c) for c in rng.integers(0, 120, 3)), -1)
    return img


def _archive(root: Path) -> tuple[Archive, str]:
    ar = Archive(root)
    p0 = ar.new_patrol("yard <demo>", site="yard & co", targets=["door_1"], patrol_id="20260101T000000Z-yard-0001")
    p1 = ar.new_patrol(
        "yard <demo>", site="yard & co", targets=["door_1", "meter_1", "ghost"], patrol_id="20260102T000000Z-yard-0002"
    )
    for pid, final in ((p0, 2.5), (p1, 1.2)):
        target, current = _scene(1), _scene(1, shift=6)
        score = np.zeros((240, 320), np.float32)
        score[100:160, 120:200] = 0.55  # maps to green in the heatmap: red/blue come from the blend
        ar.save_target(
            pid,
            TargetRecord(
                target_id="door_1",
                name=EVIL,
                target_rgb=target,
                current_rgb=current,
                aligned_rgb=current,
                keyflow=np.array([[50.0, 50.0, 56.0, 50.0]]),
                e_kpa_history=[{"stage": "stage1", "e_kpa": e} for e in (30.0, 12.0)]
                + [{"stage": "stage2", "e_kpa": e} for e in (5.0, final)],
                e_kpa_stage1=12.0,
                e_kpa_final=final,
                change_mask=score > 0.5,
                change_score_map=score,
                change_score=float((score > 0.5).mean()),
                regions=[{"bbox": [120, 100, 80, 60], "area": 4800, "score": 0.55}],
            ),
        )
    # a target archived without a new photo (failed), and "ghost" never archived (patrol killed)
    ar.save_target(
        p1,
        TargetRecord(
            target_id="meter_1",
            name="Meter",
            target_rgb=_scene(2),
            status="failed",
            message="Stage 1: localization failed",
        ),
    )
    return ar, p1


def test_report_escapes_and_marks_missing(tmp_path):
    ar, pid = _archive(tmp_path / "arch")
    html_path = build_report(ar.root, pid, tmp_path / "reports")
    html = html_path.read_text()
    assert EVIL not in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "yard &lt;demo&gt;" in html and "yard &amp; co" in html
    assert re.search(r'id="t-ghost"', html) and "missing: this target was planned" in html
    assert "Partial patrol: 1 of 3" in html
    assert "missing: new photo" in html  # the failed target lacks its new photo
    # self-contained: images inline, nothing fetched
    assert html.count('src="data:image/jpeg;base64,') >= 6
    assert not re.search(r'(src|href)="(https?:)?//', html)
    assert html.count("<svg") >= 3
    csv = pd.read_csv(html_path.parent / "summary.csv")
    assert list(csv.target_id) == ["door_1", "meter_1", "ghost"]
    assert list(csv.status) == ["ok", "failed", "missing"]
    assert csv.e_kpa_final.iloc[0] == pytest.approx(1.2)
    idx = build_index(ar.root, tmp_path / "reports").read_text()
    assert idx.index("20260102T000000Z-yard-0002") < idx.index("20260101T000000Z-yard-0001")  # newest first
    assert 'href="20260102T000000Z-yard-0002/report.html"' in idx


def test_report_in_headless_chromium(tmp_path):
    if not CHROMIUM.exists():
        pytest.skip("/usr/bin/chromium absent (apt-get install chromium)")
    ar, pid = _archive(tmp_path / "arch")
    html_path = build_report(ar.root, pid, tmp_path / "reports")
    shot = tmp_path / "shot.png"
    profile = tempfile.mkdtemp(prefix="chromium-profile-", dir=tmp_path)
    cmd = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", f"--screenshot={shot}", "--window-size=1280,2000",
        "--hide-scrollbars", html_path.resolve().as_uri(),
    ]  # fmt: skip
    try:
        subprocess.run(cmd, capture_output=True, timeout=60, check=False)
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    assert shot.is_file(), "chromium wrote no screenshot"
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1280)
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.int16)
    assert rgb.std() > 20, "screenshot looks blank"
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    red = ((r > 200) & (g < 70) & (b < 70)).sum()  # blend edges; links and labels use other hues
    blue = ((b > 200) & (r < 70) & (g < 70)).sum()
    assert red > 200 and blue > 200, f"blend edge colours not visible (red {red}, blue {blue} px)"
    assert (rgb.reshape(-1, 3) != 255).any(axis=1).mean() > 0.15  # far from an empty white page


def test_build_for_run_names(tmp_path):
    from rephoto.errors import InputFileError
    from rephoto.report import build_for

    ar, pid = _archive(tmp_path / "arch")
    out = tmp_path / "reports"
    assert build_for("latest", ar.root, out) == out / pid / "report.html"
    assert (out / "index.html").is_file()
    assert build_for(str(ar.root), tmp_path / "elsewhere", tmp_path / "r2") == tmp_path / "r2" / "index.html"
    assert (tmp_path / "r2" / "20260101T000000Z-yard-0001" / "report.html").is_file()
    with pytest.raises(InputFileError, match="no patrol 'nope'"):
        build_for("nope", ar.root, out)


def test_report_names_where_the_calibration_was_flown(tmp_path):
    ar = Archive(tmp_path / "arch")
    calib = {"planned": True, "position_ned": [2.2, 0.4, -1.55], "yaw_deg": 90.0, "residual_m": 0.031,
             "max_residual_m": 0.044, "moves": [{"name": "back", "length_m": 1.0}, {"name": "left", "length_m": 0.75},
                                                 {"name": "down", "length_m": 0.5}]}
    pid = ar.new_patrol("hall", site="hall", targets=["door_1"], meta={"calibration": calib})
    html = build_report(ar.root, pid, tmp_path / "reports").read_text()
    assert "calibration: planned from the map" in html
    assert "back 1.00 m, left 0.75 m, down 0.50 m" in html and "residual 3.1 cm (largest 4.4 cm)" in html
    assert "(2.2, 0.4, -1.55)" in html


def test_cli_report_reads_rephoto_data_as_patrol_does(tmp_path, monkeypatch, capsys):
    from rephoto.cli import main

    _ar, pid = _archive(tmp_path / "data" / "archive")  # where a patrol with $REPHOTO_DATA keeps it
    monkeypatch.setenv("REPHOTO_DATA", str(tmp_path / "data"))
    monkeypatch.delenv("REPHOTO_REPORTS", raising=False)
    monkeypatch.chdir(tmp_path)
    assert main(["report", "latest"]) == 0
    page = tmp_path / "data" / "reports" / pid / "report.html"
    assert page.is_file() and f"report: {page}" in capsys.readouterr().out
