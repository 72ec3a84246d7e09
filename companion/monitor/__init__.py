"""The ground station (``companion monitor``, issue 15): every vehicle on an MQTT broker, in a
terminal (:mod:`.render`) or a browser (:mod:`.web`), from validated payloads
(:mod:`.validate`) gathered into a fleet model (:mod:`.state`) by a read-only subscriber
(:mod:`.subscriber`). :mod:`.synthetic` publishes a fleet of schema-valid payloads for the
tests and the scale benchmark. docs/monitor.md is the user's guide.

Needs the ``monitor`` extra (rich, aiohttp, fastjsonschema); nothing onboard imports this.
"""
