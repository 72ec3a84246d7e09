"""Adapters to the outside world: DroneCAN (:mod:`.dronecan`), MAVSDK (:mod:`.mavlink`), MQTT
(:mod:`.mqtt`), flight logs and recordings (:mod:`.logs`), and the telemetry sources the service
reads, by params name (:mod:`.sources`).

Each adapter is its own module and imports its third-party library itself, so importing one
(``companion.io.logs.ulog``) never pulls in the others' dependencies. Nothing is re-exported here
for the same reason.
"""
