"""Frame conventions against known geodesic values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companiond import geo


def test_one_degree_of_latitude_at_equator_and_pole() -> None:
    o = geo.Origin(0.0, 0.0)
    n, e = o.to_ned(1.0, 0.0)
    # WGS84 meridian arc from 0° to 1°: 110 574.4 m.
    assert n == pytest.approx(110_574.4, abs=15.0)
    assert abs(e) < 1e-6
    polar = geo.Origin(89.0, 0.0)
    n2, _ = polar.to_ned(90.0, 0.0)
    # Meridian arc from 89° to 90°: 111 693.9 m.
    assert n2 == pytest.approx(111_693.9, abs=20.0)


def test_east_at_45_degrees() -> None:
    o = geo.Origin(45.0, 0.0)
    _, e = o.to_ned(45.0, 0.001)
    # A degree of longitude at 45° is 78 846.8 m on WGS84.
    assert e == pytest.approx(78.8468, abs=0.02)


def test_round_trip_small_offsets() -> None:
    o = geo.Origin(33.9940, -81.0262)  # Lake Murray area
    for n, e in [(0.0, 0.0), (120.0, -35.5), (-400.0, 800.0)]:
        lat, lon = o.to_geodetic(n, e)
        n2, e2 = o.to_ned(lat, lon)
        assert n2 == pytest.approx(n, abs=1e-3)
        assert e2 == pytest.approx(e, abs=1e-3)
    ns, es = o.to_ned_many(np.array([o.lat]), np.array([o.lon]))
    assert abs(ns[0]) < 1e-6
    assert abs(es[0]) < 1e-6


def test_origin_refuses_bad_coordinates() -> None:
    with pytest.raises(ValueError, match="not a valid"):
        geo.Origin(91.0, 0.0)
    with pytest.raises(ValueError, match="not a valid"):
        geo.Origin(float("nan"), 0.0)


def test_wrapping() -> None:
    assert geo.wrap_pi(3 * math.pi) == pytest.approx(-math.pi)
    assert geo.wrap_pi(-0.5) == pytest.approx(-0.5)
    assert geo.wrap_2pi(-math.pi / 2) == pytest.approx(1.5 * math.pi)
    assert geo.wrap_360(-10.0) == pytest.approx(350.0)
    assert geo.wrap_360(720.0) == 0.0
    assert geo.heading_deg(-math.pi / 2) == pytest.approx(270.0)


def test_from_and_to_conventions() -> None:
    # A wind from the north blows the air south.
    n, e = geo.wind_vector(5.0, 0.0)
    assert (n, e) == pytest.approx((-5.0, 0.0), abs=1e-12)
    assert geo.wind_from_deg(n, e) == pytest.approx(0.0, abs=1e-9)
    # A wind from 45° (NE) moves the air towards the south-west.
    n, e = geo.wind_vector(7.0, 45.0)
    assert n < 0
    assert e < 0
    assert geo.wind_from_deg(n, e) == pytest.approx(45.0)
    # A current setting east moves the water east.
    n, e = geo.current_vector(0.5, 90.0)
    assert (n, e) == pytest.approx((0.0, 0.5), abs=1e-12)
    assert geo.current_to_deg(n, e) == pytest.approx(90.0)


def test_body_frame_rotation() -> None:
    # Heading east: forward is east, starboard is south.
    assert geo.body_to_ned(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, 1.0), abs=1e-12)
    assert geo.body_to_ned(0.0, 1.0, math.pi / 2) == pytest.approx((-1.0, 0.0), abs=1e-12)
    f, s = geo.ned_to_body(*geo.body_to_ned(2.0, -0.7, 1.234), 1.234)
    assert (f, s) == pytest.approx((2.0, -0.7))


def test_units() -> None:
    assert geo.knots_to_m_s(1.0) == pytest.approx(0.514444, abs=1e-6)
    assert geo.kmh_to_m_s(36.0) == pytest.approx(10.0)
    assert geo.m_s_to_knots(geo.knots_to_m_s(7.3)) == pytest.approx(7.3)


def test_cross_track_sign_and_along() -> None:
    a, b = (0.0, 0.0), (100.0, 0.0)  # a leg due north
    xte, along = geo.cross_track(a, b, (40.0, 3.0))
    assert xte == pytest.approx(3.0)  # east of a northbound leg is to its right
    assert along == pytest.approx(40.0)
    xte, _ = geo.cross_track(a, b, (40.0, -2.0))
    assert xte == pytest.approx(-2.0)
    with pytest.raises(ValueError, match="zero length"):
        geo.cross_track(a, a, (1.0, 1.0))


def test_to_geodetic_many_matches_the_scalar_conversion() -> None:
    import numpy as np

    from companiond.geo import Origin

    o = Origin(34.05, -81.21)
    n, e = np.array([0.0, 120.0, -35.5]), np.array([0.0, -80.0, 410.0])
    lat, lon = o.to_geodetic_many(n, e)
    for i in range(3):
        assert (lat[i], lon[i]) == pytest.approx(o.to_geodetic(n[i], e[i]), abs=1e-12)
    back_n, back_e = o.to_ned_many(lat, lon)
    assert back_n == pytest.approx(n, abs=1e-6)
    assert back_e == pytest.approx(e, abs=1e-6)


def test_scalar_conversions_match_pymap3d_everywhere_boats_go() -> None:
    # The scalar paths are plain math (pymap3d's scalar call costs ~0.2 ms); they must give
    # pymap3d's answer: origins from the tropics to the polar seas, offsets up to 50 km,
    # altitudes of a mountain lake, longitudes across the antimeridian.
    import pymap3d

    rng = np.random.default_rng(7)
    for _ in range(2000):
        o = geo.Origin(rng.uniform(-85, 85), rng.uniform(-180, 180), rng.uniform(-100, 3000))
        n, e = rng.uniform(-50_000, 50_000, size=2)
        lat, lon = o.to_geodetic(n, e)
        ref_lat, ref_lon, _ = pymap3d.ned2geodetic(n, e, 0.0, o.lat, o.lon, o.alt)
        assert lat == pytest.approx(ref_lat, abs=1e-11)
        assert geo.wrap_360(lon - ref_lon + 180.0) - 180.0 == pytest.approx(0.0, abs=1e-11)
        p_lat, p_lon = o.lat + rng.uniform(-0.5, 0.5), o.lon + rng.uniform(-0.5, 0.5)
        north, east = o.to_ned(p_lat, p_lon, 12.0)
        ref_n, ref_e, _ = pymap3d.geodetic2ned(p_lat, p_lon, 12.0, o.lat, o.lon, o.alt)
        assert (north, east) == pytest.approx((ref_n, ref_e), abs=1e-6)
