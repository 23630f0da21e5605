"""Sizes of the KADFP network: frozen dataclasses with defaults, plus named presets.

Parameter counts (``model.parameter_report``; ``PARAM_COUNTS`` below, checked by the tests):

======  ===============  ==============  =============  =============
preset  L-Twins-SVT enc  total (twins)   CNN enc        total (CNN)
======  ===============  ==============  =============  =============
tiny         30,096          227,472         67,704         265,080
small       317,904          961,664        267,408         911,168
paper     1,794,496        5,952,416      1,066,848       5,224,768
======  ===============  ==============  =============  =============

The context encoder is always a CNN (group norm, sized by ``context``); the rest is the update block.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from rephoto.errors import ConfigError, check_fields


class EncoderKind(enum.StrEnum):
    """Which feature encoder the RAFT body uses."""

    TWINS = "twins"  # L-Twins-SVT (the paper's KADFP)
    CNN = "cnn"  # RAFT's residual CNN (the Table II ablation)


@dataclass(frozen=True, kw_only=True)
class TwinsConfig:
    """L-Twins-SVT: two stages (stride 4 then 2, so 1/8 resolution), alternating LSA / GSA blocks.

    ``depths[i]`` blocks in stage i alternate locally-grouped attention (windows of ``window``)
    and global sub-sampled attention (keys/values pooled by ``sr_ratios[i]``). A PEG (depthwise
    conv, the conditional position encoding) follows the first block of each stage.
    """

    dims: tuple[int, ...] = (48, 96)
    depths: tuple[int, ...] = (2, 2)
    heads: tuple[int, ...] = (1, 2)
    sr_ratios: tuple[int, ...] = (4, 2)
    window: int = 7
    mlp_ratio: float = 2.0

    def __post_init__(self) -> None:
        sizes = {name: all(v >= 1 for v in getattr(self, name)) for name in ("dims", "depths", "heads", "sr_ratios")}
        check_fields(self, {**sizes, "window": self.window >= 1, "mlp_ratio": self.mlp_ratio > 0})


@dataclass(frozen=True, kw_only=True)
class CnnConfig:
    """RAFT's BasicEncoder with configurable widths: stem (stride 2) and three residual layers."""

    dims: tuple[int, int, int] = (32, 48, 64)

    def __post_init__(self) -> None:
        check_fields(self, {"dims": len(self.dims) == 3 and all(d >= 1 for d in self.dims)})


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """The whole network. ``iters`` is the default number of GRU refinements."""

    encoder: EncoderKind = EncoderKind.TWINS
    feature_dim: int = 96
    hidden_dim: int = 48
    context_dim: int = 32
    motion_dim: int = 48
    corr_levels: int = 4
    corr_radius: int = 3
    iters: int = 6
    twins: TwinsConfig = field(default_factory=TwinsConfig)
    cnn: CnnConfig = field(default_factory=CnnConfig)  # the CNN feature encoder (ablation)
    context: CnnConfig = field(default_factory=lambda: CnnConfig(dims=(16, 32, 64)))  # context encoder
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.encoder, EncoderKind):
            try:
                object.__setattr__(self, "encoder", EncoderKind(self.encoder))
            except ValueError as e:
                raise ConfigError(f"ModelConfig.encoder: unknown encoder {self.encoder!r}") from e
        t = self.twins
        if not (len(t.dims) == len(t.depths) == len(t.heads) == len(t.sr_ratios) == 2):
            raise ConfigError("ModelConfig.twins: dims/depths/heads/sr_ratios need exactly 2 stages")
        for d, h in zip(t.dims, t.heads, strict=True):
            if d % h:
                raise ConfigError(f"ModelConfig.twins: dim {d} not divisible by heads {h}")
        check_fields(self, {"iters": self.iters >= 1, "corr_levels": self.corr_levels >= 1,
                            "corr_radius": self.corr_radius >= 0})

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["encoder"] = self.encoder.value
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return config_from_dict(cls, d, "ModelConfig")


def _optional_dataclass(hint: Any) -> Any:
    """``X`` for a hint ``X | None`` where X is a dataclass, else ``hint`` itself."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    union = typing.get_origin(hint) in (typing.Union, types.UnionType)
    return args[0] if union and len(args) == 1 and dataclasses.is_dataclass(args[0]) else hint


def config_from_dict(cls: type, d: dict[str, Any], where: str) -> Any:
    """Rebuild a (nested) frozen dataclass from ``asdict`` output; unknown keys are an error, missing
    ones take their defaults (fields added since keep the old behaviour by default)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(d).__name__}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - fields
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in d.items():
        hint = _optional_dataclass(hints.get(name))
        if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, dict):
            kwargs[name] = config_from_dict(hint, value, f"{where}.{name}")
        elif isinstance(hint, type) and issubclass(hint, enum.Enum) and not isinstance(value, hint):
            try:
                kwargs[name] = hint(value)
            except ValueError as e:
                raise ConfigError(f"{where}.{name}: bad value {value!r}") from e
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where}: {e}") from e


MODEL_PRESETS: dict[str, ModelConfig] = {
    # For tests: ~0.23 M parameters, a 64×64 pair runs in milliseconds.
    "tiny": ModelConfig(
        feature_dim=32,
        hidden_dim=24,
        context_dim=16,
        motion_dim=24,
        corr_levels=2,
        corr_radius=2,
        iters=2,
        twins=TwinsConfig(dims=(16, 32), depths=(2, 2), heads=(1, 1), sr_ratios=(2, 1), window=4, mlp_ratio=2.0),
        cnn=CnnConfig(dims=(16, 24, 32)),
        context=CnnConfig(dims=(16, 24, 32)),
    ),
    # The shipped CPU config, run at 224 px long side, both directions, fused with DIS (docs/BENCHMARKS.md).
    "small": ModelConfig(),
    # Closer to the paper's RAFT sizes (needs a GPU to train in reasonable time).
    "paper": ModelConfig(
        feature_dim=256,
        hidden_dim=128,
        context_dim=128,
        motion_dim=128,
        iters=12,
        twins=TwinsConfig(dims=(64, 128), depths=(2, 4), heads=(2, 4), sr_ratios=(8, 4), window=7, mlp_ratio=4.0),
        cnn=CnnConfig(dims=(64, 96, 128)),
        context=CnnConfig(dims=(64, 96, 128)),
    ),
}


# (feature encoder, total) parameters per preset and encoder kind; see the table above.
PARAM_COUNTS: dict[tuple[str, str], tuple[int, int]] = {
    ("tiny", "twins"): (30_096, 227_472),
    ("tiny", "cnn"): (67_704, 265_080),
    ("small", "twins"): (317_904, 961_664),
    ("small", "cnn"): (267_408, 911_168),
    ("paper", "twins"): (1_794_496, 5_952_416),
    ("paper", "cnn"): (1_066_848, 5_224_768),
}
