"""``rephoto bench batch``: per-pair seconds of ``rephoto align --pairs``, one process per method."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rephoto.bench import batch
from rephoto.cli import main
from rephoto.errors import ConfigError


def test_small_synthetic_batch_times_every_method(tmp_path: Path) -> None:
    cfg = batch.BatchBenchConfig(pairs=3, width=160, height=120)  # kadfp, dis, sift
    rows = batch.run(tmp_path / "out", config=cfg, work_dir=tmp_path / "work", real_dir=None)
    assert [r["method"] for r in rows] == ["kadfp", "dis", "sift"]
    for r in rows:
        assert r["pairs"] == 3 and r["aligned"] == 3, r
        assert r["median_pair_s"] > 0 and r["wall_s"] > 0 and r["mean_pair_s_all_in"] > 0
        assert 0 < r["median_align_s"] <= r["median_pair_s"]
        assert r["model_load_s"] >= 0 and r["ratio_to_dis"] > 0 and r["ratio_to_sift"] > 0
    by = {r["method"]: r for r in rows}
    assert by["dis"]["ratio_to_dis"] == 1.0 and by["sift"]["ratio_to_sift"] == 1.0
    saved = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert saved["rows"] == rows and saved["source"] == "synthetic" and saved["command"].startswith("rephoto bench")
    md = (tmp_path / "out" / "batch.md").read_text()
    assert all(c in md for c in batch.COLUMNS) and "Target (KADFP" in md and "commit" in md
    homographies = json.loads((tmp_path / "work" / "pairs" / "homographies.json").read_text())
    assert len(homographies) == 3 and np.asarray(homographies["pair_00"]["H"]).shape == (3, 3)


def test_cli_bench_batch(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["bench", "batch", "--pairs", "2", "--methods", "dis", "--real-dir", str(tmp_path / "none"),
                 "--out", str(out)]) == 0
    assert "| dis | 2 | 2 |" in capsys.readouterr().out
    saved = json.loads((out / "batch.json").read_text())
    assert saved["command"] == "rephoto bench batch --pairs 2 --methods dis" and saved["size"] == "640x480"


def test_real_pairs_use_only_the_held_out_scenes(tmp_path: Path) -> None:
    for scene in ("fountain-P11", "entry-P10", "Herz-Jesus-P8"):
        (tmp_path / "strecha" / scene / "images").mkdir(parents=True)
        for i in range(2):
            (tmp_path / "strecha" / scene / "images" / f"{i:04d}.jpg").write_bytes(b"")
    names = [f"{p.parent.parent.name}/{p.name}" for p in batch.source_photos(tmp_path)]
    assert names == ["fountain-P11/0000.jpg", "entry-P10/0000.jpg", "fountain-P11/0001.jpg", "entry-P10/0001.jpg"]


def test_bad_options_are_one_line(tmp_path: Path, capsys) -> None:
    with pytest.raises(ConfigError, match="methods"):
        batch.BatchBenchConfig(methods=("raft",))
    assert main(["bench", "batch", "--pairs", "0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pairs" in err
