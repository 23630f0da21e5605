"""The geofence: an NED box the vehicle is kept inside, and the polygon and circle zones uploaded over MAVLink."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rephoto.errors import ConfigError


@dataclass(frozen=True)
class Fence:
    """An NED box the vehicle is kept inside (ArduPilot's fence + avoidance, simplified).

    The vehicle stops ``margin_m`` inside each face; position targets outside are clamped. The
    bottom face is the ground and is handled by ground contact, not by the fence.
    """

    min_ned: tuple[float, float, float] = (-50.0, -50.0, -30.0)
    max_ned: tuple[float, float, float] = (50.0, 50.0, 0.0)
    margin_m: float = 0.5
    enabled: bool = True

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.min_ned, float), np.asarray(self.max_ned, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ConfigError(f"fence: bounds must be 3 finite numbers, got {self.min_ned} / {self.max_ned}")
        if np.any(hi - lo <= 2 * self.margin_m):
            raise ConfigError(f"fence: box {self.min_ned}..{self.max_ned} too small for margin {self.margin_m} m")

    @property
    def ceiling_alt_m(self) -> float:
        """Highest altitude (metres above the ground) the vehicle may fly."""
        return -self.min_ned[2] - self.margin_m

    def clamp(self, p_ned: np.ndarray) -> np.ndarray:
        """Shape (3,): ``p_ned`` moved inside the box shrunk by the margin (z only from above)."""
        lo = np.asarray(self.min_ned, float) + self.margin_m
        hi = np.asarray(self.max_ned, float) - self.margin_m
        hi[2] = max(self.max_ned[2], 0.0)  # down to the ground is allowed
        return np.minimum(np.maximum(p_ned, lo), hi)

    def contains(self, p_ned: np.ndarray) -> bool:
        """Inside the box; below the bottom face counts as inside (that is the ground's business)."""
        lo, hi = self.min_ned, self.max_ned
        return bool(
            lo[0] <= p_ned[0] <= hi[0] and lo[1] <= p_ned[1] <= hi[1] and p_ned[2] >= lo[2]
        )


@dataclass(frozen=True)
class Zone:
    """A horizontal fence zone in local NED metres: a polygon (``vertices``, shape (N, 2), N ≥ 3) or a circle
    (``center`` (2,) and ``radius_m``); ``inclusion``: stay inside it, else stay out of it (MAV_CMD_NAV_FENCE_*)."""

    inclusion: bool
    vertices: tuple[tuple[float, float], ...] = ()
    center: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 0.0

    def __post_init__(self) -> None:
        pts = np.asarray(self.vertices, float).reshape(-1, 2) if self.vertices else np.zeros((0, 2))
        if not np.all(np.isfinite(pts)) or not np.all(np.isfinite(self.center)) or not np.isfinite(self.radius_m):
            raise ConfigError(f"fence zone: values must be finite, got {self}")
        if self.vertices and len(pts) < 3:
            raise ConfigError(f"fence zone: a polygon needs ≥ 3 vertices, got {len(pts)}")
        if not self.vertices and self.radius_m <= 0:
            raise ConfigError(f"fence zone: a circle needs a radius > 0, got {self.radius_m}")

    @property
    def is_circle(self) -> bool:
        return not self.vertices

    def inside(self, xy: tuple[float, float]) -> bool:
        """Whether the horizontal point ``xy`` (north, east) lies within the shape."""
        x, y = xy
        if self.is_circle:
            return math.hypot(x - self.center[0], y - self.center[1]) <= self.radius_m
        inside = False
        pts = self.vertices
        for (x1, y1), (x2, y2) in zip(pts, pts[1:] + pts[:1], strict=True):  # even-odd ray casting
            if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
        return inside

    def allows(self, xy: tuple[float, float]) -> bool:
        return self.inside(xy) == self.inclusion

    def distance_along(self, xy: tuple[float, float], u: tuple[float, float]) -> float:
        """Distance from ``xy`` along the unit direction ``u`` to the first crossing of the shape's boundary
        (inf when the ray never crosses it)."""
        x, y = xy
        ux, uy = u
        if self.is_circle:
            dx, dy = x - self.center[0], y - self.center[1]
            b = dx * ux + dy * uy
            disc = b * b - (dx * dx + dy * dy - self.radius_m ** 2)
            if disc < 0:
                return math.inf
            roots = [t for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)) if t >= 0]
            return min(roots) if roots else math.inf
        best = math.inf
        pts = self.vertices
        for (x1, y1), (x2, y2) in zip(pts, pts[1:] + pts[:1], strict=True):
            ex, ey = x2 - x1, y2 - y1
            den = ux * ey - uy * ex
            if abs(den) < 1e-12:
                continue
            qx, qy = x1 - x, y1 - y
            t = (qx * ey - qy * ex) / den  # along the ray
            s = (qx * uy - qy * ux) / den  # along the edge
            if t >= 0 and 0 <= s <= 1:
                best = min(best, t)
        return best


@dataclass(frozen=True)
class Zones:
    """The fence zones uploaded over MAVLink (mission type FENCE): inside every inclusion zone, outside every
    exclusion zone. Empty: only the :class:`Fence` box applies."""

    zones: tuple[Zone, ...] = ()

    def allows(self, p_ned: np.ndarray) -> bool:
        xy = (float(p_ned[0]), float(p_ned[1]))
        return all(z.allows(xy) for z in self.zones)

    def room(self, p_ned: np.ndarray, u: tuple[float, float]) -> float:
        """How far the vehicle may go from ``p_ned`` along the horizontal unit direction ``u`` before it leaves
        an inclusion zone or enters an exclusion zone (a zone it is already on the wrong side of does not limit
        it, so that it can come back)."""
        xy = (float(p_ned[0]), float(p_ned[1]))
        return min((z.distance_along(xy, u) for z in self.zones if z.allows(xy)), default=math.inf)
