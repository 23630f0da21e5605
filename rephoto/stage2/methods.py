"""Dense-flow methods behind one interface: ``kadfp`` (learned), ``dis`` and ``sift`` (baselines).

A ``FlowMethod`` maps (target, current) uint8 RGB images (sizes may differ) to
``(flow_fw, flow_bw)``: flow_fw H×W×2 on the target grid into the current image's own pixels,
flow_bw H'×W'×2 on the current grid back into the target's pixels. KADFP's shipped configuration
runs the network at 224 px and fuses its flow per pixel with DIS at 640 px (``stage2.fusion``);
``KADFPInferenceConfig(fuse=None)`` gives the network's flow alone.
"""

from __future__ import annotations

import logging
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import cv2
import numpy as np

from rephoto.errors import AlignmentFailed, ConfigError, check_fields
from rephoto.stage2.flowops import resize_flow
from rephoto.stage2.fusion import DIS_PRESETS, DenseFusionConfig, dis_flow, fuse_with_dis
from rephoto.stage2.imageio import check_rgb
from rephoto.stage2.kadfp import runtime
from rephoto.stage2.kadfp.checkpoint import default_checkpoint, load_model
from rephoto.stage2.kadfp.config import EncoderKind
from rephoto.stage2.keyflow import KeyFlowConfig
from rephoto.stage2.keypoints import SiftConfig, detect_and_describe
from rephoto.stage2.normalize import NormalizeConfig, normalize_gray
from rephoto.stage2.refine import KeypointRefineConfig

if TYPE_CHECKING:  # torch is imported only where the torch runtime runs (``kadfp.runtime``)
    from rephoto.stage2.kadfp.model import KADFP

log = logging.getLogger(__name__)

METHODS = ("kadfp", "dis", "sift")


class FlowMethod(Protocol):
    name: str
    keyflow: KeyFlowConfig  # the key-flow rule ``align_images`` uses with this method by default

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flow_fw on target grid H×W×2, flow_bw on current grid H'×W'×2), float32."""
        ...


@runtime_checkable
class SideQueued(Protocol):
    """A flow method that puts part of its work on a caller's second thread first (``queue``: ``align_images``
    queues the SIFT keypoints after it, since they are needed only at the end) and ends the flow on the
    calling thread (``finish``, giving what ``flow_pair`` gives)."""

    def queue(self, target: np.ndarray, current: np.ndarray, side: Executor) -> Any: ...

    def finish(self, queued: Any, side: Executor) -> tuple[np.ndarray, np.ndarray]: ...


def _resize_to(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if img.shape[:2] == hw:
        return img
    interp = cv2.INTER_AREA if img.shape[0] > hw[0] else cv2.INTER_LINEAR
    return cv2.resize(img, (hw[1], hw[0]), interpolation=interp)


def _lift(
    fw: np.ndarray, bw: np.ndarray, hw: tuple[int, int], target: np.ndarray, current: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Both flows computed between the two images resized to ``hw``, on the full-size grids."""
    return (
        resize_flow(fw, target.shape[:2], hw, current.shape[:2]),
        resize_flow(bw, current.shape[:2], hw, target.shape[:2]),
    )


def _work_size(hw: tuple[int, int], long_side: int | None) -> tuple[int, int]:
    h, w = hw
    if long_side is None or max(h, w) <= long_side:
        return h, w
    s = long_side / max(h, w)
    return max(8, round(h * s)), max(8, round(w * s))


# ---- DIS --------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class DISConfig:
    preset: str = "medium"  # ultrafast | fast | medium
    long_side: int | None = 640  # work resolution (long side, px); None = full size
    normalize: NormalizeConfig = field(default_factory=NormalizeConfig)

    def __post_init__(self) -> None:
        check_fields(self, {"long_side": self.long_side is None or self.long_side >= 16}, "must be >= 16 or None")


class DISMethod:
    """OpenCV DIS optical flow on contrast-normalised grey images, both directions."""

    name = "dis"
    keyflow = KeyFlowConfig()

    def __init__(self, cfg: DISConfig = DISConfig()) -> None:
        if cfg.preset not in DIS_PRESETS:
            raise ConfigError(f"DISConfig.preset: unknown preset {cfg.preset!r}; choose one of {sorted(DIS_PRESETS)}")
        self.cfg = cfg

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        target, current = check_rgb(target, "target"), check_rgb(current, "current")
        hw = _work_size(target.shape[:2], self.cfg.long_side)
        a = normalize_gray(_resize_to(target, hw), self.cfg.normalize)
        b = normalize_gray(_resize_to(current, hw), self.cfg.normalize)
        return _lift(dis_flow(a, b, self.cfg.preset), dis_flow(b, a, self.cfg.preset), hw, target, current)


# ---- SIFT + RANSAC ----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class SIFTMatchConfig:
    ratio: float = 0.8  # Lowe's ratio test
    ransac_threshold: float = 3.0  # px
    min_inliers: int = 8
    sift: SiftConfig = field(default_factory=SiftConfig)

    def __post_init__(self) -> None:
        check_fields(self, {"ratio": 0 < self.ratio <= 1, "ransac_threshold": self.ransac_threshold > 0,
                            "min_inliers": self.min_inliers >= 4})


