"""Batch alignment (``rephoto align --pairs``): one model load, every line checked first."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rephoto.errors import InputFileError
from rephoto.stage2 import batch
from rephoto.stage2.kadfp.warps import AffineWarp, warp_image


def _write(path: Path, img: np.ndarray) -> Path:
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return path


@pytest.fixture
def pairs_dir(tmp_path: Path, photo: np.ndarray) -> Path:
    """target.png and two shifted copies of it, (3, 2) px and (-2, 1) px."""
    _write(tmp_path / "target.png", photo)
    for name, (dx, dy) in {"a.png": (3.0, 2.0), "b.png": (-2.0, 1.0)}.items():
        cur, _ = warp_image(photo, AffineWarp(np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])), photo.shape[:2])
        _write(tmp_path / name, cur)
    return tmp_path


def _pairs_file(d: Path, text: str) -> Path:
    p = d / "pairs.csv"
    p.write_text(text)
    return p


def test_batch_aligns_every_pair_into_its_folder(pairs_dir: Path) -> None:
    pf = _pairs_file(pairs_dir, "name,target,current\nshift_a,target.png,a.png\n,target.png,b.png\n")
    summary = batch.align_pairs(pf, pairs_dir / "out", method="dis")
    assert summary["pairs"] == 2 and summary["aligned"] == 2
    names = [r["name"] for r in summary["rows"]]
    assert names == ["shift_a", "pair_3"]  # the unnamed pair is named by its line
    for name, shift in zip(names, [(3.0, 2.0), (-2.0, 1.0)], strict=True):
        flow = np.load(pairs_dir / "out" / name / "flow.npy")
        np.testing.assert_allclose(np.median(flow.reshape(-1, 2), axis=0), shift, atol=0.3)
        assert json.loads((pairs_dir / "out" / name / "result.json").read_text())["aligned"]
    with open(pairs_dir / "out" / "pairs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == names
    # E_kpa is the misalignment itself: the shift's length
    np.testing.assert_allclose([float(r["e_kpa"]) for r in rows], [np.hypot(3, 2), np.hypot(2, 1)], atol=0.5)
    assert summary["median_pair_s"] > 0 and summary["model_load_s"] >= 0


@pytest.mark.parametrize(("text", "want"), [
    ("target,current\ntarget.png,a.png\ntarget.png,missing.png\n", "pairs.csv:3: current: no such image"),
    ("target,current\n,a.png\n", "pairs.csv:2: target: missing"),
    ("target,photo\ntarget.png,a.png\n", "pairs.csv:1: header"),
    ("name,target,current\nx,target.png,a.png\nx,target.png,b.png\n", "pairs.csv:3: name: 'x' again (line 2)"),
    ("name,target,current\n../up,target.png,a.png\n", "pairs.csv:2: name"),
    ("target,current,target_intrinsics\ntarget.png,a.png,\"500,500,128,128\"\n",
     "pairs.csv:2: target_intrinsics, current_intrinsics: give both or neither"),
    ("target,current,target_intrinsics,current_intrinsics\ntarget.png,a.png,\"-1,5,1,1\",\"1,1,1,1\"\n",
     "pairs.csv:2: target_intrinsics: focal lengths"),
])
def test_a_bad_line_is_named(pairs_dir: Path, text: str, want: str) -> None:
    with pytest.raises(InputFileError, match=want.replace("(", r"\(").replace(")", r"\)")):
        batch.read_pairs(_pairs_file(pairs_dir, text))


def test_inputs_are_checked_before_the_model_loads(pairs_dir: Path) -> None:
    (pairs_dir / "junk.png").write_bytes(b"not an image")
    pf = _pairs_file(pairs_dir, "target,current\ntarget.png,a.png\ntarget.png,junk.png\n")
    # a missing checkpoint would be its own error; the undecodable image on line 3 comes first
    with pytest.raises(InputFileError, match=r"line 3: .*junk\.png"):
        batch.align_pairs(pf, pairs_dir / "out", method="kadfp", checkpoint=pairs_dir / "no-such.pt")
    assert not (pairs_dir / "out").exists()


def test_cli_batch_mode_and_its_bad_input(pairs_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rephoto.cli import main

    pf = _pairs_file(pairs_dir, "target,current\ntarget.png,a.png\n")
    assert main(["align", "--pairs", str(pf), "--out", str(pairs_dir / "out"), "--method", "dis"]) == 0
    assert "1/1 aligned (dis)" in capsys.readouterr().out
    assert main(["align", "target.png", "--pairs", str(pf), "--out", str(pairs_dir / "o2")]) == 2
    _pairs_file(pairs_dir, "target,current\ntarget.png,gone.png\n")
    assert main(["align", "--pairs", str(pf), "--out", str(pairs_dir / "o3")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and f"{pf}:2: current: no such image" in err and "Traceback" not in err
