"""The daemon on the boat: supervisor, flight, mission store, recorder, systemd notify."""
