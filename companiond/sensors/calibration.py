"""The instruments' known corrections (config `[calibration.<port>]`) applied to readings.

One place: the force estimator calls `corrected` on every wind and water-speed reading
before its vector triangles, so the recorder keeps the raw readings (what `companiond
calibrate` needs) and the estimate sees corrected ones. Only the apparent wind (MWV/VWR
`R`) is corrected: true wind (`T`, `N`) is the instrument's own sum of its vane, its wheel
and its compass, which a rotation and a factor on the result cannot undo.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import TypeVar

from companiond.config import CalibrationConfig
from companiond.sensors.readings import WaterSpeed, Wind

_R = TypeVar("_R", Wind, WaterSpeed)

IDENTITY = CalibrationConfig()


def correct_wind(reading: Wind, cal: CalibrationConfig) -> Wind:
    """The apparent wind with the anemometer's angle offset and speed factor applied."""
    if reading.reference != "R" or cal == IDENTITY:
        return reading
    angle = (reading.angle_rad + math.radians(cal.wind_angle_offset_deg)) % (2.0 * math.pi)
    return dataclasses.replace(
        reading, angle_rad=angle, speed_m_s=reading.speed_m_s * cal.wind_speed_factor
    )


def correct_water(reading: WaterSpeed, cal: CalibrationConfig) -> WaterSpeed:
    """The water speed with each axis's scale and offset applied (VHW: longitudinal only)."""
    if cal == IDENTITY:
        return reading
    long_ = reading.longitudinal_m_s * cal.water_longitudinal_scale
    trans = reading.transverse_m_s
    if trans is not None:
        trans = trans * cal.water_transverse_scale + cal.water_transverse_offset_m_s
    return dataclasses.replace(
        reading,
        longitudinal_m_s=long_ + cal.water_longitudinal_offset_m_s,
        transverse_m_s=trans,
    )


def corrected(reading: _R, calibration: Mapping[str, CalibrationConfig]) -> _R:
    """`reading` with its port's corrections applied; unchanged for a port without any."""
    cal = calibration.get(reading.port)
    if cal is None:
        return reading
    if isinstance(reading, Wind):
        return correct_wind(reading, cal)
    return correct_water(reading, cal)
