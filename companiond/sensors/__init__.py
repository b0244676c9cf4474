"""Serial NMEA 0183 instruments: line sources, parsing into typed readings, replay."""
