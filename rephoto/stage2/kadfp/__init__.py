"""KADFP: RAFT with an L-Twins-SVT feature encoder; model, losses, data, training, checkpoints.

``KADFP`` (the torch model) is imported on first use, so that the ONNX runtime path imports no torch.
"""

from typing import Any

from rephoto.stage2.kadfp.config import MODEL_PRESETS, EncoderKind, ModelConfig

__all__ = ["KADFP", "MODEL_PRESETS", "EncoderKind", "ModelConfig"]


def __getattr__(name: str) -> Any:
    if name == "KADFP":
        from rephoto.stage2.kadfp.model import KADFP

        return KADFP
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
