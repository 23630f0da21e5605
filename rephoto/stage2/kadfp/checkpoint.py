"""KADFP checkpoints: model + optimizer + step + configs, written atomically, loaded with checks.

A checkpoint is a ``torch.save`` dict (loaded with ``weights_only=True``: plain data only):
``format``, ``model_config`` (dict), ``train_config`` (dict or None), ``step``, ``model``
(state dict), ``optimizer`` (state dict or None), ``extra`` (dict).
"""

from __future__ import annotations

import logging
import os
import pickle
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rephoto.errors import CheckpointError, ConfigError
from rephoto.stage2.kadfp.config import EncoderKind, ModelConfig

if TYPE_CHECKING:  # torch is imported where a checkpoint is read or written: finding the shipped one needs none
    import torch
    from torch import nn

    from rephoto.stage2.kadfp.model import KADFP

log = logging.getLogger(__name__)

FORMAT = "rephoto-kadfp-1"
TRAIN_HINT = "rephoto train kadfp --preset small --out DIR"
# The shipped weights (trained here by `rephoto train kadfp`; how, in weights/TRAINING.md beside them).
SHIPPED = Path(__file__).resolve().parent / "weights" / "kadfp.pt"


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    model_config: ModelConfig,
    *,
    step: int,
    optimizer: torch.optim.Optimizer | None = None,
    train_config: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write atomically (temp file + rename), so a crash never leaves a half-written checkpoint."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "model_config": model_config.to_dict(),
        "train_config": train_config,
        "step": int(step),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "extra": extra or {},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: str | Path | None) -> dict[str, Any]:
    """Load the raw checkpoint dict. Raises CheckpointError naming the path and how to train one."""
    if path is None:
        raise CheckpointError(f"KADFP needs a trained checkpoint (--checkpoint PATH); train one with `{TRAIN_HINT}`")
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"KADFP checkpoint {p} does not exist; train one with `{TRAIN_HINT}`")
    import torch

    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, OSError, ValueError, zipfile.BadZipFile, IndexError,
            KeyError, AttributeError, TypeError) as e:
        raise CheckpointError(
            f"KADFP checkpoint {p} is corrupt or not a checkpoint ({type(e).__name__}); retrain with `{TRAIN_HINT}`"
        ) from e
    if not isinstance(blob, dict) or blob.get("format") != FORMAT or "model" not in blob:
        raise CheckpointError(f"{p} is not a KADFP checkpoint (format {FORMAT}); train one with `{TRAIN_HINT}`")
    return blob


def load_model(
    path: str | Path | None, model_config: ModelConfig | None = None, device: str | torch.device = "cpu",
    *, expect_encoder: EncoderKind | None = None,
) -> tuple[KADFP, dict[str, Any]]:
    """Build the network from a checkpoint (in eval mode) and return (model, raw checkpoint dict).

    If ``model_config`` is given it must match the stored one, and ``expect_encoder`` the stored
    feature encoder, else CheckpointError.
    """
    from rephoto.stage2.kadfp.model import KADFP

    blob = read_checkpoint(path)
    try:
        stored = ModelConfig.from_dict(blob.get("model_config"))
    except (ConfigError, TypeError, AttributeError) as e:  # not a dict, or bad values
        raise CheckpointError(f"KADFP checkpoint {path}: stored model config is invalid: {e}") from e
    if expect_encoder is not None and stored.encoder != EncoderKind(expect_encoder):
        raise CheckpointError(f"KADFP checkpoint {path} has a {stored.encoder.value} feature encoder, "
                              f"expected {EncoderKind(expect_encoder).value}")
    if model_config is not None and model_config != stored:
        raise CheckpointError(f"KADFP checkpoint {path} was trained with a different model config than requested")
    try:
        model = KADFP(stored)
    except (ConfigError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"KADFP checkpoint {path}: stored model config is invalid: {type(e).__name__}") from e
    try:
        model.load_state_dict(blob["model"], strict=True)
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
        detail = (lines[1] if len(lines) > 1 else lines[0])[:200]
        raise CheckpointError(f"KADFP checkpoint {path}: weights do not fit its model config: {detail}") from e
    model.to(device).eval()
    log.info("loaded KADFP checkpoint %s (step %d)", path, blob.get("step", -1))
    return model, blob


def default_checkpoint() -> Path | None:
    """The shipped checkpoint, or None when this checkout has none."""
    return SHIPPED if SHIPPED.is_file() else None


def export_weights(model: KADFP, blob: dict[str, Any], dst: str | Path, **record: Any) -> Path:
    """Write a loaded checkpoint (``load_model``'s pair) for inference only: no optimizer state,
    ``record`` kept under ``extra``. The result loads like any checkpoint; returns ``dst``.
    """
    extra = {k: v for k, v in (blob.get("extra") or {}).items() if k != "torch_rng"}
    return save_checkpoint(dst, model, model.cfg, step=int(blob.get("step", 0)),
                           train_config=blob.get("train_config"), extra={**extra, **record})
