"""A PX4-like simulated boat and its NMEA instruments; never imported by the daemon."""
