"""A corrupt, truncated or wrong-type checkpoint, or one trained for another encoder, gets one line."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rephoto.cli import main
from rephoto.stage2.kadfp.checkpoint import CheckpointError, load_model, save_checkpoint
from rephoto.stage2.kadfp.config import MODEL_PRESETS, EncoderKind
from rephoto.stage2.kadfp.model import KADFP
from rephoto.stage2.kadfp.variants import VARIANT_ENCODERS, check_variant_checkpoints

TINY = MODEL_PRESETS["tiny"]
TINY_CNN = dataclasses.replace(TINY, encoder=EncoderKind.CNN)


def _ckpt(path: Path, cfg=TINY) -> Path:
    return save_checkpoint(path, KADFP(cfg), cfg, step=1)


@pytest.fixture
def images(tmp_path: Path, photo: np.ndarray) -> tuple[str, str]:
    for name in ("target.png", "current.png"):
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    return str(tmp_path / "target.png"), str(tmp_path / "current.png")


def _random_bytes(p: Path) -> None:
    p.write_bytes(os.urandom(4096))


def _truncated(p: Path) -> None:
    blob = _ckpt(p.with_name("whole.pt")).read_bytes()
    p.write_bytes(blob[: len(blob) // 2])


def _json(p: Path) -> None:
    p.write_text('{"format": "rephoto-kadfp-1", "model": {}}\n')


def _wrong_dict(p: Path) -> None:
    torch.save({"state_dict": KADFP(TINY).state_dict(), "epoch": 3}, p)


def _config_says_cnn_weights_twins(p: Path) -> None:
    blob = torch.load(_ckpt(p.with_name("twins.pt")), weights_only=True)
    blob["model_config"] = TINY_CNN.to_dict()
    torch.save(blob, p)


@pytest.mark.parametrize("make", [_random_bytes, _truncated, _json, _wrong_dict, _config_says_cnn_weights_twins])
def test_align_with_a_bad_checkpoint_is_one_line(tmp_path: Path, images, make, capsys) -> None:
    bad = tmp_path / "bad.pt"
    make(bad)
    code = main(["align", *images, "--checkpoint", str(bad), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("rephoto: error:") and str(bad) in err
    assert "Traceback" not in err


def test_load_model_refuses_another_encoder(tmp_path: Path) -> None:
    cnn = _ckpt(tmp_path / "cnn.pt", TINY_CNN)
    assert load_model(cnn, expect_encoder=EncoderKind.CNN)[0].cfg.encoder is EncoderKind.CNN
    with pytest.raises(CheckpointError, match=r"cnn\.pt has a cnn feature encoder, expected twins") as e:
        load_model(cnn, expect_encoder=EncoderKind.TWINS)
    assert "\n" not in str(e.value)


def test_variant_checkpoints_are_checked_by_encoder(tmp_path: Path) -> None:
    twins, cnn = _ckpt(tmp_path / "twins.pt"), _ckpt(tmp_path / "cnn.pt", TINY_CNN)
    assert VARIANT_ENCODERS == {"kadfp": "twins", "kadfp_cnn": "cnn", "kadfp_nokp": "twins"}
    check_variant_checkpoints({"kadfp": twins, "kadfp_cnn": cnn, "kadfp_nokp": twins})
    with pytest.raises(CheckpointError, match=r"--checkpoint kadfp_nokp=.*cnn\.pt.*expected twins"):
        check_variant_checkpoints({"kadfp_nokp": cnn})


def test_bench_rephoto_refuses_a_wrong_encoder_before_flying(tmp_path: Path, capsys) -> None:
    twins = _ckpt(tmp_path / "twins.pt")
    code = main(["bench", "rephoto", "--quick", "--modes", "cnn_encoder", "--checkpoint", f"kadfp_cnn={twins}",
                 "--out", str(tmp_path / "out"), "--work", str(tmp_path / "work")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert f"kadfp_cnn={twins}" in err and "twins feature encoder, expected cnn" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "work").exists()
