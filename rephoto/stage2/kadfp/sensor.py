"""Photometric augmentation modelled on a real camera: scene light, lens, sensor, image pipeline.

``sensor_relight(img, rng, cfg)`` (uint8 RGB H×W×3 in and out, a pure function of ``rng``):
  1. undo sRGB to linear light, with an optional defocus blur;
  2. scene light: the illuminant's colour temperature against a camera white balance fixed at
     6500 K, an exposure change in EV, and in low light (strong under-exposure) up to three warm
     or cool point lamps lighting the surfaces near them;
  3. lens: vignetting (the cos⁴ law's radial falloff);
  4. sensor: Poisson–Gaussian noise in electrons (shot noise from a full well, so its relative
     size grows as exposure falls, plus read noise), saturation, then the camera's gain (auto
     ISO) bringing back part of the lost exposure, noise and all;
  5. output: a 14-bit ADC, a tone curve (sRGB or a plain gamma, then an S-curve), 8 bits, JPEG.
Each effect has its own probability. Shot noise is drawn in its Gaussian limit (variance = mean,
the usual heteroscedastic model of Foi et al. 2008); exact Poisson draws are several times slower.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtri

from rephoto.errors import check_fields

_ADC_LEVELS = 16384  # 14-bit raw
_LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709, linear
_WB_KELVIN = 6500.0  # the camera's fixed white balance (daylight)
_COARSE = 4  # smooth light fields are drawn at 1/4 resolution
_NORMAL_QUANTILES = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    p_apply: float = 0.9  # else the image passes unchanged
    p_blur: float = 0.1  # defocus
    blur_sigma: tuple[float, float] = (0.5, 1.2)  # px
    p_colour_temp: float = 0.6
    kelvin_range: tuple[float, float] = (2500.0, 10000.0)  # scene illuminant, drawn uniform in mired
    p_exposure: float = 0.7  # an ordinary exposure error (when not low light)
    ev_range: tuple[float, float] = (-2.0, 1.0)
    p_low_light: float = 0.25  # dusk / night: strong under-exposure
    low_light_ev: tuple[float, float] = (-6.0, -3.0)
    iso_recovery: tuple[float, float] = (0.4, 1.0)  # fraction of the lost EV the camera's gain restores
    p_lamps: float = 0.5  # in low light: 1..max_lamps point lamps
    max_lamps: int = 3
    lamp_height: tuple[float, float] = (0.05, 0.3)  # lamp-to-surface distance, fraction of the diagonal
    lamp_power: tuple[float, float] = (1.0, 8.0)  # peak illuminance, in multiples of the dimmed ambient light
    warm_kelvin: tuple[float, float] = (2000.0, 3200.0)  # sodium / tungsten
    cool_kelvin: tuple[float, float] = (4000.0, 7000.0)  # LED / fluorescent
    p_vignette: float = 0.5
    vignette_strength: tuple[float, float] = (0.1, 0.6)  # brightness lost at the corners
    p_noise: float = 0.9
    full_well: tuple[float, float] = (1000.0, 20000.0)  # electrons at saturation, base ISO (log-uniform)
    read_noise: tuple[float, float] = (1.0, 8.0)  # electrons RMS
    p_srgb: float = 0.5  # the sRGB curve, else a plain gamma
    gamma_range: tuple[float, float] = (1.8, 2.6)
    contrast_range: tuple[float, float] = (-0.3, 0.7)  # S-curve strength (< 0 flattens)
    p_jpeg: float = 0.5
    jpeg_quality: tuple[int, int] = (30, 95)

    def __post_init__(self) -> None:
        probs = ("p_apply", "p_blur", "p_colour_temp", "p_exposure", "p_low_light", "p_lamps", "p_vignette",
                 "p_noise", "p_srgb", "p_jpeg")
        checks = {p: 0.0 <= getattr(self, p) <= 1.0 for p in probs}
        checks |= {
            "kelvin_range": 1000.0 <= self.kelvin_range[0] <= self.kelvin_range[1] <= 40000.0,
            "max_lamps": self.max_lamps >= 1,
            "full_well": 0.0 < self.full_well[0] <= self.full_well[1],
            "read_noise": 0.0 <= self.read_noise[0] <= self.read_noise[1],
            "gamma_range": 0.0 < self.gamma_range[0] <= self.gamma_range[1],
            "contrast_range": -1.0 < self.contrast_range[0] <= self.contrast_range[1] < 1.0,  # stays monotonic
            "jpeg_quality": 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100,
        }
        check_fields(self, checks, "has a bad value")


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * np.maximum(v, 0.0031308) ** (1 / 2.4) - 0.055)


_DECODE = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Linear RGB of a blackbody at ``kelvin``, unit luminance.

    Tanner Helland's fit (2012) to Mitchell Charity's blackbody table (CIE 1964 10° observer, sRGB
    primaries), which gives display sRGB; decoded to linear light here. Good from 1000 to 40000 K.
    """
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else 0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307
    rgb = srgb_to_linear(np.clip(np.array([r, g, b]), 0.0, 255.0) / 255.0)
    return rgb / float(rgb @ _LUMA)


def white_balance_gains(kelvin: float) -> np.ndarray:
    """Per-channel gains of light at ``kelvin`` seen by a camera balanced for 6500 K (unit luminance)."""
    g = kelvin_rgb(kelvin) / kelvin_rgb(_WB_KELVIN)
    return g / float(g @ _LUMA)