class SIFTMethod:
    """SIFT matches, RANSAC homography, and the homography's dense flow in both directions."""

    name = "sift"
    keyflow = KeyFlowConfig()

    def __init__(self, cfg: SIFTMatchConfig = SIFTMatchConfig()) -> None:
        self.cfg = cfg

    def homography(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, int]:
        """3×3 H with x_current ~ H x_target, and the RANSAC inlier count."""
        kt, dt = detect_and_describe(target, self.cfg.sift)
        kc, dc = detect_and_describe(current, self.cfg.sift)
        if len(kt) < 4 or len(kc) < 4:
            raise AlignmentFailed(f"sift: too few keypoints (target {len(kt)}, current {len(kc)})")
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dt, dc, k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < self.cfg.ratio * m[1].distance]
        if len(good) < self.cfg.min_inliers:
            raise AlignmentFailed(f"sift: only {len(good)} matches pass the ratio test")
        src = kt[[m.queryIdx for m in good]]
        dst = kc[[m.trainIdx for m in good]]
        Hm, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, self.cfg.ransac_threshold, maxIters=5000)
        n = int(mask.sum()) if mask is not None else 0
        if Hm is None or n < self.cfg.min_inliers:
            raise AlignmentFailed(f"sift: RANSAC found only {n} inliers")
        return Hm, n

    @staticmethod
    def _dense(Hm: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
        h, w = hw
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        p = np.stack([xs, ys, np.ones_like(xs)], axis=-1) @ Hm.T
        with np.errstate(divide="ignore", invalid="ignore"):
            q = p[..., :2] / p[..., 2:3]
        f = q - np.stack([xs, ys], axis=-1)
        return np.nan_to_num(f, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        target, current = check_rgb(target, "target"), check_rgb(current, "current")
        Hm, _ = self.homography(target, current)
        return self._dense(Hm, target.shape[:2]), self._dense(np.linalg.inv(Hm), current.shape[:2])


# ---- KADFP ------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class KADFPInferenceConfig:
    # The network runs at this long side; its flow is upsampled (and fused with DIS at 640 px). With
    # the fusion, 224 px beat 320 px on dense EPE on the training pairs and on the benchmark, in ~15 %
    # less time (the curve in docs/BENCHMARKS.md); the network alone is coarser at 224 px. It was
    # trained on 144×192 crops.
    long_side: int = 224
    # GRU iterations (None: the model config's, 6). Two, since issue 27: with the fusion, the real-photo
    # benchmark's median dense error is 0.91-0.99 of four's under five lightings and 1.014 / 1.021 under
    # none / overcast, at ~0.07 s less per pair (docs/BENCHMARKS.md, "KADFP fast enough to fly").
    iters: int | None = 2
    device: str = "cpu"
    # Intra-op threads of the network (None: half the CPUs this process may run on, at least one;
    # ``kadfp.runtime.default_threads``): DIS and SIFT run beside it on the rest.
    threads: int | None = None
    # ``auto``: ONNX Runtime on the CPU where it is installed (an export of the checkpoint, made at first
    # use and cached; no torch import once it is), else torch. ``kadfp.runtime``.
    runtime: str = "auto"
    # Where the ONNX exports are kept (None: ``kadfp.runtime.cache_dir()``).
    export_dir: str | None = None
    # Lucas–Kanade refinement of the flow ends at keypoints (the network's 224 px flow is a few px
    # off at 640×480); None: the paper's key-flow rule on the raw flow.
    refine: KeypointRefineConfig | None = field(default_factory=KeypointRefineConfig)
    # Dense refinement: per-pixel fusion of the network's flow with DIS (``stage2.fusion``) at
    # 640 px; None: the network's flow, upsampled.
    fuse: DenseFusionConfig | None = field(default_factory=DenseFusionConfig)

    def __post_init__(self) -> None:
        check_fields(self, {"long_side": self.long_side >= 16, "iters": self.iters is None or self.iters >= 1,
                            "device": bool(self.device), "threads": self.threads is None or self.threads >= 1})
        check_fields(self, {"runtime": self.runtime in runtime.RUNTIMES}, f"must be one of {runtime.RUNTIMES}")


class KADFPMethod:
    """The learned dense flow. Build from a checkpoint (``from_checkpoint``), or from a torch model in
    memory (``KADFPMethod(model, cfg)``; ``net=`` a ``kadfp.runtime`` network instead)."""

    name = "kadfp"

    def __init__(self, model: KADFP | None = None, cfg: KADFPInferenceConfig = KADFPInferenceConfig(),
                 *, net: runtime.TorchNet | runtime.OnnxNet | None = None) -> None:
        if (model is None) == (net is None):
            raise ValueError("KADFPMethod: give a model or a net, not both")
        self.cfg = cfg
        self.net = net if net is not None else runtime.TorchNet(model, cfg.iters, cfg.device, cfg.threads)
        self.model = getattr(self.net, "model", None)  # the torch model (None under ONNX Runtime)
        self.keyflow = KeyFlowConfig(refine=cfg.refine)

    @classmethod
    def from_checkpoint(
        cls, checkpoint: str | Path | None, cfg: KADFPInferenceConfig = KADFPInferenceConfig(),
        *, expect_encoder: EncoderKind | None = None,
    ) -> KADFPMethod:
        """Raises CheckpointError (naming the training command) if missing or corrupt, or (with
        ``expect_encoder``) trained with another feature encoder; ConfigError for a runtime that is not
        installed. Under ONNX Runtime the checkpoint is exported at the first pair of each size."""
        if runtime.resolve_runtime(cfg.runtime, cfg.device) == "onnxruntime":
            if checkpoint is None:
                load_model(None)  # its CheckpointError, naming the training command
            return cls(cfg=cfg, net=runtime.OnnxNet(checkpoint, cfg.iters, cfg.threads, cfg.export_dir,
                                                    expect_encoder=expect_encoder))
        model, _ = load_model(checkpoint, device=cfg.device, expect_encoder=expect_encoder)
        return cls(model, cfg)

    def flow_small(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both flows between two same-size uint8 RGB images h×w×3 (h×w×2 each, float32)."""
        return self.net(a, b)

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with ThreadPoolExecutor(max_workers=1) as side:
            return self.finish(self.queue(target, current, side), side)

    def queue(self, target: np.ndarray, current: np.ndarray, side: Executor) -> QueuedPair:
        """Check the pair and queue its DIS runs on ``side``, a one-worker executor (``finish``).

        A caller with work of its own for ``side`` (``align_images``: the SIFT keypoints, needed only
        once the flow is done) queues it after this, so that the fusion need not wait for DIS."""
        target, current = check_rgb(target, "target"), check_rgb(current, "current")
        hw = _work_size(target.shape[:2], self.cfg.long_side)
        runtime.check_size(hw)
        fuse = self.cfg.fuse
        if fuse is None:
            return QueuedPair(target, current, hw)
        hw_f = _work_size(target.shape[:2], fuse.long_side)
        a = normalize_gray(_resize_to(target, hw_f))
        b = normalize_gray(_resize_to(current, hw_f))
        dis_fw = side.submit(dis_flow, a, b, fuse.dis_preset)
        dis_bw = side.submit(dis_flow, b, a, fuse.dis_preset) if fuse.dis_backward else None
        return QueuedPair(target, current, hw, hw_f, a, b, dis_fw, dis_bw)

    def finish(self, q: QueuedPair, side: Executor) -> tuple[np.ndarray, np.ndarray]:
        """Both flows of a ``queue``d pair: the network on this thread while DIS runs on ``side``, then the
        two fusions side by side (the backward one here too, when ``side`` has not reached it yet)."""
        fw, bw = self.flow_small(_resize_to(q.target, q.hw), _resize_to(q.current, q.hw))
        fuse = self.cfg.fuse
        if fuse is None or q.dis_fw is None:
            return _lift(fw, bw, q.hw, q.target, q.current)
        bw = resize_flow(bw, q.hw_f, q.hw, q.hw_f)
        back_cfg = fuse if fuse.backward_variational else replace(fuse, variational=None)

        def fuse_back() -> np.ndarray:
            return fuse_with_dis(q.b, q.a, bw, None if q.dis_bw is None else q.dis_bw.result(), back_cfg)

        back = side.submit(fuse_back)
        fw = fuse_with_dis(q.a, q.b, resize_flow(fw, q.hw_f, q.hw, q.hw_f), q.dis_fw.result(), fuse)
        bw = fuse_back() if back.cancel() else back.result()
        return _lift(fw, bw, q.hw_f, q.target, q.current)


@dataclass(frozen=True)
class QueuedPair:
    """A pair checked and resized for KADFP, its DIS runs queued (``KADFPMethod.queue``); without
    fusion only the first three fields are set."""

    target: np.ndarray
    current: np.ndarray
    hw: tuple[int, int]  # the network's work size
    hw_f: tuple[int, int] = (0, 0)  # the fusion's
    a: np.ndarray | None = None  # contrast-normalised grey images at hw_f
    b: np.ndarray | None = None
    dis_fw: Future | None = None
    dis_bw: Future | None = None


def make_method(
    name: str, checkpoint: str | Path | None = None, kadfp: KADFPInferenceConfig | None = None
) -> FlowMethod:
    """``kadfp`` uses ``checkpoint``, else the shipped one (CheckpointError naming the training command
    when there is neither)."""
    if name == "kadfp":
        return KADFPMethod.from_checkpoint(checkpoint or default_checkpoint(), kadfp or KADFPInferenceConfig())
    if name == "dis":
        return DISMethod()
    if name == "sift":
        return SIFTMethod()
    raise ConfigError(f"unknown alignment method {name!r}; choose one of {', '.join(METHODS)}")
