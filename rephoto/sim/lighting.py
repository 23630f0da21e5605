"""Lighting presets for the simulator: sun, sky, artificial lights and the camera's photometric response.

Radiometry is in linear units where a white Lambertian surface facing the noon sun reaches about
1.0 before exposure. The camera then applies ``exposure``, per-channel ``white_balance`` gains,
additive sensor noise (``noise_read`` plus ``noise_shot`` × signal, only when the caller passes a
noise seed), clipping and the encoding gamma (``out = linear ** (1 / gamma)``).

Colours are linear RGB triples. ``sun_direction`` is a unit vector in local NED pointing from the
scene toward the sun, so a sun above the horizon has a negative z (down) component.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from rephoto.errors import ConfigError

Vec3 = tuple[float, float, float]


def sun_direction(azimuth_deg: float, elevation_deg: float) -> Vec3:
    """Unit NED vector toward a sun at compass ``azimuth_deg`` (0 north, 90 east) and ``elevation_deg``."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el))


_NOON_SUN = sun_direction(180.0, 60.0)


@dataclass(frozen=True)
class Lighting:
    """One lighting condition plus the camera exposure that goes with it."""

    name: str = "custom"
    sun_direction: Vec3 = _NOON_SUN
    sun_color: Vec3 = (1.0, 0.97, 0.92)
    sun_intensity: float = 1.0
    ambient_color: Vec3 = (0.75, 0.85, 1.0)  # sky light, hemispherical (stronger from above)
    ambient_intensity: float = 0.3
    sky_zenith: Vec3 = (0.25, 0.45, 0.85)  # background colour straight up ...
    sky_horizon: Vec3 = (0.7, 0.8, 0.92)  # ... and at the horizon
    fixtures_on: bool = False  # light the site's LightFixtures (always lit on indoor sites)
    fixture_gain: float = 1.0  # scales outdoor fixtures' intensity
    indoor_fixture_gain: float = 1.0  # scales indoor fixtures (night: the hall on its night lighting)
    exposure: float = 1.0
    white_balance: Vec3 = (1.0, 1.0, 1.0)
    gamma: float = 2.2
    noise_read: float = 0.002  # sensor noise sigma, linear full-scale units
    noise_shot: float = 0.004  # signal-dependent part: sigma² = read² + shot² · signal
    shadows: bool = True  # sun shadows (also needs RenderConfig.shadows)
    # the scene's exposure value at ISO 100, outdoors and indoors, that a camera's auto-exposure meters
    # (the standard EV table: full sun 15, light overcast 13, heavy overcast 12, just after sunset 9–11,
    # floodlit buildings 3–5, offices and work areas 7–8); sets the shutter time (CameraEffects.exposure_for)
    ev100: float = 15.0
    ev100_indoor: float = 7.5

    def __post_init__(self) -> None:
        n = math.sqrt(sum(c * c for c in self.sun_direction))
        if not n > 0:
            raise ConfigError(f"lighting {self.name!r}: sun_direction must be non-zero, got {self.sun_direction}")
        object.__setattr__(self, "sun_direction", tuple(float(c) / n for c in self.sun_direction))
        if self.exposure <= 0 or self.gamma <= 0:
            raise ConfigError(
                f"lighting {self.name!r}: exposure and gamma must be > 0, got {self.exposure}, {self.gamma}"
            )
        if len(self.white_balance) != 3 or min(self.white_balance) <= 0:
            raise ConfigError(f"lighting {self.name!r}: white_balance must be 3 gains > 0, got {self.white_balance}")


