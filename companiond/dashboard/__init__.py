"""The shore dashboard: a static page over MQTT on WebSockets and its server."""
