"""The simulated camera's sensor and image pipeline: auto-exposure, vignetting, noise, JPEG.

The renderer's uint8 RGB output is taken as the display-referred (gamma ~2.2) image the scene would
give at base exposure. The model linearises it, applies lens vignetting, captures it on a sensor with
an exposure (shutter, then analog gain) chosen by auto-exposure, adds shot and read noise (both amplified
by the gain, so a brightened night scene is noisier), re-encodes to display space and quantises.
``encode_jpeg`` then compresses it as the camera's encoder would.

Auto-exposure meters each frame and steps the gain for the next one toward a target mean brightness,
by at most ``max_step_stops`` a frame and within ``[gain_min, gain_max]``, the way a video camera
adapts over a few frames. A still is exposed with the gain converged on that still's own image.

Everything is pure numpy and deterministic for a seed.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtri

from rephoto.errors import ConfigError, check_fields

logger = logging.getLogger(__name__)

_ENCODE_LEVELS = 4096  # resolution of the metering's linear -> display look-up table
_NORMAL_QUANTILES = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass(frozen=True, kw_only=True)
class CameraModelConfig:
    """Sensor and ISP parameters of the simulated camera."""

    target_mean: float = 0.45  # display-referred mean luma (0..1) auto-exposure aims for
    # Exposure range relative to the rendered image's own exposure (1): below 1 the shutter shortens,
    # above 1 analog gain amplifies the same photons (and their noise).
    gain_min: float = 1.0 / 16.0
    gain_max: float = 16.0
    initial_gain: float = 1.0
    adapt_rate: float = 0.4  # fraction of the remaining exposure error (in stops) corrected per frame
    max_step_stops: float = 0.5  # most the gain changes in one frame, in stops (factors of two)
    tolerance_stops: float = 0.05  # dead band: no change when the error is smaller than this
    full_well_e: float = 4000.0  # electrons at full scale and base gain
    read_noise_e: float = 4.0  # read noise, electrons RMS
    vignetting: float = 0.12  # relative brightness loss at the image corners (0 = none)
    gamma: float = 2.2
    metering_stride: int = 8  # meter on every n-th pixel in each direction
    still_max_iters: int = 40  # AE iterations allowed when converging for a still

    def __post_init__(self) -> None:
        checks = {
            "target_mean": 0.0 < self.target_mean < 1.0,
            "gain_min": 0.0 < self.gain_min <= self.initial_gain,
            "gain_max": self.gain_max >= self.initial_gain,
            "adapt_rate": 0.0 < self.adapt_rate <= 1.0,
            "max_step_stops": self.max_step_stops > 0.0,
            "full_well_e": self.full_well_e > 0.0,
            "read_noise_e": self.read_noise_e >= 0.0,
            "vignetting": 0.0 <= self.vignetting < 1.0,
            "gamma": self.gamma > 0.0,
            "metering_stride": self.metering_stride >= 1,
        }
        check_fields(self, checks, "has a bad value")


def _check_rgb(rgb: np.ndarray, name: str = "rgb") -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        shape = getattr(rgb, "shape", None)
        dtype = getattr(rgb, "dtype", None)
        raise ValueError(f"{name} must be a uint8 H×W×3 array, got shape {shape} dtype {dtype}")


class CameraModel:
    """Stateful sensor model: one instance per camera, fed frames in order.

    ``process(rgb, seed)`` exposes one video frame with the current gain and then adapts the gain;
    ``still(rgb, seed)`` exposes a still with the gain converged on that image (the video AE state is
    left alone). Seeds may be an int or a sequence of ints, e.g. ``(camera_seed, stream, index)``.
    """

    def __init__(self, config: CameraModelConfig | None = None) -> None:
        self.config = config or CameraModelConfig()
        c = self.config
        self.gain = float(c.initial_gain)
        self._decode = ((np.arange(256, dtype=np.float64) / 255.0) ** c.gamma).astype(np.float32)
        levels = np.linspace(0.0, 1.0, _ENCODE_LEVELS)
        self._encode_f = (levels ** (1.0 / c.gamma)).astype(np.float32)
        self._vignette: np.ndarray | None = None

    # ---- pieces --------------------------------------------------------------------------

    def vignette(self, height: int, width: int) -> np.ndarray:
        """H×W×1 float32 relative illumination: 1 at the centre, 1 - vignetting at the corners."""
        if self._vignette is None or self._vignette.shape[:2] != (height, width):
            y = (np.arange(height, dtype=np.float32) - (height - 1) / 2.0) / (height / 2.0)
            x = (np.arange(width, dtype=np.float32) - (width - 1) / 2.0) / (width / 2.0)
            r2 = (x[None, :] ** 2 + y[:, None] ** 2) / 2.0  # 1 at the corners
            self._vignette = (1.0 - self.config.vignetting * r2)[..., None].astype(np.float32)
        return self._vignette

    def linearize(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 H×W×3 display image -> float32 H×W×3 linear irradiance at base exposure, vignetted."""
        _check_rgb(rgb)
        lin = cv2.LUT(np.ascontiguousarray(rgb), self._decode)
        if self.config.vignetting > 0.0:
            lin *= self.vignette(*rgb.shape[:2])
        return lin

    def meter(self, linear: np.ndarray, gain: float) -> float:
        """Mean display-referred luma (0..1) of ``linear`` (H×W×3) times ``gain``, without noise."""
        s = self.config.metering_stride
        sample = linear[::s, ::s] @ _LUMA
        idx = np.clip(sample * gain, 0.0, 1.0) * (_ENCODE_LEVELS - 1)
        return float(self._encode_f[idx.astype(np.int32)].mean())

    def next_gain(self, measured: float, gain: float) -> float:
        """One auto-exposure step from the brightness ``measured`` at ``gain``."""
        c = self.config
        err_stops = c.gamma * np.log2(c.target_mean / max(measured, 1e-4))
        if abs(err_stops) < c.tolerance_stops:
            return gain
        step = float(np.clip(c.adapt_rate * err_stops, -c.max_step_stops, c.max_step_stops))
        return float(np.clip(gain * 2.0**step, c.gain_min, c.gain_max))

    def expose(
        self, linear: np.ndarray, gain: float, seed: int | Sequence[int], *, applied_gain: float = 1.0,
        iso_gain: float = 1.0,
    ) -> np.ndarray:
        """Capture ``linear`` (float32 H×W×3) at total ``gain`` with shot and read noise -> uint8 H×W×3.

        ``applied_gain`` is the part of the gain already in ``linear`` (a renderer that exposed the
        HDR image itself, which avoids amplifying its 8-bit quantisation); the rest is applied here.
        Exposure below 1 is a shorter shutter (fewer photons, the same amplification); above 1 it is
        analog gain at the full shutter (the same photons, amplified). Shot noise (Poisson, in its
        Gaussian limit) and read noise are drawn per pixel and channel in electrons at the sensor,
        then amplified with the signal.

        ``iso_gain`` (≥ 1): the sensor gain the scene's darkness needs beyond the longest shutter
        (``CameraEffects.iso_gain``): the same image from that many times fewer photons.
        """
        c = self.config
        rng = np.random.default_rng(seed)
        shutter, analog = min(gain, 1.0), max(gain, 1.0) * iso_gain
        electrons = linear * np.float32(c.full_well_e * shutter / (applied_gain * iso_gain))
        sigma = np.sqrt(electrons + np.float32(c.read_noise_e**2))
        # Standard normal deviates by inverse CDF of 16-bit uniforms: exact quantiles, ~3x faster
        # than Generator.standard_normal on this machine.
        u16 = np.frombuffer(rng.bytes(2 * electrons.size), dtype=np.uint16).reshape(electrons.shape)
        sigma *= _NORMAL_QUANTILES[u16]
        electrons += sigma
        electrons *= np.float32(analog / c.full_well_e)
        out = np.clip(electrons, 0.0, 1.0, out=electrons)
        np.power(out, np.float32(1.0 / c.gamma), out=out)
        out *= np.float32(255.0)
        out += np.float32(0.5)
        return out.astype(np.uint8)

    # ---- frames --------------------------------------------------------------------------

    def process(self, rgb: np.ndarray, seed: int | Sequence[int], *, applied_gain: float = 1.0,
                iso_gain: float = 1.0) -> np.ndarray:
        """One video frame at the current ``gain``: uint8 H×W×3 render -> uint8 H×W×3; then adapt.

        ``applied_gain``: 1 when ``rgb`` is at base exposure; ``self.gain`` when the renderer was
        asked to expose at the current gain itself.
        """
        linear = self.linearize(rgb)
        gain = self.gain
        out = self.expose(linear, gain, seed, applied_gain=applied_gain, iso_gain=iso_gain)
        self.gain = self.next_gain(self.meter(linear, gain / applied_gain), gain)
        return out

    def converged_gain(self, linear: np.ndarray, start: float | None = None, applied_gain: float = 1.0) -> float:
        """The gain auto-exposure settles on for ``linear`` (exposed at ``applied_gain``)."""
        gain = self.gain if start is None else float(start)
        for _ in range(self.config.still_max_iters):
            new = self.next_gain(self.meter(linear, gain / applied_gain), gain)
            if new == gain:
                break
            gain = new
        return gain

    def still(
        self, rgb: np.ndarray, seed: int | Sequence[int], *, applied_gain: float = 1.0, iso_gain: float = 1.0
    ) -> tuple[np.ndarray, float]:
        """A still exposed at the gain converged on its own image: (uint8 H×W×3, gain).

        The video AE state is left alone. With a renderer that applies the gain itself, render at
        ``converged_gain`` first and pass it as ``applied_gain`` (see ``camera_service``).
        """
        linear = self.linearize(rgb)
        gain = self.converged_gain(linear, applied_gain=applied_gain)
        return self.expose(linear, gain, seed, applied_gain=applied_gain, iso_gain=iso_gain), gain


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """uint8 H×W×3 RGB -> baseline JPEG bytes at ``quality`` (1..100)."""
    _check_rgb(rgb)
    if not 1 <= int(quality) <= 100:
        raise ConfigError(f"jpeg_quality: must be in 1..100, got {quality!r}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("cv2.imencode failed to encode a JPEG")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> uint8 H×W×3 RGB."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable JPEG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
