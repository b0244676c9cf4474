"""Frames and units: lat/lon ⇄ local NED, angles, and the from/to direction conventions.

Inside companiond everything is SI, radians, and local NED (x north, y east, z down) in
metres around a mission origin. Headings are radians clockwise from true north. Degrees,
knots and km/h exist only at the edges, converted here. Wind is named by where it blows
*from*; current by where it flows *to*. A vector (north, east) is always "the direction of
motion" (where the air or the water goes); `wind_from_deg` and `current_to_deg` turn it
into the names people use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

KNOT_M_S = 1852.0 / 3600.0
KMH_M_S = 1000.0 / 3600.0


def knots_to_m_s(knots: float) -> float:
    """Knots to metres per second."""
    return knots * KNOT_M_S


def kmh_to_m_s(kmh: float) -> float:
    """Kilometres per hour to metres per second."""
    return kmh * KMH_M_S


def m_s_to_knots(v: float) -> float:
    """Metres per second to knots."""
    return v / KNOT_M_S


def wrap_pi(angle: float) -> float:
    """Wrap an angle in radians to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def wrap_2pi(angle: float) -> float:
    """Wrap an angle in radians to [0, 2pi)."""
    return angle % (2.0 * math.pi)


def wrap_360(deg: float) -> float:
    """Wrap an angle in degrees to [0, 360)."""
    w = deg % 360.0
    return 0.0 if w >= 360.0 else w


def heading_deg(rad: float) -> float:
    """A heading in radians as degrees clockwise from north, 0-360."""
    return wrap_360(math.degrees(rad))


def bearing_of(north: float, east: float) -> float:
    """The direction a (north, east) vector points, radians clockwise from north, [0, 2pi)."""
    return wrap_2pi(math.atan2(east, north))


def vector_from_bearing(speed: float, bearing_rad: float) -> tuple[float, float]:
    """A (north, east) vector of `speed` pointing along `bearing_rad` (clockwise from north)."""
    return speed * math.cos(bearing_rad), speed * math.sin(bearing_rad)


def wind_from_deg(north: float, east: float) -> float:
    """Meteorological direction (where it blows from, degrees) of an air-motion vector."""
    return wrap_360(math.degrees(bearing_of(north, east)) + 180.0)


def current_to_deg(north: float, east: float) -> float:
    """Oceanographic set (where it flows to, degrees) of a water-motion vector."""
    return wrap_360(math.degrees(bearing_of(north, east)))


def wind_vector(speed_m_s: float, from_deg: float) -> tuple[float, float]:
    """The air-motion (north, east) vector of a wind given as speed and from-direction."""
    return vector_from_bearing(speed_m_s, math.radians(from_deg) + math.pi)


def current_vector(speed_m_s: float, to_deg: float) -> tuple[float, float]:
    """The water-motion (north, east) vector of a current given as speed and set."""
    return vector_from_bearing(speed_m_s, math.radians(to_deg))


def body_to_ned(forward: float, starboard: float, heading_rad: float) -> tuple[float, float]:
    """Rotate a hull-frame vector (forward, starboard) into (north, east)."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return forward * c - starboard * s, forward * s + starboard * c


def ned_to_body(north: float, east: float, heading_rad: float) -> tuple[float, float]:
    """Rotate a (north, east) vector into the hull frame (forward, starboard)."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return north * c + east * s, -north * s + east * c


def valid_lat_lon(lat: float, lon: float) -> bool:
    """True for finite WGS84 coordinates in range."""
    return math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0 and -180 <= lon <= 180


# WGS84, as pymap3d's default ellipsoid.
_WGS84_A = 6378137.0
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)


def _ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    """Geodetic (radians, metres) to Earth-centred Earth-fixed metres."""
    s, c = math.sin(lat), math.cos(lat)
    n = _WGS84_A / math.sqrt(1.0 - _WGS84_E2 * s * s)
    return (
        (n + alt) * c * math.cos(lon),
        (n + alt) * c * math.sin(lon),
        (n * (1 - _WGS84_E2) + alt) * s,
    )