def _mired(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    """A colour temperature drawn uniform in mired (1e6 / K), perceptually even."""
    lo, hi = lo_hi
    return 1e6 / rng.uniform(1e6 / hi, 1e6 / lo)


def _coarse_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution pixel coordinates at every ``_COARSE``-th pixel: (n×1, 1×m)."""
    ny, nx = max(2, -(-h // _COARSE)), max(2, -(-w // _COARSE))
    return np.linspace(0, h - 1, ny, dtype=np.float32)[:, None], np.linspace(0, w - 1, nx, dtype=np.float32)[None, :]


def _lamps(h: int, w: int, ambient: float, rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """Illuminance of 1..max_lamps point lamps on a coarse grid (n×m×3, white-balanced RGB)."""
    ys, xs = _coarse_grid(h, w)
    diag = float(np.hypot(h, w))
    light = np.zeros((ys.shape[0], xs.shape[1], 3), np.float32)
    for _ in range(int(rng.integers(1, cfg.max_lamps + 1))):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        hgt = rng.uniform(*cfg.lamp_height) * diag
        k = _mired(rng, cfg.warm_kelvin if rng.random() < 0.5 else cfg.cool_kelvin)
        colour = (white_balance_gains(k) * rng.uniform(*cfg.lamp_power) * ambient).astype(np.float32)
        t = 1.0 / (1.0 + ((ys - cy) ** 2 + (xs - cx) ** 2) / np.float32(hgt**2))
        light += (t * np.sqrt(t))[..., None] * colour  # E ∝ cos³θ: a lamp hgt above the surface
    return light


def _vignette(h: int, w: int, strength: float) -> np.ndarray:
    """Falloff 1 / (1 + k r²)² (the cos⁴ law), ``1 - strength`` at the corners, on a coarse grid (n×m×1)."""
    ys, xs = _coarse_grid(h, w)
    r2 = (((ys - (h - 1) / 2) / (h / 2)) ** 2 + ((xs - (w - 1) / 2) / (w / 2)) ** 2) / 2
    k = (1.0 - strength) ** -0.5 - 1.0
    return (1.0 / (1.0 + k * r2) ** 2)[..., None].astype(np.float32)


def _light(h: int, w: int, rng: np.random.Generator, cfg: SensorConfig) -> tuple[np.ndarray, float]:
    """Gain from the image to the light at the sensor (1 = saturation at base ISO), and the EV change.

    Ambient light (its colour and the exposure) times the image, plus lamps lighting the same
    surfaces, then vignetting: a 3-vector, or an h×w×3 field (smooth, so drawn coarse and resized).
    """
    ambient = np.ones(3)
    if rng.random() < cfg.p_colour_temp:
        ambient = white_balance_gains(_mired(rng, cfg.kelvin_range))
    low = rng.random() < cfg.p_low_light
    ev = rng.uniform(*cfg.low_light_ev) if low else rng.uniform(*cfg.ev_range) if rng.random() < cfg.p_exposure else 0.0
    gain: np.ndarray = (ambient * 2.0**ev).astype(np.float32)
    if low and rng.random() < cfg.p_lamps:
        gain = gain + _lamps(h, w, 2.0**ev, rng, cfg)
    if rng.random() < cfg.p_vignette:
        gain = gain * _vignette(h, w, rng.uniform(*cfg.vignette_strength))
    if gain.ndim == 3:
        gain = cv2.resize(gain, (w, h), interpolation=cv2.INTER_LINEAR)
    return gain, ev


def _normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal float32 deviates: exact quantiles of 16-bit uniforms, faster than the ziggurat here."""
    n = int(np.prod(shape))
    return np.take(_NORMAL_QUANTILES, np.frombuffer(rng.bytes(2 * n), np.uint16)).reshape(shape)


def _capture(x: np.ndarray, ev: float, rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """Noise in electrons, full-well saturation, the camera's gain and the ADC: 14-bit codes (uint16)."""
    gain = 2.0 ** (-ev * rng.uniform(*cfg.iso_recovery)) if ev < 0 else 1.0
    scale = 1.0
    if rng.random() < cfg.p_noise:
        fw = float(np.exp(rng.uniform(*np.log(cfg.full_well))))
        read = rng.uniform(*cfg.read_noise)
        x *= np.float32(fw)  # electrons
        sd = x + np.float32(read**2)
        np.sqrt(sd, out=sd)
        sd *= _normal(rng, x.shape)
        x += sd
        scale = fw
    np.clip(x, 0.0, scale, out=x)  # the full well
    x *= np.float32(gain * (_ADC_LEVELS - 1) / scale)
    np.minimum(x, np.float32(_ADC_LEVELS - 1), out=x)  # the ADC
    x += np.float32(0.5)
    return x.astype(np.uint16)


def _tone_lut(rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """14-bit linear -> uint8 display: sRGB or a plain gamma, then an S-curve."""
    v = np.linspace(0.0, 1.0, _ADC_LEVELS)
    y = linear_to_srgb(v) if rng.random() < cfg.p_srgb else v ** (1.0 / rng.uniform(*cfg.gamma_range))
    c = rng.uniform(*cfg.contrast_range)
    y = y + c * (y * y * (3.0 - 2.0 * y) - y)  # blend toward smoothstep
    return (np.clip(y, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if ok else img


def sensor_relight(img: np.ndarray, rng: np.random.Generator, cfg: SensorConfig = SensorConfig()) -> np.ndarray:
    """A copy of ``img`` (uint8 RGB H×W×3) as another camera would see the scene in other light."""
    if rng.random() >= cfg.p_apply:
        return img.copy()
    x = cv2.LUT(np.ascontiguousarray(img), _DECODE)
    if rng.random() < cfg.p_blur:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(*cfg.blur_sigma))
    gain, ev = _light(*x.shape[:2], rng, cfg)
    x *= gain
    out = np.take(_tone_lut(rng, cfg), _capture(x, ev, rng, cfg))
    if rng.random() < cfg.p_jpeg:
        out = _jpeg(out, int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1)))
    return out
