"""The simulated vehicle's map: local NED metres <-> WGS84 latitude and longitude about a fixed origin.

An equirectangular projection about the origin (exact enough over a site's few hundred metres): the same
mapping the autopilot's GLOBAL_POSITION_INT has always used. Also turns uploaded fence items into zones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rephoto.errors import ConfigError
from rephoto.sim.vehicle import Zone, Zones

EARTH_RADIUS_M = 6378137.0


@dataclass(frozen=True)
class LocalOrigin:
    """Latitude, longitude (degrees) and altitude (metres AMSL) of the NED origin (z = 0 is the ground there)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def offset_deg(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Degrees of latitude and longitude that ``north_m``, ``east_m`` metres are here."""
        return (math.degrees(north_m / EARTH_RADIUS_M),
                math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))))

    def latlon_e7(self, p_ned: np.ndarray) -> tuple[int, int]:
        """(lat, lon) in degrees × 1e7 of the NED point ``p_ned`` (shape (3,) or (2,))."""
        dlat, dlon = self.offset_deg(p_ned[0], p_ned[1])
        return round((self.lat_deg + dlat) * 1e7), round((self.lon_deg + dlon) * 1e7)

    def north_east(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """The inverse of :meth:`latlon_e7`: metres north and east of the origin."""
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and abs(lat_deg) <= 90 and abs(lon_deg) <= 180):
            raise ConfigError(f"position: latitude/longitude out of range: {lat_deg!r}, {lon_deg!r}")
        n = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        e = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return n, e


def zones_from_fence_items(items: list[Any], origin: LocalOrigin, d: Any) -> Zones:
    """The zones of a MAVLink fence list (MAV_CMD_NAV_FENCE_* items, x/y in degrees); ConfigError naming the item
    when the list is malformed (a polygon's vertex count, an unknown command)."""
    inclusion = {
        d.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION: True, d.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION: False,
    }
    circles = {d.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION: True, d.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION: False}
    zones: list[Zone] = []
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in circles:
            zones.append(Zone(circles[it.command], center=origin.north_east(it.x, it.y), radius_m=it.params[0]))
            i += 1
        elif it.command in inclusion:
            n = int(it.params[0])
            group = items[i:i + n]
            if n < 3 or len(group) < n or any(g.command != it.command or int(g.params[0]) != n for g in group):
                raise ConfigError(f"fence item {i}: polygon of {n} vertices is incomplete or mixed")
            zones.append(Zone(inclusion[it.command], vertices=tuple(origin.north_east(g.x, g.y) for g in group)))
            i += n
        elif it.command == d.MAV_CMD_NAV_FENCE_RETURN_POINT:
            i += 1
        else:
            raise ConfigError(f"fence item {i}: command {it.command} is not a fence item")
    return Zones(tuple(zones))
