"""The one session loop (:mod:`.session`) the live service, replay and the demo drive, what
builds it from params for every caller (:mod:`.assemble`), and its payloads."""
