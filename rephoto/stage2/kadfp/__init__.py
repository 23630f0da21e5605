"""KADFP: RAFT with an L-Twins-SVT feature encoder; model, losses, data, training, checkpoints."""

from rephoto.stage2.kadfp.config import MODEL_PRESETS, EncoderKind, ModelConfig
from rephoto.stage2.kadfp.model import KADFP

__all__ = ["KADFP", "MODEL_PRESETS", "EncoderKind", "ModelConfig"]
