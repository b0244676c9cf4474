"""The contract on the wire: MQTT transport, admission and lanes, publishers, broker."""
