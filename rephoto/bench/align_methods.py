"""``rephoto bench align``'s methods: the flow methods by name (the KADFP checkpoints and their
ablations, the refinement and fusion variants) and the two references, the identity flow and the
ground-truth flow."""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import Executor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.errors import ConfigError, RephotoError
from rephoto.stage2.kadfp.checkpoint import TRAIN_HINT, default_checkpoint, read_checkpoint
from rephoto.stage2.kadfp.scenes import trained_sites
from rephoto.stage2.kadfp.variants import variant_encoder
from rephoto.stage2.keyflow import KeyFlowConfig
from rephoto.stage2.methods import FlowMethod, KADFPInferenceConfig, KADFPMethod, SideQueued, make_method
from rephoto.stage2.refine import KeypointRefineConfig

KADFP_VARIANTS = {
    "kadfp": "Twins encoder, all losses (shipped)",
    "kadfp_cnn": "CNN feature encoder",
    "kadfp_nokp": "no keypoint loss",
}
REFINE_VARIANTS = {
    "kadfp_raw": "shipped KADFP, paper's key-flow rule (no LK refinement)",
    "dis_lk": "DIS + LK key-flow refinement",
    "sift_lk": "SIFT + LK key-flow refinement",
}
# The fusion's choices (issues 18, 27), each the shipped configuration with one part taken out; ``kadfp_prev``
# takes out issue 18's four (the configuration before issue 18); ``kadfp_bwvr`` puts one back.
FUSION_VARIANTS = {
    "kadfp_novr": "shipped KADFP without the variational refinement of the fused flow",
    "kadfp_gateonly": "shipped KADFP, DIS never a candidate beyond the 16-px gate (no margin)",
    "kadfp_nodisbw": "shipped KADFP, DIS not a candidate in the backward flow",
    "kadfp_nofallback": "shipped KADFP, key flow on LK-refined ends only (no raw-flow fallback)",
    "kadfp_nonoise": "shipped KADFP, sensor noise not discounted in the census (issue 27)",
    "kadfp_bwvr": "shipped KADFP, the backward flow refined variationally too (as before issue 27's speed-up)",
    "kadfp_prev": "the fusion and key flow before issue 18 (none of the five)",
}
REFERENCE_METHODS = ("zero", "gt")  # the identity flow and the ground-truth flow (where there is one)
KADFP_METHODS = (*KADFP_VARIANTS, "kadfp_raw")  # scored against the KADFP targets


class WithKeyFlow:
    """A flow method scored with another key-flow rule (the refinement ablations)."""

    def __init__(self, method: FlowMethod, name: str, keyflow: KeyFlowConfig) -> None:
        self.method, self.name, self.keyflow = method, name, keyflow

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.method.flow_pair(target, current)


class QueuedWithKeyFlow(WithKeyFlow):
    """``WithKeyFlow`` of a ``SideQueued`` method: its side work keeps its place in ``align_images``."""

    method: SideQueued

    def queue(self, target: np.ndarray, current: np.ndarray, side: Executor) -> Any:
        return self.method.queue(target, current, side)

    def finish(self, queued: Any, side: Executor) -> tuple[np.ndarray, np.ndarray]:
        return self.method.finish(queued, side)


def with_keyflow(method: FlowMethod, name: str, keyflow: KeyFlowConfig) -> WithKeyFlow:
    """``method`` under another name and key-flow rule, queued as it would be itself."""
    return (QueuedWithKeyFlow if isinstance(method, SideQueued) else WithKeyFlow)(method, name, keyflow)


class ZeroFlow:
    """The identity flow: what alignment scores when nothing is estimated (a reference row)."""

    name = "zero"
    keyflow = KeyFlowConfig()

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.zeros((*target.shape[:2], 2), np.float32),
            np.zeros((*current.shape[:2], 2), np.float32),
        )


class GroundTruthFlow:
    """The evaluation-only ground-truth flow of the pair being scored (``set_truth``): the key-flow
    rule's floor. No backward truth, so no forward-backward check; occluded / changed pixels get a
    flow far outside the image, so no key flow starts there. Its key flow still ends at the nearest
    current keypoint, so its key-flow error is the keypoints' own: a keypoint found again under
    another light, a pixel or so from where the truth puts it."""

    name = "gt"
    keyflow = KeyFlowConfig(fb_threshold=0.0)

    def __init__(self) -> None:
        self._truth: tuple[np.ndarray, np.ndarray] | None = None

    def set_truth(self, gt: np.ndarray, valid: np.ndarray) -> None:
        self._truth = (gt, valid)

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._truth is None or self._truth[0].shape[:2] != target.shape[:2]:
            raise ValueError("GroundTruthFlow: set_truth(gt, valid) for this pair first")
        gt, valid = self._truth
        far = np.float32(10 * max(target.shape[:2]))
        return (
            np.where(valid[..., None], gt, far).astype(np.float32),
            np.zeros((*current.shape[:2], 2), np.float32),
        )


