"""``rephoto bench video`` shrunk: one preset, one second of frames, tiny frames; it writes its table."""

import json

from rephoto.bench.video import COLUMNS, VideoBenchConfig, main


def test_bench_video_measures_the_paper_latency_and_writes_json_and_markdown(tmp_path):
    config = VideoBenchConfig(conditions=("paper",), jitter_ms=(0.0,), rtsp=False, seconds=1.0, warmup_s=0.6,
                              width=64, height=48)
    out = main(config, tmp_path)
    (row,) = json.loads((tmp_path / "video.json").read_text())["rows"]
    assert set(COLUMNS) <= set(row) and row["transport"] == "RTP/UDP" and row["frames"] >= 5
    assert row["true_latency_ms"] >= 160.0 and row["receipt_err_median_ms"] >= 160.0
    assert row["capture_err_p95_ms"] < 20.0 and row["latency_err_p95_ms"] < 20.0
    assert "| paper | RTP/UDP | 160 |" in (tmp_path / "video.md").read_text() and out["md"].endswith("video.md")