def _ecef_to_lat_lon(x: float, y: float, z: float) -> tuple[float, float]:
    """ECEF metres to geodetic latitude and longitude (radians), by fixed-point iteration.

    Near the surface the first guess is off by about e²·h/R; each step shrinks the error
    by about e² (0.0067), so a few steps reach the last bit.
    """
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - _WGS84_E2))
    for _ in range(8):
        s = math.sin(lat)
        n = _WGS84_A / math.sqrt(1.0 - _WGS84_E2 * s * s)
        h = p * math.cos(lat) + z * s - _WGS84_A * math.sqrt(1.0 - _WGS84_E2 * s * s)
        nxt = math.atan2(z, p * (1.0 - _WGS84_E2 * n / (n + h)))
        if abs(nxt - lat) < 1e-15:
            lat = nxt
            break
        lat = nxt
    return lat, math.atan2(y, x)


@dataclass(frozen=True, slots=True)
class Origin:
    """A local tangent plane's origin; converts between WGS84 and local NED metres."""

    lat: float
    lon: float
    alt: float = 0.0

    def __post_init__(self) -> None:
        if not valid_lat_lon(self.lat, self.lon):
            raise ValueError(f"origin ({self.lat}, {self.lon}) is not a valid lat/lon")

    def to_ned(self, lat: float, lon: float, alt: float | None = None) -> tuple[float, float]:
        """WGS84 lat/lon (degrees) to local (north, east) metres."""
        # Scalar math, not pymap3d (as `to_ned_many` uses): the same result (tests compare
        # them) at a tenth of the cost, for the control loop and telemetry.
        x0, y0, z0 = _ecef(math.radians(self.lat), math.radians(self.lon), self.alt)
        x, y, z = _ecef(math.radians(lat), math.radians(lon), self.alt if alt is None else alt)
        dx, dy, dz = x - x0, y - y0, z - z0
        slat, clat = math.sin(math.radians(self.lat)), math.cos(math.radians(self.lat))
        slon, clon = math.sin(math.radians(self.lon)), math.cos(math.radians(self.lon))
        east = -slon * dx + clon * dy
        north = -slat * clon * dx - slat * slon * dy + clat * dz
        return north, east

    def to_geodetic(self, north: float, east: float) -> tuple[float, float]:
        """Local (north, east) metres to WGS84 lat/lon (degrees), on the origin's altitude."""
        # Scalar math, not pymap3d's ecef2geodetic (~0.2 ms a call): see `to_ned`.
        slat, clat = math.sin(math.radians(self.lat)), math.cos(math.radians(self.lat))
        slon, clon = math.sin(math.radians(self.lon)), math.cos(math.radians(self.lon))
        x0, y0, z0 = _ecef(math.radians(self.lat), math.radians(self.lon), self.alt)
        x = x0 - slon * east - slat * clon * north
        y = y0 + clon * east - slat * slon * north
        z = z0 + clat * north
        lat, lon = _ecef_to_lat_lon(x, y, z)
        return math.degrees(lat), math.degrees(lon)

    def to_geodetic_many(
        self, north: np.ndarray, east: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised `to_geodetic` for arrays of local (north, east) metres."""
        n, e = np.asarray(north, dtype=float), np.asarray(east, dtype=float)
        lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, self.lat, self.lon, self.alt)
        return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)

    def to_ned_many(self, lats: np.ndarray, lons: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised `to_ned` for arrays of lat/lon."""
        n, e, _ = pymap3d.geodetic2ned(lats, lons, self.alt, self.lat, self.lon, self.alt)
        return np.asarray(n, dtype=float), np.asarray(e, dtype=float)


def cross_track(
    a: tuple[float, float], b: tuple[float, float], p: tuple[float, float]
) -> tuple[float, float]:
    """Signed cross-track error (m, positive right of A→B) and along-track distance of P."""
    dn, de = b[0] - a[0], b[1] - a[1]
    length = math.hypot(dn, de)
    if length == 0.0:
        raise ValueError("a leg of zero length has no cross-track error")
    un, ue = dn / length, de / length
    pn, pe = p[0] - a[0], p[1] - a[1]
    along = pn * un + pe * ue
    # Right of track is positive: the leg's unit vector turned 90° clockwise is (-ue, un).
    xte = -pn * ue + pe * un
    return xte, along