def with_radius(method: FlowMethod, radius: float | None) -> FlowMethod:
    """``method`` scored with key-flow radius ``radius`` (None: unchanged)."""
    if radius is not None:
        method.keyflow = replace(method.keyflow, radius=radius)
    return method


def fusion_variant(name: str, cfg: KADFPInferenceConfig) -> KADFPInferenceConfig:
    """``cfg`` with the part of the fusion that ``name`` (``FUSION_VARIANTS``) takes out taken out (or, for
    ``kadfp_bwvr``, put in)."""
    fuse, refine = cfg.fuse, cfg.refine
    if fuse is None or refine is None:
        raise ConfigError(f"{name}: a fusion variant needs a configuration with fusion and LK refinement")
    if name == "kadfp_bwvr":
        return replace(cfg, fuse=replace(fuse, backward_variational=True))
    off = {"kadfp_novr": {"variational"}, "kadfp_gateonly": {"margin"}, "kadfp_nodisbw": {"disbw"},
           "kadfp_nofallback": {"fallback"}, "kadfp_nonoise": {"noise"},
           "kadfp_prev": {"variational", "margin", "disbw", "fallback", "noise"}}[name]
    fuse = replace(fuse, variational=None if "variational" in off else fuse.variational,
                   dis_margin=0.0 if "margin" in off else fuse.dis_margin,
                   dis_backward=fuse.dis_backward and "disbw" not in off,
                   noise=None if "noise" in off else fuse.noise)
    refine = replace(refine, fallback_radius=None if "fallback" in off else refine.fallback_radius)
    return replace(cfg, fuse=fuse, refine=refine)


def build_method(
    name: str, checkpoints: dict[str, Path], kadfp_cfg: KADFPInferenceConfig | None = None
) -> FlowMethod | str:
    """The method ``name`` (a reference, a variant or a ``stage2.methods`` name), or a one-line reason it is
    skipped."""
    if name == "zero":
        return ZeroFlow()
    if name == "gt":
        return GroundTruthFlow()
    if name == "kadfp_raw":
        raw = replace(kadfp_cfg or KADFPInferenceConfig(), refine=None, fuse=None)
        m = build_method("kadfp", checkpoints, raw)
        return m if isinstance(m, str) else with_keyflow(m, name, m.keyflow)
    if name in FUSION_VARIANTS:
        m = build_method("kadfp", checkpoints, fusion_variant(name, kadfp_cfg or KADFPInferenceConfig()))
        return m if isinstance(m, str) else with_keyflow(m, name, m.keyflow)
    if name in ("dis_lk", "sift_lk"):
        return with_keyflow(make_method(name.removesuffix("_lk")), name, KeyFlowConfig(refine=KeypointRefineConfig()))
    if name in KADFP_VARIANTS:
        ckpt = checkpoints.get(name) or (default_checkpoint() if name == "kadfp" else None)
        if ckpt is None or not Path(ckpt).is_file():
            return f"skipped: no checkpoint (train with `{TRAIN_HINT}`)"
        try:
            return KADFPMethod.from_checkpoint(ckpt, kadfp_cfg or KADFPInferenceConfig(),
                                               expect_encoder=variant_encoder(name))
        except RephotoError as e:
            return f"skipped: {e}"
    return make_method(name)  # ConfigError on an unknown name


def trained_sites_of(checkpoints: dict[str, Path], methods: Iterable[str]) -> set[str]:
    """The Strecha sites any KADFP checkpoint among ``methods`` (names) trained on: their scenes are not scored."""
    sites: set[str] = set()
    for name in methods:
        base = "kadfp" if name == "kadfp_raw" else name
        if base in KADFP_VARIANTS:
            ckpt = checkpoints.get(base) or (default_checkpoint() if base == "kadfp" else None)
            sites |= trained_sites(read_checkpoint(ckpt)) if ckpt is not None else set()
    return sites


__all__ = ["FUSION_VARIANTS", "KADFP_METHODS", "KADFP_VARIANTS", "REFERENCE_METHODS", "REFINE_VARIANTS",
           "GroundTruthFlow", "QueuedWithKeyFlow", "WithKeyFlow", "ZeroFlow", "build_method", "fusion_variant",
           "trained_sites_of", "with_keyflow", "with_radius"]
