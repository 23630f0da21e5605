from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from rephoto.errors import ConfigError
from rephoto.stage2.kadfp.checkpoint import load_model, read_checkpoint
from rephoto.stage2.kadfp.train import PRESETS, TrainConfig, lr_at, train


def test_tiny_training_and_exact_resume(tmp_path: Path, photo_dir: Path) -> None:
    """The tiny preset trains 2 steps; 1 step + resume to 2 gives bit-identical weights."""
    b = train("tiny", tmp_path / "b", data_dirs=[photo_dir], progress=False)
    blob_b = read_checkpoint(b)
    assert blob_b["step"] == 2 and blob_b["optimizer"] is not None
    assert TrainConfig.from_dict(blob_b["train_config"]) == PRESETS["tiny"]
    rows = [json.loads(ln) for ln in (tmp_path / "b" / "loss_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert all(r["total"] > 0 and r["bit"] > 0 for r in rows)
    model, _ = load_model(b)
    assert model.cfg == PRESETS["tiny"].model

    a = train("tiny", tmp_path / "a", data_dirs=[photo_dir], max_steps=1, progress=False)
    first = read_checkpoint(a)
    assert first["step"] == 1
    assert any(not torch.equal(first["model"][k], blob_b["model"][k]) for k in first["model"])
    a = train("tiny", tmp_path / "a", data_dirs=[photo_dir], progress=False)
    blob_a = read_checkpoint(a)
    assert blob_a["step"] == 2
    for k in blob_b["model"]:
        assert torch.equal(blob_a["model"][k], blob_b["model"][k]), k
    log_a = [json.loads(x)["step"] for x in (tmp_path / "a" / "loss_log.jsonl").read_text().splitlines()]
    assert log_a == [1, 2]
    # exported for inference: the same weights, no optimizer, the record kept
    from rephoto.stage2.kadfp.checkpoint import export_weights

    out = export_weights(*load_model(b), tmp_path / "ship" / "kadfp.pt", command="rephoto train kadfp --preset tiny")
    shipped = read_checkpoint(out)
    assert shipped["optimizer"] is None and shipped["step"] == 2
    assert shipped["extra"]["command"].startswith("rephoto train kadfp")
    assert out.stat().st_size < b.stat().st_size
    for k in blob_b["model"]:
        assert torch.equal(shipped["model"][k], blob_b["model"][k]), k
    # the CLI export also writes TRAINING.md from the loss log beside the checkpoint
    from rephoto.cli import main

    cmd = "rephoto train kadfp --preset tiny --out b"
    assert main(["train", "export", str(b), "--out", str(tmp_path / "cli" / "kadfp.pt"), "--command", cmd,
                 "--data", str(photo_dir), "--preset", "tiny", "--wall", "3 s"]) == 0
    md = (tmp_path / "cli" / "TRAINING.md").read_text()
    assert f"`{cmd}`" in md and "**Steps:** 2" in md and "3 s" in md and str(photo_dir) in md
    rec = read_checkpoint(tmp_path / "cli" / "kadfp.pt")["extra"]["training"]
    assert rec["loss"]["steps"] == 2 and rec["loss"]["last"]["bit"] > 0 and rec["parameters"] > 1000
    # a different config in the same folder is refused, not silently mixed
    other = dataclasses.replace(PRESETS["tiny"], lr=1e-3)
    with pytest.raises(ConfigError, match="different config"):
        train(other, tmp_path / "a", data_dirs=[photo_dir], progress=False)


def test_training_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown training preset"):
        train("huge", tmp_path)
    with pytest.raises(ConfigError, match="no training images"):
        train("tiny", tmp_path / "x", data_dirs=[], progress=False)


def test_lr_schedule() -> None:
    cfg = PRESETS["small"]
    assert lr_at(cfg, 0) < lr_at(cfg, cfg.warmup) == pytest.approx(cfg.lr, rel=0.01)
    assert lr_at(cfg, cfg.steps) == pytest.approx(cfg.lr * cfg.min_lr_fraction)
    assert TrainConfig.from_dict(PRESETS["paper"].to_dict()) == PRESETS["paper"]


def test_train_step_uses_posed_pairs() -> None:
    """A batch mixing a photo-warp sample and a posed pair gives a positive, differentiable SED."""
    import numpy as np
    from torch.utils.data import default_collate

    from rephoto import geometry
    from rephoto.stage2.kadfp.data import PosedPair, PosedPairDataset
    from rephoto.stage2.kadfp.model import KADFP
    from rephoto.stage2.kadfp.train import train_step

    cfg = PRESETS["tiny"]
    K = geometry.Intrinsics.from_hfov(96, 80, 1.0)
    img = np.random.default_rng(0).integers(0, 255, (80, 96, 3), dtype=np.uint8)
    pair = PosedPair(img, img, K, K, geometry.Pose.identity(), geometry.Pose(np.eye(3), [-0.5, 0.0, 0.0]))
    ds = PosedPairDataset([pair], cfg.data, seed=0)
    batch = default_collate([ds[0], ds[1]])
    batch["pose"]["valid"][1] = 0.0  # only the first pair counts for SED
    torch.manual_seed(0)
    model = KADFP(cfg.model).train()
    loss, parts = train_step(model, batch, cfg, torch.device("cpu"))
    assert parts["sed"] > 0 and parts["bit"] > 0
    loss.backward()
    assert model.update.flow_head.conv2.weight.grad.abs().sum() > 0


@pytest.mark.slow
def test_tiny_model_fits_one_batch(photo_dir: Path) -> None:
    """The losses carry a learning signal: 15 Adam steps on one batch cut the loss by > 25 %."""
    from torch.utils.data import default_collate

    from rephoto.stage2.kadfp.model import KADFP
    from rephoto.stage2.kadfp.train import build_datasets, train_step

    cfg = PRESETS["tiny"]
    batch = default_collate([build_datasets([photo_dir], cfg)[0]])
    torch.manual_seed(0)
    model = KADFP(cfg.model).train()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(15):
        loss, parts = train_step(model, batch, cfg, torch.device("cpu"))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(parts["total"])
    assert losses[-1] < 0.75 * losses[0]


def test_a_new_run_can_start_from_another_checkpoint(tmp_path: Path, photo_dir: Path) -> None:
    from rephoto.stage2.kadfp.checkpoint import CheckpointError

    a = train("tiny", tmp_path / "a", data_dirs=[photo_dir], progress=False)
    b = train("tiny", tmp_path / "b", data_dirs=[photo_dir], progress=False, init=a)
    c = train("tiny", tmp_path / "c", data_dirs=[photo_dir], progress=False)  # the same run from scratch
    wa, wb, wc = (read_checkpoint(p) for p in (a, b, c))
    assert wb["step"] == 2 and wb["extra"]["init"] == str(a)
    assert any(not torch.equal(wb["model"][k], wc["model"][k]) for k in wb["model"])  # it did start elsewhere
    assert any(not torch.equal(wb["model"][k], wa["model"][k]) for k in wb["model"])  # and trained on
    bigger = dataclasses.replace(PRESETS["tiny"], model=PRESETS["cpu"].model)
    with pytest.raises(CheckpointError, match="different model config"):
        train(bigger, tmp_path / "d", data_dirs=[photo_dir], progress=False, init=a)


def test_cli_trains_the_table_ii_ablations(tmp_path: Path, photo_dir: Path) -> None:
    from rephoto.cli import main

    for flags, name in ((["--encoder", "cnn"], "cnn"), (["--no-kp-loss"], "nokp")):
        assert main(["train", "kadfp", "--preset", "tiny", "--out", str(tmp_path / name), "--data", str(photo_dir),
                     *flags]) == 0
    cnn, nokp = (TrainConfig.from_dict(read_checkpoint(tmp_path / n / "checkpoint.pt")["train_config"])
                 for n in ("cnn", "nokp"))
    assert cnn.model.encoder == "cnn" and cnn.loss.alpha_kp == PRESETS["tiny"].loss.alpha_kp
    assert nokp.loss.alpha_kp == 0.0 and nokp.model.encoder == PRESETS["tiny"].model.encoder
    assert all(json.loads(ln)["kp"] >= 0 for ln in (tmp_path / "nokp" / "loss_log.jsonl").read_text().splitlines())


def _strecha_scene(root: Path, name: str, n: int = 3) -> Path:
    """A tiny Strecha-style scene: n 64×64 jpgs in images/ and their cameras in gt_cameras/."""
    import cv2
    import numpy as np

    from rephoto import geometry

    scene = root / name
    (scene / "images").mkdir(parents=True)
    (scene / "gt_cameras").mkdir()
    rng = np.random.default_rng(len(name))
    K = geometry.Intrinsics.from_hfov(64, 64, 1.0)
    for i in range(n):
        img = cv2.resize(rng.integers(0, 255, (9, 9, 3), dtype=np.uint8), (64, 64), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(scene / "images" / f"{i:04d}.jpg"), img)
        T = geometry.Pose(geometry.rot_y(0.02 * i), np.array([0.2 * i, 0.0, 0.0]))
        txt = f"# width height\n64 64\n# K\n{' '.join(map(str, K.K.ravel()))}\n"
        txt += f"# R, t\n{' '.join(map(str, T.R.ravel()))}\n{' '.join(map(str, T.t))}\n"
        (scene / "gt_cameras" / f"{i:04d}.jpg.txt").write_text(txt)
    return scene


def _held_out_cfg(hold_out: tuple[str, ...]) -> TrainConfig:
    from rephoto.stage2.kadfp.sensor import SensorConfig

    tiny = PRESETS["tiny"]
    return dataclasses.replace(tiny, steps=1, data=dataclasses.replace(tiny.data, sensor=SensorConfig(),
                                                                       hold_out=hold_out))


def test_hold_out_removes_a_scene_by_name(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from rephoto.stage2.kadfp.data import PhotoWarpDataset, PosedPairDataset
    from rephoto.stage2.kadfp.train import build_datasets

    root = tmp_path / "strecha"
    a, b = _strecha_scene(root, "Abbey-P3"), _strecha_scene(root, "Abbey-P5")
    every = build_datasets([root], _held_out_cfg(()))
    assert every.train_scenes == ["Abbey-P3", "Abbey-P5"] and len(every) == 6 + 6  # 6 photos, 2 × 3 pairs
    with caplog.at_level("INFO"):
        data = build_datasets([root], _held_out_cfg(("Abbey-P5", "Nowhere-P1")))
    assert data.train_scenes == ["Abbey-P3"]
    photos, pairs = (next(d for d in data.datasets if isinstance(d, t)) for t in (PhotoWarpDataset, PosedPairDataset))
    assert len(photos) == 3 and all(p.is_relative_to(a) for p in photos.paths)
    assert len(pairs) == 3 and all(Path(p.img_a).is_relative_to(a) for p in pairs.pairs)
    assert "'Nowhere-P1' matches no scene" in caplog.text and "held out Abbey-P5" in caplog.text
    # photos of a held-out scene stay out when its images/ folder is given directly
    only = build_datasets([b / "images", a], _held_out_cfg(("Abbey-P5",)))
    assert only.train_scenes == ["Abbey-P3"] and len(only) == 3 + 3
    assert build_datasets([b / "images"], _held_out_cfg(())).train_scenes == ["Abbey-P5"]


def test_train_records_its_scenes_with_sensor_augmentation(tmp_path: Path, photo_dir: Path) -> None:
    from rephoto.stage2.kadfp.scenes import site_of, trained_sites

    root = tmp_path / "strecha"
    _strecha_scene(root, "Abbey-P3")
    _strecha_scene(root, "Abbey-P5")
    _strecha_scene(root, "Mill-P2")
    cfg = _held_out_cfg(("Abbey-P5",))
    ckpt = train(cfg, tmp_path / "a", data_dirs=[root], progress=False)
    blob = read_checkpoint(ckpt)
    assert blob["step"] == 1 and blob["extra"]["train_scenes"] == ["Abbey-P3", "Mill-P2"]
    assert TrainConfig.from_dict(blob["train_config"]) == cfg  # the SensorConfig and hold_out come back
    assert trained_sites(blob) == {"Abbey", "Mill"}  # so a benchmark skips Abbey-P5 too
    assert site_of("Herz-Jesus-P25") == site_of("Herz-Jesus-P8") == "Herz-Jesus" and site_of("fountain") == "fountain"
    assert trained_sites({"extra": {}}) == set()
    # a run started from it keeps the scenes its weights have seen; exports keep them too
    b = train(PRESETS["tiny"], tmp_path / "b", data_dirs=[photo_dir], progress=False, init=ckpt, max_steps=1)
    assert read_checkpoint(b)["extra"]["train_scenes"] == ["Abbey-P3", "Mill-P2"]
    # --hold-out overrides the preset's; with every scene held out the list is empty
    from rephoto.cli import main

    held = "Abbey-P3,Abbey-P5,Mill-P2"
    assert main(["train", "kadfp", "--preset", "tiny", "--out", str(tmp_path / "c"), "--data", str(root),
                 str(photo_dir), "--hold-out", held, "--max-steps", "1"]) == 0
    c = read_checkpoint(tmp_path / "c" / "checkpoint.pt")
    assert c["extra"]["train_scenes"] == [] and TrainConfig.from_dict(c["train_config"]).data.hold_out == tuple(
        held.split(","))


def test_old_train_config_without_the_new_keys_still_resumes(tmp_path: Path, photo_dir: Path) -> None:
    from rephoto.stage2.kadfp.sensor import SensorConfig
    from rephoto.stage2.kadfp.train import _comparable

    for name in ("tiny", "cpu", "cpu-more"):
        old = PRESETS[name].to_dict()
        del old["data"]["sensor"], old["data"]["hold_out"]
        assert TrainConfig.from_dict(old) == PRESETS[name]
        assert _comparable(old) == _comparable(PRESETS[name].to_dict())
    assert _comparable(PRESETS["cpu"].to_dict()) != _comparable(PRESETS["cpu-real"].to_dict())
    cfg = dataclasses.replace(PRESETS["tiny"], steps=1)
    ckpt = train(cfg, tmp_path / "a", data_dirs=[photo_dir], progress=False)
    blob = torch.load(ckpt, weights_only=True)
    del blob["train_config"]["data"]["sensor"], blob["train_config"]["data"]["hold_out"]
    torch.save(blob, ckpt)  # as a checkpoint written before the keys existed
    train(dataclasses.replace(cfg, steps=2), tmp_path / "a", data_dirs=[photo_dir], progress=False)
    assert read_checkpoint(ckpt)["step"] == 2
    with_sensor = dataclasses.replace(cfg, steps=3, data=dataclasses.replace(cfg.data, sensor=SensorConfig()))
    with pytest.raises(ConfigError, match="different config"):
        train(with_sensor, tmp_path / "a", data_dirs=[photo_dir], progress=False)


def test_cpu_real_trains_only_herz_jesus_p25_of_strecha(real_dir: Path) -> None:
    from rephoto.stage2.kadfp.train import build_datasets

    assert build_datasets([real_dir / "strecha"], PRESETS["cpu-real"]).train_scenes == ["Herz-Jesus-P25"]