PRESETS: dict[str, Lighting] = {
    "noon": Lighting(name="noon"),
    "morning": Lighting(
        name="morning",
        ev100=13.0,
        sun_direction=sun_direction(100.0, 22.0),
        sun_color=(1.0, 0.82, 0.62),
        sun_intensity=0.9,
        ambient_color=(0.7, 0.8, 1.0),
        ambient_intensity=0.25,
        sky_zenith=(0.3, 0.45, 0.75),
        sky_horizon=(0.95, 0.8, 0.65),
        exposure=1.1,
        white_balance=(1.0, 1.0, 1.05),
    ),
    "overcast": Lighting(
        name="overcast",
        ev100=12.0,
        sun_direction=sun_direction(160.0, 45.0),
        sun_color=(0.95, 0.97, 1.0),
        sun_intensity=0.12,
        ambient_color=(0.92, 0.95, 1.0),
        ambient_intensity=0.75,
        sky_zenith=(0.62, 0.64, 0.68),
        sky_horizon=(0.78, 0.79, 0.8),
        exposure=1.05,
        white_balance=(0.97, 1.0, 1.04),
        shadows=False,
    ),
    "dusk": Lighting(
        name="dusk",
        ev100=10.0,
        sun_direction=sun_direction(290.0, 5.0),
        sun_color=(1.0, 0.55, 0.3),
        sun_intensity=0.55,
        ambient_color=(0.8, 0.62, 0.72),
        ambient_intensity=0.16,
        sky_zenith=(0.18, 0.2, 0.4),
        sky_horizon=(0.9, 0.5, 0.3),
        fixtures_on=True,
        fixture_gain=0.08,
        exposure=1.2,
        noise_read=0.004,
        noise_shot=0.006,
    ),
    "night": Lighting(
        name="night",
        ev100=5.0,
        ev100_indoor=5.8,  # the hall on its night lighting: 0.3 of its fixtures (−1.7 EV)
        sun_direction=sun_direction(200.0, 35.0),  # the moon
        sun_color=(0.6, 0.7, 1.0),
        sun_intensity=0.03,
        ambient_color=(0.4, 0.5, 0.9),
        ambient_intensity=0.025,
        sky_zenith=(0.004, 0.006, 0.015),
        sky_horizon=(0.015, 0.018, 0.03),
        fixtures_on=True,
        fixture_gain=0.12,
        indoor_fixture_gain=0.3,
        exposure=0.5,
        white_balance=(1.0, 1.0, 1.0),
        noise_read=0.004,
        noise_shot=0.012,
        shadows=True,
    ),
    # The cast-shadow and white-balance lightings of a patrol against a noon target (issue 27). Late
    # afternoon: the sun low in the west, so long shadows fall across what the noon photo showed lit,
    # and the sky's share of the light is smaller (deeper shadows). Indoors the hall keeps its fixtures.
    "shadow": Lighting(
        name="shadow",
        ev100=14.0,
        sun_direction=sun_direction(250.0, 25.0),
        sun_color=(1.0, 0.9, 0.78),
        sun_intensity=1.0,
        ambient_color=(0.7, 0.8, 1.0),
        ambient_intensity=0.16,
    ),
    # Noon light, the camera balanced for daylight under 3200 K light: red up, blue down (the gains of
    # ``bench.lighting``'s white_balance recipe, 0.95 overall).
    "white_balance": Lighting(name="white_balance", white_balance=(1.19, 0.95, 0.65)),
}


def lighting_names() -> list[str]:
    return list(PRESETS)


def get_lighting(name: str) -> Lighting:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown lighting {name!r}; known: {', '.join(PRESETS)}") from None


def shifted(
    l: Lighting,
    *,
    exposure: float | None = None,
    white_balance: tuple[float, float, float] | None = None,
    gamma: float | None = None,
) -> Lighting:
    """A global photometric shift on top of ``l``: each argument multiplies the current value.

    ``exposure`` multiplies the exposure (2.0 is one stop brighter), ``white_balance`` multiplies the
    (r, g, b) gains, ``gamma`` multiplies the encoding gamma. ``None`` leaves a value as it is.
    """
    changes: dict = {}
    if exposure is not None:
        if exposure <= 0:
            raise ConfigError(f"exposure shift must be > 0, got {exposure}")
        changes["exposure"] = l.exposure * float(exposure)
    if white_balance is not None:
        wb = tuple(float(g) for g in white_balance)
        if len(wb) != 3 or min(wb) <= 0:
            raise ConfigError(f"white_balance shift must be 3 gains > 0, got {white_balance}")
        changes["white_balance"] = tuple(a * b for a, b in zip(l.white_balance, wb, strict=True))
    if gamma is not None:
        if gamma <= 0:
            raise ConfigError(f"gamma shift must be > 0, got {gamma}")
        changes["gamma"] = l.gamma * float(gamma)
    return replace(l, **changes) if changes else l
