"""The shore supervisor: one survey split across several boats over MQTT."""
