"""One rendered frame at a pose, written as PNG with its metric depth beside it."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError, InputFileError


def snapshot(
    *,
    site: str,
    lighting: str,
    changes: Sequence[str],
    pose: geometry.Pose,
    out: Path,
    width: int = 640,
    height: int = 480,
    hfov_deg: float = 70.0,
    zoom: float = 1.0,
    noise_seed: int | None = None,
) -> tuple[Path, Path]:
    """Render and write ``out`` (PNG) and ``out`` with suffix ``.depth.npy`` (float32 metres, inf = empty)."""
    import cv2

    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.render import Renderer
    from rephoto.sim.scene_changes import apply_changes, parse_change
    from rephoto.sim.sites import get_site

    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out must end in .png, got {out}")
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise ConfigError(f"image size {width}×{height} out of range 16..8192")
    if not (1.0 <= hfov_deg <= 170.0) or zoom <= 0:
        raise ConfigError(f"--hfov-deg must be in 1..170 and --zoom > 0 (got {hfov_deg}, {zoom})")
    the_site = get_site(site)
    parsed = [parse_change(c) for c in changes]
    apply_changes(the_site, parsed)  # validates names before any GL work
    K = geometry.Intrinsics.from_hfov(width, height, np.deg2rad(hfov_deg)).zoomed(zoom)
    with Renderer(the_site, get_lighting(lighting), parsed) as renderer:
        frame = renderer.render(pose, K, noise_seed=noise_seed)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(out), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)):
            raise OSError("cv2.imwrite failed")
        depth_path = out.with_suffix(".depth.npy")
        np.save(depth_path, frame.depth.astype(np.float32))
    except OSError as e:
        raise InputFileError(f"cannot write {out}: {e}") from None
    return out, depth_path
