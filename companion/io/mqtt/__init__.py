"""The ground station link over MQTT (:mod:`.publisher`)."""
