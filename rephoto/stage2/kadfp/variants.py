"""The KADFP variants the benches compare, and the feature encoder each one's checkpoint must have.

``kadfp`` is the shipped configuration (Twins encoder), ``kadfp_cnn`` the CNN-encoder ablation and
``kadfp_nokp`` the one trained without the keypoint loss (Twins). A checkpoint given for a variant
is checked before a bench starts: a wrong file or encoder is one CheckpointError naming it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from rephoto.errors import ConfigError
from rephoto.stage2.kadfp.checkpoint import CheckpointError, load_model
from rephoto.stage2.kadfp.config import EncoderKind

VARIANT_ENCODERS: dict[str, EncoderKind] = {
    "kadfp": EncoderKind.TWINS,
    "kadfp_cnn": EncoderKind.CNN,
    "kadfp_nokp": EncoderKind.TWINS,
}


def variant_encoder(name: str) -> EncoderKind:
    """The encoder a variant's checkpoint must have; ConfigError for an unknown variant."""
    try:
        return VARIANT_ENCODERS[name]
    except KeyError:
        raise ConfigError(f"unknown KADFP variant {name!r}; choose one of {', '.join(VARIANT_ENCODERS)}") from None


def check_variant_checkpoints(checkpoints: Mapping[str, str | Path]) -> None:
    """Load each ``variant -> path`` once with its variant's encoder; CheckpointError on the first
    that does not load or fit, prefixed ``--checkpoint NAME=PATH:``."""
    for name, path in checkpoints.items():
        try:
            load_model(path, expect_encoder=variant_encoder(name))
        except CheckpointError as e:
            raise CheckpointError(f"--checkpoint {name}={path}: {e}") from e
