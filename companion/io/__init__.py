"""Adapters to the outside world: flight logs, and later DroneCAN, MAVSDK, MQTT, recorder.

Each adapter is its own module and imports its third-party library itself, so importing one
(``companion.io.logs.ulog``) never pulls in the others' dependencies. Nothing is re-exported here
for the same reason.
"""
