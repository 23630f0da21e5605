"""What the camera service records and hands out: video frames, the stills' ground truth, timing stats."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rephoto.geometry import Intrinsics, Pose


@dataclass(frozen=True)
class StillTruth:
    """Ground truth of one still, for scoring only: the pose and intrinsics it was rendered with."""

    index: int
    pose: Pose
    intrinsics: Intrinsics
    gain: float
    time: float  # time.time() when rendered
    depth: np.ndarray | None = None  # float32 H×W metres along the optical axis (real renderer only)
    capture_time_s: float = math.nan  # vehicle seconds at mid-exposure (NaN: no vehicle clock)


class VideoFrame(NamedTuple):
    """A published video frame: its index, ``time.time()`` when published, the JPEG, and its capture
    time in vehicle seconds (NaN without a vehicle clock)."""

    index: int
    stamp: float
    jpeg: bytes
    capture_time_s: float = math.nan


@dataclass
class FrameStats:
    frames: int = 0
    late: int = 0  # times the render loop fell more than a frame behind its schedule
    render_s: float = 0.0
    effects_s: float = 0.0
    model_s: float = 0.0
    jpeg_s: float = 0.0
    h264_frames: int = 0
    h264_s: float = 0.0

    def add(self, render_s: float, effects_s: float, model_s: float, jpeg_s: float) -> None:
        self.frames += 1
        self.render_s += render_s
        self.effects_s += effects_s
        self.model_s += model_s
        self.jpeg_s += jpeg_s

    def summary(self) -> dict[str, float]:
        n = max(self.frames, 1)
        return {
            "frames": self.frames,
            "late": self.late,
            "render_ms": 1000 * self.render_s / n,
            "effects_ms": 1000 * self.effects_s / n,
            "model_ms": 1000 * self.model_s / n,
            "jpeg_ms": 1000 * self.jpeg_s / n,
            "h264_ms": 1000 * self.h264_s / max(self.h264_frames, 1),
        }
