"""The prepared GPU training job (gpu_job.py), on its CPU fallback and its calibrated schedule."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from rephoto.stage2.kadfp import gpu_job
from rephoto.stage2.kadfp.checkpoint import SHIPPED, load_model, read_checkpoint
from rephoto.stage2.kadfp.config import MODEL_PRESETS
from rephoto.stage2.kadfp.train import PRESETS, lr_at

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def textures(tmp_path: Path) -> Path:
    """Three random-texture 128×128 jpgs (fixed seed)."""
    d = tmp_path / "photos"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        img = cv2.resize(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), (128, 128), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(d / f"t{i}.jpg"), img)
    return d


def _run(tmp_path: Path, *args: str) -> int:
    return gpu_job.main([*args, "--out", str(tmp_path / "out"), "--work", str(tmp_path / "work")])


def test_cpu_fallback_end_to_end(tmp_path: Path, textures: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gpu_job.torch.cuda, "is_available", lambda: False)  # the fallback even on a GPU box
    missing = tmp_path / "nope"
    assert _run(tmp_path, "--preset", "small", "--from", "scratch", "--cpu-steps", "2",
                "--data", str(textures), str(missing)) == 0
    out = tmp_path / "out"
    model, blob = load_model(out / "kadfp.pt")
    assert model.cfg == MODEL_PRESETS["small"] and blob["optimizer"] is None and blob["step"] == 2
    assert blob["extra"]["training"]["machine"].startswith("cpu")
    assert blob["extra"]["training"]["data"] == [str(textures)]  # the missing folder skipped
    with (out / "loss_curve.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["1", "2"] and list(rows[0]) == list(gpu_job.CSV_COLUMNS)
    assert all(math.isfinite(float(r["total"])) and float(r["total"]) > 0 for r in rows)
    assert len((out / "loss_log.jsonl").read_text().splitlines()) == 2
    s = json.loads((out / "summary.json").read_text())
    assert (s["device"], s["steps"], s["preset"], s["from"], s["batch_size"]) == ("cpu", 2, "small", "scratch", 1)
    assert s["steps_per_s"] > 0 and s["loss_last"]["total"] > 0
    md = (out / "TRAINING.md").read_text()
    assert "**Machine:** cpu (torch" in md and "gpu_job" in md
    assert (out / "loss_curve.png").is_file() == s["plot"].endswith("written")


def test_from_shipped_one_cpu_step(tmp_path: Path, textures: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The shipped weights are the small model, so the default --from shipped trains them."""
    assert read_checkpoint(SHIPPED)["model_config"] == MODEL_PRESETS["small"].to_dict()
    monkeypatch.setattr(gpu_job.torch.cuda, "is_available", lambda: False)
    assert _run(tmp_path, "--cpu-steps", "1", "--data", str(textures)) == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert (s["device"], s["steps"], s["from"], s["lr"]) == ("cpu", 1, "shipped", 2e-4)
    assert read_checkpoint(tmp_path / "work" / "checkpoint.pt")["extra"]["init"] == str(SHIPPED)


@pytest.mark.parametrize("args, says", [
    ([], "no training data"),
    (["--data", "{tmp}/nope"], "no training data"),
    (["--preset", "paper", "--data", "{photos}"], "--from shipped needs the small model"),
    (["--from", "{tmp}/none.pt", "--data", "{photos}"], "does not exist"),
    (["--preset", "paper", "--from", str(SHIPPED), "--data", "{photos}"], "different model config"),
    (["--preset", "huge", "--data", "{photos}"], "invalid choice"),
    (["--cpu-steps", "0", "--data", "{photos}"], "cpu_steps"),
])
def test_bad_input_is_one_line(tmp_path: Path, textures: Path, capsys: pytest.CaptureFixture[str],
                               args: list[str], says: str) -> None:
    argv = [a.format(tmp=tmp_path, photos=textures) for a in args]
    assert _run(tmp_path, *argv) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if not ln.startswith("warning: ")]
    assert len(err) == 1 and err[0].startswith("gpu_job: ") and says in err[0]
    assert not (tmp_path / "out" / "kadfp.pt").exists()


def test_module_entry_point_bad_input(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "rephoto.stage2.kadfp.gpu_job", "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == ["gpu_job: no training data: pass existing folders with --data DIR..."]


def test_calibration_sizes_the_cosine(tmp_path: Path, textures: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The CUDA path's two phases, on the CPU: calibrate, then resume with steps = what fits the budget."""
    monkeypatch.setattr(gpu_job, "RESTART_S", 0.0)
    job = gpu_job.JobConfig(data=(textures,), out=tmp_path / "out", budget_s=3.0, calibrate_s=0.5)
    cfg = replace(PRESETS["tiny"], steps=100000, warmup=1, ckpt_every=100000)  # steps: calibration's placeholder
    work = tmp_path / "work"
    run = gpu_job.run_training(job, cfg, work, None, cuda=True)
    rows = [json.loads(ln) for ln in (work / "loss_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, run.steps + 1))
    assert run.calibrated_steps_per_s and run.calibrated_steps_per_s > 0
    assert json.loads((work / "train_config.json").read_text())["steps"] == run.planned_steps
    assert rows[0]["step"] < run.steps <= run.planned_steps
    assert run.wall_s < job.budget_s + 2.0
    # the second phase follows the planned cosine (the first's few steps differ from it by rounding only)
    planned = replace(cfg, steps=run.planned_steps)
    assert rows[-1]["lr"] == pytest.approx(lr_at(planned, run.steps - 1))
    assert rows[-1]["lr"] < 0.6 * cfg.lr


def test_budget_rate_skips_the_start() -> None:
    b = gpu_job.Budget(0.0, 100.0)
    b.marks = [(1, 5.0)] + [(s, 5.0 + 0.5 * s) for s in range(2, 21)]  # a slow first step, then 2 steps/s
    assert b.rate() == pytest.approx(2.0)


def test_gpu_settings(tmp_path: Path, textures: Path) -> None:
    """CUDA settings: the preset's model and crops, batch 8, a worker per spare core, benchmark scenes held out."""
    (tmp_path / "real" / "fountain-P11").mkdir(parents=True)
    job = gpu_job.JobConfig(preset="small", data=(textures, tmp_path / "real"))
    cfg = gpu_job.train_config(job, cuda=True, init=SHIPPED)
    small = PRESETS["small"]
    assert (cfg.device, cfg.amp, cfg.batch_size, cfg.lr, cfg.warmup) == ("cuda", True, 8, 2e-4, 100)
    assert cfg.model == small.model and cfg.data.crop_hw == small.data.crop_hw
    assert 1 <= cfg.num_workers <= 14 and cfg.data.hold_out == ("fountain-P11",)
    scratch = gpu_job.train_config(replace(job, batch_size=4, lr=1e-4), cuda=True, init=None)
    assert (scratch.batch_size, scratch.lr, scratch.warmup) == (4, 1e-4, 300)


def test_the_default_job_fine_tunes_the_shipped_model_on_real_data_with_the_camera_model(textures: Path) -> None:
    cfg = gpu_job.train_config(gpu_job.JobConfig(data=(textures,)), cuda=True, init=SHIPPED)
    assert cfg.model == PRESETS["small"].model and cfg.data.sensor is not None
    assert set(cfg.data.hold_out) == {"Herz-Jesus-P8", "entry-P10", "fountain-P11"}
