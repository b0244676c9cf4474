"""Serial NMEA 0183 instruments: line sources, parsing into typed readings, replay."""

from companiond.sensors.counting import PortCounters
from companiond.sensors.hub import Listener, PortStatus, SensorHub
from companiond.sensors.nmea import LineFramer, NmeaError, parse_sentence
from companiond.sensors.readings import Depth, Reading, WaterSpeed, Wind
from companiond.sensors.source import SerialLineSource

__all__ = [
    "Depth",
    "LineFramer",
    "Listener",
    "NmeaError",
    "PortCounters",
    "PortStatus",
    "Reading",
    "SensorHub",
    "SerialLineSource",
    "WaterSpeed",
    "Wind",
    "parse_sentence",
]
