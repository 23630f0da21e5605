"""What the camera service's render thread draws with: a plain render function, or the real renderer."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.camera_config import CameraConfig

RenderFn = Callable[[Pose, Intrinsics, int], np.ndarray]


class Source:
    """What the render thread draws with: (pose, K, index, gain) -> (rgb, depth or None, applied gain)."""

    applies_gain = False  # the gain passed in is ignored; the camera model applies it digitally

    def __init__(self, render_fn: RenderFn) -> None:
        self._fn = render_fn

    def __call__(
        self, pose: Pose, K: Intrinsics, index: int, gain: float
    ) -> tuple[np.ndarray, np.ndarray | None, float]:
        return self._fn(pose, K, index), None, 1.0  # a plain render_fn: gain is applied digitally

    def close(self) -> None:
        pass


class RendererSource(Source):
    """The real renderer. Built inside the render thread, which then owns its GL context.

    The auto-exposure gain goes into the renderer's exposure, so it multiplies the linear HDR image
    before 8-bit quantisation (a brightened night scene is noisy, not banded).
    """

    applies_gain = True

    def __init__(self, config: CameraConfig) -> None:
        from rephoto.sim.lighting import get_lighting
        from rephoto.sim.render import Renderer
        from rephoto.sim.scene_changes import parse_change
        from rephoto.sim.sites import get_site

        site = get_site(config.site)
        self._lighting = get_lighting(config.lighting)
        self._renderer = Renderer(site, self._lighting, [parse_change(c) for c in config.changes])

    def __call__(
        self, pose: Pose, K: Intrinsics, index: int, gain: float
    ) -> tuple[np.ndarray, np.ndarray | None, float]:
        self._renderer.set_lighting(replace(self._lighting, exposure=self._lighting.exposure * gain))
        frame = self._renderer.render(pose, K)
        return frame.rgb, frame.depth, gain

    def close(self) -> None:
        self._renderer.close()
